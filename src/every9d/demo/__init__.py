"""The end-to-end demo: a synthetic world through the whole loop, with the paper's tables.

1. generate a synthetic world (>= 12 categories x >= 8 videos, a few deliberately bad ones);
2. reconstruct every video (cameras, masked cloud, featured surface, embedding);
3. run the loop for 2 iterations with the simulated annotator and verifier (iteration 2
   re-clusters the skipped videos with new references);
4. print (a) the verification statistics per iteration (accept / skip / filter %), (b) references
   annotated per accepted video, (c) symmetry-aware Acc@30 of the accepted per-frame poses against
   ground truth (export -> `every9d.evaluation.evaluate`), and (d) a design-validation table like
   the paper's Table 2 on the same world: ground-truth category grouping vs clustering, random vs
   medoid reference, 1 vs 2 iterations (Acc@30 over all non-bad videos).

The variants of (d) are workspaces of their own that share the per-video artifacts (and any
alignment of the same pair with the same reference annotation), so only alignment reruns. The
demo resumes: rerunning it on the same folder reuses the world, the workspaces and the artifacts.

`run_demos` runs `DemoConfig.seeds` worlds (seeds seed, seed + 1, ...; each in OUT/seed_<s> when
there are several), prints every table as mean +- spread over them, and writes
OUT/demo_report.json (`REPORT_KEYS`, fractions in [0, 1] except references per accepted video):

    {"seeds": [...], "per_seed": [{...}, ...], "mean": {...}, "spread": {...}}

spread is the sample standard deviation over the seeds (0 for one seed). Each world's results
depend only on its seed: every random draw is seeded, the pool workers run one thread each and
the k-means is bit-identical for any number of threads (benchmarks/RESULTS.md states the
tolerance measured across thread counts, the stand-in for other machines).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

# mask_fraction 0.45 (ReconstructionConfig's default is 0.6): with masks that are off by a pixel or
# two, as real ones are, voting at 0.6 erases thin parts (blades, handles) from the masked cloud;
# on the held-out world with mask errors within-category alignment goes from 66% to 81% of pairs,
# unchanged on clean masks (benchmarks/RESULTS.md, "Held-out check").
DEMO_PIPELINE_CONFIG = {
    "reconstruction": {"sample_frames": 12, "max_points": 4000, "mask_fraction": 0.45},
    "surface": {"target_vertices": 250},
    "features": {
        "backend": "efficientnet-lite0",
        "image_size": 160,
        "embedding_frames": 8,
        "projection_frames": 8,
        "max_views": 6,
    },
    "alignment": {"n_hypotheses": 256, "refine_steps": 10, "max_views": 4, "pca_dim": 16},
}


REPORT_KEYS = (
    "gt_category_random",
    "clustering_random",
    "clustering_medoid",
    "clustering_medoid_2iter",
    "accept_rate",
    "references_per_accepted_video",
)
DESIGN_KEYS = REPORT_KEYS[:4]  # the design rows, in the table's order


@dataclass
class DemoConfig:
    """Size of the demo world and of each iteration's annotation budget.

    budgets: references annotated per iteration of the main run (the first is also the budget of the
    one-iteration rows of the design table; its two-iteration row spends half of it per iteration).
    seeds: worlds to run (`run_demos`), seeds seed, seed + 1, ...
    """

    categories: int = 12
    videos_per_category: int = 8
    frames: int = 16
    size: int = 112
    n_bad: int = 4
    budgets: tuple[int, ...] = (12, 6)
    workers: int = 2
    seed: int = 0
    seeds: int = 1
    pipeline: dict = field(default_factory=lambda: json.loads(json.dumps(DEMO_PIPELINE_CONFIG)))


def same_world(out: Path, sc) -> bool:
    """Whether `out` holds a synthetic world generated with the config `sc` (`SynthConfig`): a demo reruns on it."""
    meta = out / "world.json"
    if not meta.is_file():
        return False
    try:
        existing = json.loads(meta.read_text())
    except json.JSONDecodeError:
        return False
    return existing.get("config") == json.loads(json.dumps(sc.to_dict()))


def _world(out: Path, cfg: DemoConfig, log) -> list[str]:
    from every9d.data.synthetic import CATEGORIES, SynthConfig, generate_world
    from every9d.errors import InputError

    if cfg.categories > len(CATEGORIES):
        raise InputError(f"demo: at most {len(CATEGORIES)} categories exist, asked for {cfg.categories}")
    sc = SynthConfig(
        categories=CATEGORIES[: cfg.categories],
        videos_per_category=cfg.videos_per_category,
        frames=cfg.frames,
        size=cfg.size,
        n_bad=cfg.n_bad,
        seed=cfg.seed,
        workers=cfg.workers,
        overwrite=True,
        progress=False,
    )
    if same_world(out, sc):
        from every9d.data.loaders import list_sequences

        log(f"world: reusing {out}")
        return list_sequences(out, "synth")
    t = time.perf_counter()
    ids = generate_world(out, sc)
    log(
        f"world: {len(ids)} videos of {cfg.categories} categories ({cfg.frames} frames, {cfg.size} px, {cfg.n_bad} bad) "
        f"generated in {time.perf_counter() - t:.0f} s"
    )
    return ids


def _workspace(path: Path, world: Path, cfg: DemoConfig, artifacts: Path):
    from every9d.pipeline.stages import init_workspace

    ws, _, failures = init_workspace(path, world, "synth", cfg.pipeline, artifacts=artifacts)
    return ws, failures


def _final_poses(ws) -> dict[str, int]:
    """video -> the iteration whose pose counts: where it was accepted, else its latest pose
    (an accepted video enters no later iteration, so that is also its latest)."""
    out = {}
    for it in ws.iterations():
        for vid in ws.assignments(it):
            if ws.pose(it, vid) is not None:
                out[vid] = it
    return out


def accuracy_report(ws, video_ids: list[str], truth=None):
    """The evaluator's `Report` of the videos' final poses against ground truth (`truth`: kept outside
    the data, `simulation.load_truth_file`), every frame of their reconstruction; a video without a pose
    counts as wrong. Returns (report, videos with a pose)."""
    from every9d.evaluation import evaluate
    from every9d.pipeline.poses import pose_records
    from every9d.pipeline.simulation import gt_records

    chosen = _final_poses(ws)
    preds = [r for vid in video_ids if vid in chosen for r in pose_records(ws, vid, chosen[vid])]
    return evaluate(gt_records(ws, video_ids, truth=truth), preds), sum(1 for v in video_ids if v in chosen)


def accuracy_over(ws, video_ids: list[str], truth=None) -> tuple[dict, int]:
    """`accuracy_report`'s overall figures: (overall dict, videos with a pose)."""
    report, with_pose = accuracy_report(ws, video_ids, truth)
    return report.overall, with_pose


def clustering_purity(ws, iteration: int):
    """`clustering.purity.Purity` of an iteration's clusters against the videos' categories."""
    from every9d.clustering.purity import purity

    assigned = ws.assignments(iteration)
    vids = sorted(assigned)
    refs = [vids.index(r) for r in ws.references(iteration) if r in assigned]
    return purity([ws.video(v).category for v in vids], [assigned[v] for v in vids], refs)


def cycle_check_summary(ws, iteration: int) -> dict:
    """How the cycle checks' flags of an iteration relate to the verifier's skips (its wrong alignments)."""
    checked = ws.cycle_checked(iteration)
    decided = ws.decisions(iteration)
    pairs = [(flag, decided[v].decision == "skip") for v, flag in checked.items() if v in decided]
    flagged = [s for f, s in pairs if f]
    others = [s for f, s in pairs if not f]
    skips = sum(s for _, s in pairs)
    rate = lambda xs: sum(xs) / len(xs) if xs else None  # noqa: E731
    return {
        "checked": len(pairs),
        "flagged": len(flagged),
        "skip_rate_flagged": rate(flagged),
        "skip_rate_unflagged": rate(others),
        "recall": sum(flagged) / skips if skips else None,
    }


def _pct(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}%"


def run_demo(
    out: str | Path, cfg: DemoConfig | None = None, log: Callable[[str], None] = print, progress: bool = False
) -> dict:
    """Run the demo into `out` and print its tables through `log`; returns the numbers."""
    from every9d.data.loaders import load_sequence
    from every9d.export.from_workspace import export_workspace
    from every9d.export.inputs import ExportOptions
    from every9d.pipeline.executors import make_executor
    from every9d.pipeline.iterate import run_simulated_loop
    from every9d.pipeline.stages import run_reconstruct
    from every9d.pipeline.status import _table, iteration_counts, verification_table

    cfg = cfg or DemoConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    world = out / "world"
    ids = _world(world, cfg, log)
    artifacts = out / "artifacts"
    executor = make_executor("local", cfg.workers)
    quiet = lambda s: None  # noqa: E731
    results: dict = {}
    try:
        # ---- main run -------------------------------------------------------------------------
        ws, failures = _workspace(out / "ws", world, cfg, artifacts)
        for f in failures:
            log(f"  could not load: {f}")
        t = time.perf_counter()
        rep = run_reconstruct(ws, executor, progress=progress)
        log(
            f"reconstruct: {rep.done + rep.already} videos ready, {rep.failed} failed ({time.perf_counter() - t:.0f} s)"
        )
        for vid, err in rep.failures:
            log(f"  failed {vid}: {err}")
        t = time.perf_counter()
        n_it = run_simulated_loop(ws, list(cfg.budgets), executor, seed=cfg.seed, progress=progress, log=quiet)
        log(
            f"loop: {n_it} iterations, budgets {' + '.join(map(str, cfg.budgets[:n_it]))} references ({time.perf_counter() - t:.0f} s)"
        )

        bad = {v for v in ids if load_sequence(world, "synth", v).meta.get("bad")}
        good = [v for v in ids if v not in bad and v in set(ws.done_videos("reconstruct"))]
        log("\n(a) verification statistics (simulated verifier; the paper's supplementary table):")
        log(verification_table(ws))

        final = ws.final_decisions()
        accepted = sorted(v for v, d in final.items() if d.decision == "accept")
        n_refs = len(ws.annotations())
        n_chosen = sum(len(ws.references(it)) for it in ws.iterations())
        log(
            f"\n(b) references annotated: {n_refs} ({n_chosen - n_refs} more chosen but filtered as bad) for "
            f"{len(accepted)} accepted videos = {n_refs / max(len(accepted), 1):.3f} references per accepted video "
            f"({len(ids)} videos, {len(bad)} deliberately bad: "
            f"{sum(1 for v in bad if v in final and final[v].decision == 'filter')} of them filtered)"
        )

        # the dataset product (every9d export): 3 test videos per category of at least 6 accepted ones
        ex = export_workspace(
            ws,
            out / "export",
            ExportOptions(min_videos=6, test_videos=3, test_frames=8, shard_size=128, progress=False),
        )
        ex_poses = out / "export" / "poses.jsonl"
        from every9d.evaluation import evaluate, load_records
        from every9d.pipeline.simulation import gt_records

        acc_report = evaluate(gt_records(ws, accepted), load_records(ex_poses))
        o = acc_report.overall
        log(
            f"\n(c) accepted poses vs ground truth ({ex.n_frames} frames of {ex.n_videos} videos, exported to {out / 'export'}, {ex.n_train_samples} train / {ex.n_test_samples} test samples):"
        )
        log(
            f"    Acc@30 sym {_pct(o['acc30_sym'])}  Acc@30 {_pct(o['acc30'])}  3D IoU sym {_pct(o['iou3d_sym'])}  "
            f"median sym error {o['median_err_sym_deg']:.1f} deg (mean over {o['n_categories']} categories)"
        )
        cyc = cycle_check_summary(ws, 1)
        entered = len(ws.assignments(1))
        results.update(
            verification=verification_table(ws),
            references=n_refs,
            accepted=len(accepted),
            accepted_overall=o,
            seed=cfg.seed,
            iterations=[c.fractions() for c in iteration_counts(ws)],
            accept_rate=len(accepted) / max(entered, 1),
            references_per_accepted_video=n_refs / max(len(accepted), 1),
            main_purity=[clustering_purity(ws, it).to_dict() for it in ws.iterations()],
            cycle_checks=cyc,
        )

        # ---- design validation ------------------------------------------------------------------
        b = cfg.budgets[0]
        half = max(1, b // 2)
        variants = [
            ("GT category", "random", [b], "category"),
            ("clustering", "random", [b], "kmeans"),
            ("clustering", "medoid", [b], "kmeans"),
            ("clustering", "medoid", [half, b - half], "kmeans"),
        ]
        rows, table = [], []
        log(
            f"\n(d) design validation (the paper's Table 2) on the same world: Acc@30 over the {len(good)} non-bad videos"
        )
        for i, (grouping, reference, budgets, kind) in enumerate(variants, 1):
            t = time.perf_counter()
            name = f"{kind}-{reference}-{'-'.join(map(str, budgets))}"
            reuse_main = (kind, reference, budgets) == ("kmeans", "medoid", [b]) and list(cfg.budgets[:1]) == [b]
            if reuse_main:
                vws = ws  # the main run's first iteration is this variant: count only its poses
            else:
                # the whole pipeline, cycle checks included: their vote changes poses
                vws, _ = _workspace(out / "variants" / name, world, cfg, artifacts)
                run_reconstruct(vws, executor)  # artifacts are shared: all cache hits
                run_simulated_loop(vws, budgets, executor, grouping=kind, reference=reference, seed=cfg.seed, log=quiet)
            # The main run has more iterations than this row: its later poses must not count here.
            overall, with_pose = _first_iteration_accuracy(vws, good) if reuse_main else accuracy_over(vws, good)
            n_refs_v = sum(len(vws.references(it)) for it in vws.iterations()[: len(budgets)])
            gt_iter = " + ".join(f"{len(vws.references(it))}" for it in vws.iterations()[: len(budgets)])
            pur = [clustering_purity(vws, it) for it in vws.iterations()[: len(budgets)]]
            rows.append(
                [
                    str(i),
                    "Ours" if kind == "kmeans" else "GT category",
                    "yes" if kind == "kmeans" else "no",
                    reference.capitalize(),
                    str(len(budgets)) if len(budgets) > 1 else "-",
                    f"{gt_iter} ({100 * n_refs_v / len(ids) / len(budgets):.1f}%/iter)",
                    _pct(overall["acc30_sym"]),
                    _pct(overall["acc30"]),
                    f"{with_pose}/{len(good)}",
                    " / ".join(f"{p.nmi:.2f} {p.ari:.2f} {len(p.without_reference)}" for p in pur),
                ]
            )
            table.append(
                {
                    "key": DESIGN_KEYS[i - 1],
                    "grouping": kind,
                    "reference": reference,
                    "budgets": budgets,
                    "acc30_sym": overall["acc30_sym"],
                    "acc30": overall["acc30"],
                    "videos_with_pose": with_pose,
                    "purity": [p.to_dict() for p in pur],
                    "seconds": round(time.perf_counter() - t, 1),
                }
            )
        log(
            _table(
                [
                    "#",
                    "Method",
                    "Cat.-agn.",
                    "Ref.",
                    "Iter.",
                    "GT / iter.",
                    "Acc@30 sym",
                    "Acc@30",
                    "with pose",
                    "NMI ARI no-ref per iter.",
                ],
                rows,
            )
        )
        log(
            "    NMI / ARI: cluster purity against the true categories; no-ref: categories none of whose videos is a reference"
        )
        results["design"] = table
        if cyc["checked"]:
            log(
                f"\n(e) cycle checks of iteration 1 (main run): {cyc['flagged']} of {cyc['checked']} aligned members "
                f"flagged as likely skips; the verifier skipped {_pct(cyc['skip_rate_flagged'])} of the flagged and "
                f"{_pct(cyc['skip_rate_unflagged'])} of the others (recall {_pct(cyc['recall'])} of the skips)"
            )
    finally:
        executor.close()
    results["seconds"] = round(time.perf_counter() - t_start, 1)
    results["report"] = seed_report(results)
    log(f"\ndemo finished in {results['seconds']:.0f} s; workspaces in {out} (`every9d status {out / 'ws'}`)")
    (out / "demo_results.json").write_text(json.dumps(results, indent=1, default=str))
    return results


def seed_report(results: dict) -> dict:
    """One world's entry of demo_report.json: the design rows' Acc@30 sym, accept rate, references
    per accepted video."""
    rep = {d["key"]: float(d["acc30_sym"]) for d in results["design"]}
    rep["accept_rate"] = float(results["accept_rate"])
    rep["references_per_accepted_video"] = float(results["references_per_accepted_video"])
    return {k: rep[k] for k in REPORT_KEYS}


def summarize(per_seed: list[dict]) -> tuple[dict, dict]:
    """(mean, spread) over the seeds of every key; spread = sample standard deviation (0 for one)."""
    mean, spread = {}, {}
    for k in per_seed[0]:
        v = np.array([float(r[k]) for r in per_seed], dtype=np.float64)
        mean[k] = float(v.mean())
        spread[k] = float(v.std(ddof=1)) if len(v) > 1 else 0.0
    return mean, spread


def _pm(values, scale: float = 100.0, unit: str = "%", digits: int = 1) -> str:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64) * scale
    if not len(v):
        return "-"
    sd = v.std(ddof=1) if len(v) > 1 else 0.0
    return f"{v.mean():.{digits}f} ± {sd:.{digits}f}{unit}"


def run_demos(
    out: str | Path, cfg: DemoConfig | None = None, log: Callable[[str], None] = print, progress: bool = False
) -> dict:
    """`cfg.seeds` worlds (see the module docstring): per-world demos, mean ± spread tables,
    OUT/demo_report.json. One seed runs in OUT itself, several in OUT/seed_<s>."""
    from every9d.cache import atomic_write
    from every9d.errors import InputError
    from every9d.pipeline.status import _table

    cfg = cfg or DemoConfig()
    if cfg.seeds < 1:
        raise InputError(f"--seeds: expected >= 1, got {cfg.seeds}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = [cfg.seed + i for i in range(cfg.seeds)]
    runs = []
    for s in seeds:
        if len(seeds) == 1:
            runs.append(run_demo(out, replace(cfg, seed=s, seeds=1), log=log, progress=progress))
            continue
        sub = out / f"seed_{s}"
        sub.mkdir(parents=True, exist_ok=True)
        lines: list[str] = []
        r = run_demo(sub, replace(cfg, seed=s, seeds=1), log=lines.append, progress=progress)
        (sub / "demo.log").write_text("\n".join(lines) + "\n")
        rep = r["report"]
        log(
            f"seed {s}: "
            + "  ".join(f"{k} {100 * rep[k]:.1f}%" for k in DESIGN_KEYS)
            + f"  (tables: {sub / 'demo.log'}, {r['seconds']:.0f} s)"
        )
        runs.append(r)
    per_seed = [r["report"] for r in runs]
    mean, spread = summarize(per_seed)
    report = {"seeds": seeds, "per_seed": per_seed, "mean": mean, "spread": spread}
    atomic_write(out / "demo_report.json", lambda tmp: tmp.write_text(json.dumps(report, indent=1)))
    if len(seeds) > 1:
        log(f"\n== mean ± spread over {len(seeds)} worlds (seeds {', '.join(map(str, seeds))}; spread = sample std) ==")
        n_it = max(len(r["iterations"]) for r in runs)
        rows = []
        for i in range(n_it):
            fr = [r["iterations"][i] for r in runs if i < len(r["iterations"])]
            rows.append([str(i + 1)] + [_pm([f[k] for f in fr]) for k in ("accept", "skip", "filter")])
        log("\n(a) verification statistics per iteration (simulated verifier):")
        log(_table(["Iter.", "Accept", "Skipped", "Filtered"], rows))
        log(
            f"\n(b) references per accepted video: {_pm([p['references_per_accepted_video'] for p in per_seed], 1.0, '', 3)}; "
            f"accepted: {_pm([p['accept_rate'] for p in per_seed])} of the videos"
        )
        log(
            f"\n(c) accepted poses: Acc@30 sym {_pm([r['accepted_overall']['acc30_sym'] for r in runs])}  "
            f"Acc@30 {_pm([r['accepted_overall']['acc30'] for r in runs])}  3D IoU sym "
            f"{_pm([r['accepted_overall']['iou3d_sym'] for r in runs])}"
        )
        rows = []
        for i, key in enumerate(DESIGN_KEYS):
            ds = [r["design"][i] for r in runs]
            pur = [d["purity"][0] for d in ds]
            rows.append(
                [
                    str(i + 1),
                    key,
                    _pm([d["acc30_sym"] for d in ds]),
                    _pm([d["acc30"] for d in ds]),
                    _pm([p["nmi"] for p in pur], 1.0, "", 3),
                    _pm([p["ari"] for p in pur], 1.0, "", 3),
                    _pm([len(p["categories_without_reference"]) for p in pur], 1.0, "", 1),
                ]
            )
        log("\n(d) design validation (the paper's Table 2): Acc@30 over the non-bad videos; purity of iteration 1")
        log(_table(["#", "row", "Acc@30 sym", "Acc@30", "NMI", "ARI", "no-ref"], rows))
        cyc = [r["cycle_checks"] for r in runs if r.get("cycle_checks", {}).get("checked")]
        if cyc:
            log(
                f"\n(e) cycle checks of iteration 1: flagged {_pm([c['flagged'] / c['checked'] for c in cyc])} of the "
                f"aligned members; skipped by the verifier: {_pm([c['skip_rate_flagged'] for c in cyc])} of the flagged, "
                f"{_pm([c['skip_rate_unflagged'] for c in cyc])} of the others; recall {_pm([c['recall'] for c in cyc])}"
            )
    log(f"report: {out / 'demo_report.json'}")
    return report


def _first_iteration_accuracy(ws, good: list[str]) -> tuple[dict, int]:
    """Accuracy of the first iteration's poses only (the one-iteration row of a two-iteration run)."""
    from every9d.evaluation import evaluate
    from every9d.pipeline.poses import pose_records
    from every9d.pipeline.simulation import gt_records

    preds = [r for vid in good if ws.pose(1, vid) is not None for r in pose_records(ws, vid, 1)]
    return evaluate(gt_records(ws, good), preds).overall, sum(1 for v in good if ws.pose(1, v) is not None)
