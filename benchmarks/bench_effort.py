"""Person decisions per accepted video, with and without the audited fast lane (issue 30).

Each world runs the product's first iteration once (`every9d demo`'s pipeline config: reconstruct,
k-means with the first budget's references, the simulated annotator, align). Its aligned workspace is
then verified under each protocol, in a copy of its database (the artifacts are shared), with the
simulated verifier as the oracle (accept within 30 degrees of ground truth, skip beyond, filter the
bad videos; its verdict of each video is computed once and replayed):

  (a) single  every aligned video verified one at a time, in queue order (the paper's protocol)
  (b) grid    the same decisions in grid pages: an oracle decides each item alike, so the counts equal
              (a)'s; what a grid saves is seconds per decision, which only people can show
  (c) audit   `draw_audit` of N = ceil(1.5 * min_audited(E)) items (capped at the population), the
              oracle's verdicts on them, `auto_accept(E)`, then the oracle verifies what is left; for
              E = 0.02 and 0.05 and each of --draws audit seeds

Reported per world and protocol: person decisions (verification) per accepted video, references per
accepted video, the error rate of the accepted videos against ground truth (the oracle's verdict: a
skip or a filter is an error), and for (c) in how many draws the recorded bound covered the true error
rate of the auto-accepted videos (a draw that accepted nothing claims nothing and counts as covered).
Every step is the product's code (`every9d.pipeline.stages`).

    .venv/bin/python benchmarks/bench_effort.py --out /tmp/e9d/effort --seeds 0 1 --videos 32 \\
        --heldout-videos 24 --draws 20

`--project N` instead resamples the worlds' measured (confidence, verdict) pairs to N items and runs the
product's threshold search on them: a model of a paper-size iteration, not a measurement.
"""

from __future__ import annotations

import argparse
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _oracle(ws, truth) -> dict[str, tuple[str, str]]:
    from every9d.pipeline.simulation import simulated_decision
    from every9d.pipeline.stages import verification_queue

    it = ws.current_iteration()
    return {r.video_id: simulated_decision(ws, it, r.video_id, truth) for r in verification_queue(ws, it)}


def _copy(src: Path, dst: Path):
    from every9d.pipeline.workspace import DB_NAME, Workspace

    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    shutil.copy(src / DB_NAME, dst / DB_NAME)
    return Workspace.open(dst)


def _verify_rest(ws, verdicts, mode: str) -> int:
    from every9d.pipeline.stages import decide, verification_queue

    n = 0
    for r in verification_queue(ws):
        d, why = verdicts[r.video_id]
        assert decide(ws, r.video_id, d, why, "oracle", mode=mode) is None
        n += 1
    return n


def _outcome(ws, verdicts) -> dict:
    it = ws.current_iteration()
    ds = ws.decisions(it)
    accepted = [v for v, d in ds.items() if d.decision == "accept"]
    refs = [v for v in accepted if ds[v].reason == "reference (annotated)"]
    person = [d for d in ds.values() if d.mode not in ("auto", "pipeline") and d.reason != "reference (annotated)"]
    auto = [v for v, d in ds.items() if d.mode == "auto"]
    wrong = [v for v in accepted if v in verdicts and verdicts[v][0] != "accept"]
    return {
        "accepted": len(accepted),
        "person": len(person),
        "refs": len(refs),
        "auto": len(auto),
        "wrong": len(wrong),
        "auto_wrong": sum(verdicts[v][0] != "accept" for v in auto),
    }


def world_rows(name: str, ws_path: Path, truth, draws: int, log) -> list[dict]:
    from every9d.loop.audit import min_audited
    from every9d.pipeline.stages import auto_accept, decide, draw_audit
    from every9d.pipeline.stages.audit import audit_population
    from every9d.pipeline.workspace import Workspace

    ws = Workspace.open(ws_path)
    verdicts = _oracle(ws, truth)
    population = len(audit_population(ws, ws.current_iteration()))
    ws.close()
    rows = []
    scratch = ws_path.parent / "scratch"
    for mode in ("single", "grid"):
        w = _copy(ws_path, scratch)
        _verify_rest(w, verdicts, mode)
        rows.append(
            {"world": name, "protocol": f"({'a' if mode == 'single' else 'b'}) {mode}", **_outcome(w, verdicts)}
        )
        w.close()
    for E in (0.05, 0.02):
        n = min(math.ceil(1.5 * min_audited(E)), population)
        per = []
        for seed in range(draws):
            w = _copy(ws_path, scratch)
            it = w.current_iteration()
            draw_audit(w, n, seed)
            for v, _ in w.audit_sample(it):
                d, why = verdicts[v]
                assert decide(w, v, d, why, "oracle", mode="audit") is None
            rep = auto_accept(w, E)
            _verify_rest(w, verdicts, "single")
            out = _outcome(w, verdicts)
            true_rate = out["auto_wrong"] / out["auto"] if out["auto"] else 0.0
            # a draw that accepted nothing claims nothing: covered; one that did, if its bound holds
            out.update(
                bound=rep.choice.bound, covered=true_rate <= (rep.choice.bound or 0.0), threshold=rep.choice.threshold
            )
            per.append(out)
            w.close()
        rows.append(
            {
                "world": name,
                "protocol": f"(c) audit {n} + auto E={E:g}",
                **{
                    k: float(np.mean([p[k] for p in per]))
                    for k in ("accepted", "person", "refs", "auto", "wrong", "auto_wrong")
                },
                "draws": draws,
                "with_auto": sum(p["auto"] > 0 for p in per),
                "covered": sum(bool(p["covered"]) for p in per),
                "bound": float(np.mean([p["bound"] for p in per if p["bound"] is not None] or [float("nan")])),
            }
        )
    log(
        f"{name}: population {population}, {len(verdicts)} aligned, oracle accepts {sum(v[0] == 'accept' for v in verdicts.values())}"
    )
    return rows


def _demo_world(root: Path, seed: int, videos: int, executor, log) -> tuple[Path, None]:
    from every9d.demo import DemoConfig, _workspace, _world
    from every9d.pipeline.simulation import simulate_annotations
    from every9d.pipeline.stages import run_align, run_cluster, run_reconstruct

    cfg = DemoConfig(seed=seed, videos_per_category=videos, n_bad=max(4, videos // 2))
    ws_path = root / "ws"
    if not (ws_path / "aligned.done").exists():
        t = time.perf_counter()
        _world(root / "world", cfg, log)
        ws, _ = _workspace(ws_path, root / "world", cfg, root / "artifacts")
        run_reconstruct(ws, executor)
        run_cluster(ws, budget=cfg.budgets[0], seed=seed, executor=executor)
        simulate_annotations(ws)
        run_align(ws, executor)
        ws.close()
        (ws_path / "aligned.done").write_text("")
        log(f"demo world seed {seed}: {12 * videos} videos aligned in {time.perf_counter() - t:.0f} s")
    return ws_path, None


def _heldout_world(root: Path, videos: int, executor, log):
    import json

    from every9d.demo import DEMO_PIPELINE_CONFIG
    from every9d.pipeline.simulation import load_truth_file, simulate_annotations
    from every9d.pipeline.stages import init_workspace, run_align, run_cluster, run_reconstruct

    ws_path = root / "ws"
    truth_file = root / "gt" / "annotations.jsonl"
    if not (ws_path / "aligned.done").exists():
        t = time.perf_counter()
        here = Path(__file__).parent
        subprocess.run(
            [sys.executable, str(here / "heldout.py"), "make", str(root), "--videos", str(videos)], check=True
        )
        truth = load_truth_file(truth_file)
        ws, _, _ = init_workspace(
            ws_path, root / "data", "co3d", json.loads(json.dumps(DEMO_PIPELINE_CONFIG)), artifacts=root / "artifacts"
        )
        run_reconstruct(ws, executor)
        run_cluster(ws, budget=12, seed=100, executor=executor)
        simulate_annotations(ws, truth=truth)
        run_align(ws, executor)
        ws.close()
        (ws_path / "aligned.done").write_text("")
        log(f"held-out world: {12 * videos} videos aligned in {time.perf_counter() - t:.0f} s")
    return ws_path, load_truth_file(truth_file)


def project(ws_paths: list[Path], size: int, audits: list[int], draws: int, truth_of) -> None:
    """A model, not a measurement: the measured (confidence, oracle verdict) pairs of the auto-acceptable
    population of these worlds, resampled (bootstrap) to `size` items, audited uniformly and searched with
    the product's rule (`loop.audit.choose_threshold`); prints the share a person still decides."""
    from every9d.loop.audit import choose_threshold
    from every9d.pipeline.stages.audit import audit_population
    from every9d.pipeline.workspace import Workspace

    conf, err = [], []
    for path in ws_paths:
        ws = Workspace.open(path)
        verdicts = _oracle(ws, truth_of(path))
        for vid, c in audit_population(ws, ws.current_iteration()):
            conf.append(c)
            err.append(verdicts[vid][0] != "accept")
        ws.close()
    conf_a, err_a = np.asarray(conf), np.asarray(err)
    print(
        f"\nprojection to {size:,} auto-acceptable items, resampled from {len(conf_a)} measured ({err_a.mean():.1%} errors):"
    )
    print(
        "| E | audit | person decisions / population (mean) | auto-accepted share | true error of auto-accepted (mean) | bound covered |"
    )
    print("|---|---|---|---|---|---|")
    rng = np.random.default_rng(0)
    for E in (0.05, 0.02):
        for n in audits:
            person, auto_share, true_err, covered = [], [], [], 0
            for _ in range(draws):
                pick = rng.integers(0, len(conf_a), size)
                c = conf_a[pick] + rng.normal(0, 1e-9, size)  # no ties between resampled copies
                e = err_a[pick]
                sample = rng.choice(size, n, replace=False)
                got = choose_threshold(list(zip(c[sample].tolist(), e[sample].tolist())), c.tolist(), E)
                rest = np.setdiff1d(np.arange(size), sample)
                take = rest[c[rest] >= got.threshold] if got.threshold is not None else rest[:0]
                person.append((size - len(take)) / size)
                auto_share.append(len(take) / size)
                rate = e[take].mean() if len(take) else 0.0
                true_err.append(rate)
                covered += rate <= (got.bound or 0.0)
            print(
                f"| {E:g} | {n} | {np.mean(person):.3f} | {np.mean(auto_share):.3f} | {100 * np.mean(true_err):.2f}% | "
                f"{covered} of {draws} |",
                flush=True,
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2], help="demo worlds (its settings, bigger)")
    ap.add_argument("--videos", type=int, default=32, help="videos per category of the demo worlds (the demo: 8)")
    ap.add_argument(
        "--heldout-videos", type=int, default=24, help="videos per category of the held-out world (0: none)"
    )
    ap.add_argument("--draws", type=int, default=20, help="audit seeds per world and E")
    ap.add_argument("--project", type=int, default=0, help="also project to this many items (a resampling model)")
    ap.add_argument("--project-audits", type=int, nargs="*", default=[300, 1000, 3000])
    args = ap.parse_args()

    import torch

    torch.set_num_threads(2)
    from every9d.pipeline.executors import make_executor

    executor = make_executor("local", 2)
    log = lambda s: print(f"<!-- {s} -->", flush=True)  # noqa: E731
    worlds = [
        (f"demo seed {s}", *_demo_world(args.out / f"demo{s}", s, args.videos, executor, log)) for s in args.seeds
    ]
    if args.heldout_videos:
        worlds.append(("held-out", *_heldout_world(args.out / "heldout", args.heldout_videos, executor, log)))
    executor.close() if hasattr(executor, "close") else None
    print(
        "| world | protocol | accepted | person decisions per accepted | references per accepted | auto-accepted | "
        "error rate of accepted | draws with auto | bound covered the true rate |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    if args.project:
        truths = {ws_path: truth for _, ws_path, truth in worlds}
        project([w for _, w, _ in worlds], args.project, args.project_audits, args.draws, truths.get)
        return
    for name, ws_path, truth in worlds:
        for r in world_rows(name, ws_path, truth, args.draws, log):
            cov = f"{r['covered']} of {r['draws']}" if "draws" in r else ""
            print(
                f"| {r['world']} | {r['protocol']} | {r['accepted']:.1f} | {r['person'] / r['accepted']:.3f} | "
                f"{r['refs'] / r['accepted']:.3f} | {r['auto']:.1f} | {100 * r['wrong'] / r['accepted']:.2f}% | "
                f"{r.get('with_auto', '')}{'/' + str(r['draws']) if 'draws' in r else ''} | {cov} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
