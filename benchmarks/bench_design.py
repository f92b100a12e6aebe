"""The demo's design table (the paper's Table 2) for variants of the loop's settings, measured by the
product itself: no loop logic lives here.

A *line* is a set of pipeline-config overrides on top of the world's own workspace config: `--variant
NAME ...` (the loop's named variants, `every9d.loop.variants`: ablations of the default and the experiments
measured and not adopted), `--vary SECTION.FIELD=V1,V2,...` (repeatable) makes a grid of lines (of each
variant), `--set SECTION.FIELD=VALUE` fixes a setting for every line; none of them is the world's own
config. Each line runs the demo's four rows:

    gt_category_random       grouping by the true category, a random reference each, one iteration
    clustering_random        k-means (k = budget), a random reference per cluster, one iteration
    clustering_medoid        k-means, medoid references (refined by alignment), one iteration
    clustering_medoid_2iter  the same at half the budget, then the skipped videos re-clustered with the rest

Every row is `every9d.pipeline.iterate.run_simulated_loop` (the cluster, annotate, align and verify stages
with the simulated annotator and verifier) in a throwaway workspace that shares the world's per-video
artifacts and pair files, scored by the evaluator over every reconstructed frame of the non-bad videos
(`every9d.demo.accuracy_over`), exactly as `every9d demo` scores its rows. A row's workspace is made anew
under OUT/bench_design/<line>/d<draw>/<row> (the per-video artifacts and pair files are the pipeline's own
caches, keyed by the settings that change them); `--resume` keeps the rows an interrupted run finished.

`--draws N` reruns each row with its seeds shifted by DRAW_STRIDE d (other k-means and random-reference
draws; d = 0 is the demo's own) and prints each row's mean and spread. `--check` fails (exit 1) unless
the line of the world's own config, draw 0, reproduces OUT/demo_results.json's design rows exactly.

An OUT is a demo output folder (OUT/ws, OUT/demo_results.json) or a workspace folder; a world whose data
carry no ground truth (`benchmarks/heldout.py`) has it at <data>/../gt/annotations.jsonl.

    .venv/bin/python benchmarks/bench_design.py demo_out/seed_0 --check
    .venv/bin/python benchmarks/bench_design.py OUT1 OUT2 --vary multi.verified=0,1,2 --draws 10 --json r.json
    .venv/bin/python benchmarks/bench_design.py OUT --vary kmeans.whiten=off,first --vary multi.keep_own_above=0.5,1.0
    .venv/bin/python benchmarks/bench_design.py OUT --variant default candidate-vote closer-compete --draws 10
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

DRAW_STRIDE = 1000  # `--draws`: draw d runs with the world's seed + DRAW_STRIDE * d
ROWS = ("gt_category_random", "clustering_random", "clustering_medoid", "clustering_medoid_2iter")


def row_plan(name: str, budget: int) -> tuple[str, str, list[int]]:
    """(grouping, reference, budgets per iteration) of a design row, as the demo runs it."""
    half = max(1, budget // 2)
    return {
        "gt_category_random": ("category", "random", [budget]),
        "clustering_random": ("kmeans", "random", [budget]),
        "clustering_medoid": ("kmeans", "medoid", [budget]),
        "clustering_medoid_2iter": ("kmeans", "medoid", [half, budget - half]),
    }[name]


@dataclass
class World:
    """What every line of one world shares: its data, config, artifacts, seed and ground truth."""

    out: Path
    data_root: Path
    format: str
    config: dict
    artifacts: Path
    seed: int
    budget: int
    good: list[str]  # the reconstructed non-bad videos: every row's score is over these
    truth: dict | None = None  # ground truth kept outside the data
    demo_rows: dict = field(default_factory=dict)  # row -> the demo's Acc@30 sym (OUT/demo_results.json)


def load_world(out: Path, budget: int | None, seed: int | None) -> World:
    from every9d.data.loaders import load_sequence
    from every9d.pipeline.config import PipelineConfig
    from every9d.pipeline.simulation import load_truth_file
    from every9d.pipeline.workspace import Workspace

    ws = Workspace.open(out / "ws" if (out / "ws").is_dir() else out)
    results = json.loads((out / "demo_results.json").read_text()) if (out / "demo_results.json").is_file() else {}
    truth_file = Path(ws.data_root).parent / "gt" / "annotations.jsonl"
    truth = load_truth_file(truth_file) if truth_file.is_file() else None
    options = PipelineConfig.from_dict(ws.config).data
    good = [
        v
        for v in ws.done_videos("reconstruct")
        if not load_sequence(ws.data_root, ws.format, v, options).meta.get("bad")
    ]
    design = {d["key"]: float(d["acc30_sym"]) for d in results.get("design", [])}
    demo_budget = next((d["budgets"][0] for d in results.get("design", []) if d["key"] == "clustering_medoid"), None)
    return World(
        out,
        Path(ws.data_root),
        ws.format,
        ws.config,
        ws.artifact_root,
        int(seed if seed is not None else results.get("seed", 0)),
        int(budget or demo_budget or 12),
        good,
        truth,
        design,
    )


def parse_value(raw: str):
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def lines_of(variants: list[str], vary: list[str]) -> list[tuple[str, dict[str, object]]]:
    """The lines to run as (label, settings): each named variant's settings (none given: the world's own
    config) times the grid."""
    from every9d.loop import variant

    named = [(n, dict(variant(n).settings)) for n in variants] or [("", {})]
    out = []
    for name, settings in named:
        for g in grid(vary):
            label = " ".join(x for x in (name, describe(g) if g else "") if x) or describe({})
            out.append((label, {**settings, **g}))
    return out


def grid(vary: list[str]) -> list[dict[str, object]]:
    """Every combination of `SECTION.FIELD=V1,V2,...` axes, as {SECTION.FIELD: value} (one empty line
    when nothing varies)."""
    axes = []
    for item in vary:
        key, sep, values = item.partition("=")
        if not sep or "." not in key:
            raise SystemExit(f"--vary {item!r}: expected SECTION.FIELD=V1,V2,...")
        axes.append([(key, parse_value(v)) for v in values.split(",")])
    return [dict(combo) for combo in itertools.product(*axes)] if axes else [{}]


def line_config(world: World, fixed: list[str], line: dict[str, object]) -> dict:
    """The world's workspace config with the fixed settings and the line's (validated by the pipeline)."""
    from every9d.pipeline.config import parse_overrides

    settings = [*fixed, *(f"{k}={json.dumps(v)}" for k, v in line.items())]
    return parse_overrides(settings, world.config)


@dataclass
class RowResult:
    acc: float
    per_category: dict
    with_pose: int
    references: int
    purity: list
    other_cluster: int  # videos placed through a reference other than their cluster's


def run_row(world: World, config: dict, name: str, draw: int, executor, where: Path, resume: bool = False) -> RowResult:
    """One design row in its own workspace (made anew unless `resume`), scored as the demo scores it."""
    import shutil

    from every9d.demo import accuracy_report, clustering_purity
    from every9d.pipeline.iterate import run_simulated_loop
    from every9d.pipeline.stages import init_workspace, run_reconstruct

    grouping, reference, budgets = row_plan(name, world.budget)
    if where.exists() and not resume:
        shutil.rmtree(where)  # a row recorded by other code must not be read back as this code's
    ws, _, _ = init_workspace(where, world.data_root, world.format, config, artifacts=world.artifacts)
    run_reconstruct(ws, executor)  # the shared artifacts: cache hits unless the line changes them
    seed = world.seed + DRAW_STRIDE * draw
    run_simulated_loop(ws, budgets, executor, grouping=grouping, reference=reference, seed=seed, truth=world.truth)  # type: ignore[arg-type]
    report, with_pose = accuracy_report(ws, world.good, truth=world.truth)
    iterations = ws.iterations()[: len(budgets)]
    other = 0
    for it in iterations:
        own = ws.references_by_video(it)
        other += sum(1 for v, a in ws.alignments(it).items() if a.ok and a.reference != own.get(v))
    return RowResult(
        float(report.overall["acc30_sym"]),
        {c: float(m["acc30_sym"]) for c, m in sorted(report.per_category.items())},
        with_pose,
        sum(len(ws.references(it)) for it in iterations),
        [clustering_purity(ws, it).to_dict() for it in iterations],
        other,
    )


def line_key(config: dict) -> str:
    from every9d.cache import config_key

    return config_key(config)


def describe(line: dict[str, object]) -> str:
    return " ".join(f"{k}={json.dumps(v)}" for k, v in line.items()) or "the world's config"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", nargs="+", type=Path, help="demo output folders (or workspace folders)")
    ap.add_argument("--variant", nargs="+", default=[], metavar="NAME", help="named variants (every9d.loop.variants)")
    ap.add_argument("--vary", action="append", default=[], metavar="SECTION.FIELD=V1,V2", help="a grid axis")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE", help="for every line")
    ap.add_argument("--draws", type=int, default=1, help=f"draws of each row's seeds (+ {DRAW_STRIDE} d)")
    ap.add_argument("--budget", type=int, default=None, help="references per iteration (default: the demo's)")
    ap.add_argument("--seed", type=int, default=None, help="the loop's seed (default: the demo's, else 0)")
    ap.add_argument("--rows", nargs="+", choices=ROWS, default=list(ROWS))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--resume", action="store_true", help="keep the row workspaces an earlier run finished")
    ap.add_argument("--check", action="store_true", help="fail unless the world's own line reproduces the demo")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    from every9d.pipeline.executors import make_executor

    lines = lines_of(args.variant, args.vary)
    report: dict = {}
    failed = []
    executor = make_executor("local", args.workers)
    try:
        for out in args.out:
            world = load_world(out, args.budget, args.seed)
            print(f"== {out}: {len(world.good)} non-bad videos, seed {world.seed}, budget {world.budget}", flush=True)
            for label, line in lines:
                config = line_config(world, args.set, line)
                key = line_key(config)
                t = time.perf_counter()
                drawn: dict[str, list[RowResult]] = {r: [] for r in args.rows}
                for d in range(max(1, args.draws)):
                    for name in args.rows:
                        where = out / "bench_design" / key / f"d{d}" / name
                        drawn[name].append(run_row(world, config, name, d, executor, where, args.resume))
                first = {n: rs[0] for n, rs in drawn.items()}
                p = first["clustering_medoid"].purity[0] if "clustering_medoid" in first else None
                print(
                    f"{label}: "
                    + "  ".join(f"{n} {100 * r.acc:5.1f}%" for n, r in first.items())
                    + (f"  | medoid it1 NMI {p['nmi']:.3f} ARI {p['ari']:.3f}" if p else "")
                    + "; placed through another cluster's reference: "
                    + ", ".join(f"{n} {r.other_cluster}" for n, r in first.items())
                    + f"  ({time.perf_counter() - t:.0f} s; {out / 'bench_design' / key})",
                    flush=True,
                )
                if args.draws > 1:
                    print(
                        f"   over {args.draws} draws (mean ± sample std [min, max]): "
                        + "  ".join(
                            f"{n} {100 * np.mean(a):.1f} ± {100 * np.std(a, ddof=1):.1f} "
                            f"[{100 * min(a):.1f}, {100 * max(a):.1f}]"
                            for n, a in ((n, [r.acc for r in rs]) for n, rs in drawn.items())
                        ),
                        flush=True,
                    )
                if not line and not args.set and world.demo_rows:
                    same = {n: world.demo_rows.get(n) == first[n].acc for n in first}
                    print(
                        "   the demo's rows: "
                        + "  ".join(f"{n} {100 * world.demo_rows.get(n, float('nan')):5.1f}%" for n in first)
                        + (
                            "  (identical)"
                            if all(same.values())
                            else f"  (DIFFERENT: {[n for n, s in same.items() if not s]})"
                        )
                    )
                    if not all(same.values()):
                        failed.append(str(out))
                report.setdefault(str(out), {})[label] = {
                    "config": config,
                    "rows": {
                        n: {
                            "acc": rs[0].acc,
                            "per_category": rs[0].per_category,
                            "with_pose": rs[0].with_pose,
                            "references": rs[0].references,
                            "purity": rs[0].purity,
                            "other_cluster": rs[0].other_cluster,
                        }
                        | ({"draws": [r.acc for r in rs]} if args.draws > 1 else {})
                        for n, rs in drawn.items()
                    },
                }
    finally:
        executor.close()
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    if args.check and failed:
        print(f"--check: the world's own line does not reproduce the demo's rows in {', '.join(failed)}")
        return 1
    if args.check and not any(world_has_demo(Path(o)) for o in args.out):
        print("--check: no demo_results.json to compare with")
        return 1
    if args.check and (args.set or all(line for _, line in lines)):
        print("--check: no line runs the world's own config (add --variant default, or drop --set)")
        return 1
    return 0


def world_has_demo(out: Path) -> bool:
    return (out / "demo_results.json").is_file()


if __name__ == "__main__":
    sys.exit(main())
