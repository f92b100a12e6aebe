"""The pair-alignment cache (`pipeline.tasks.PairCache`): the loop's time with it and without it.

The reference choice aligns a sample of each cluster to its candidates, the align stage aligns every
member to its own and its nearest references, and the cycle checks align members to one another:
steps that share pairs. The cache computes each pair once. This script generates a synthetic world,
reconstructs it once, and runs the same simulated loop (the demo's pipeline config and budgets: k
references, then k / 2) twice from the reconstructions, each on its own copy of the artifacts:
without the cache (`--set alignment.pair_cache=false`, the baseline) and with it. It prints each run's seconds
of the cluster and align stages, the ratio, the pairs the cache stored, and whether both runs
recorded the same alignments and poses (they must: a cached pair is the pair recomputed).

    .venv/bin/python benchmarks/bench_pair_cache.py                      # 6 categories x 6 videos
    .venv/bin/python benchmarks/bench_pair_cache.py --categories 12 --videos 8 --workers 2
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path


def loop(world: Path, ws_dir: Path, artifacts: Path, budgets: list[int], workers: int, seed: int, cache: bool) -> dict:
    """The simulated loop on `world` with the pair cache on or off (`AlignConfig.pair_cache`): seconds and records."""
    from every9d.demo import DEMO_PIPELINE_CONFIG
    from every9d.pipeline.executors import ProcessExecutor, SerialExecutor
    from every9d.pipeline.iterate import run_simulated_loop
    from every9d.pipeline.stages import init_workspace, run_reconstruct

    config = {**DEMO_PIPELINE_CONFIG, "alignment": {**DEMO_PIPELINE_CONFIG["alignment"], "pair_cache": cache}}
    ws, _, _ = init_workspace(ws_dir, world, "synth", config, artifacts=artifacts)
    ex = SerialExecutor() if workers <= 1 else ProcessExecutor(workers)
    try:
        run_reconstruct(ws, ex)  # every reconstruction is in the copied artifacts: cache hits
        t0 = time.perf_counter()
        n_it = run_simulated_loop(ws, budgets, ex, seed=seed)
        seconds = time.perf_counter() - t0
    finally:
        ex.close()
    records = {}
    for it in ws.iterations()[:n_it]:
        for vid, a in ws.alignments(it).items():
            pose = ws.pose(it, vid)
            records[(it, vid)] = (
                a.reference,
                a.ok,
                None if a.ref_from_src is None else a.ref_from_src.matrix.tobytes(),
                None if pose is None else pose.world_from_obj.matrix.tobytes(),
            )
    pairs = sum(1 for _ in artifacts.rglob("pair-*.json"))
    return {"seconds": seconds, "records": records, "pairs": pairs, "iterations": n_it}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--categories", type=int, default=6)
    ap.add_argument("--videos", type=int, default=6, help="videos per category")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--size", type=int, default=112)
    ap.add_argument("--seed", type=int, default=0, help="world and clustering seed")
    ap.add_argument("--workers", type=int, default=1, help="1: in this process (the steadiest timings)")
    args = ap.parse_args()

    import torch

    from every9d.data.synthetic import CATEGORIES, SynthConfig, generate_world
    from every9d.demo import DEMO_PIPELINE_CONFIG
    from every9d.pipeline.stages import init_workspace, run_reconstruct

    torch.set_num_threads(1)  # as the pool's workers run (bench_pipeline.py)
    k = args.categories
    budgets = [k, max(1, k // 2)]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        generate_world(
            tmp / "world",
            SynthConfig(
                categories=CATEGORIES[:k],
                videos_per_category=args.videos,
                frames=args.frames,
                size=args.size,
                n_bad=1,
                seed=args.seed,
                progress=False,
            ),
        )
        ws, _, _ = init_workspace(tmp / "recon", tmp / "world", "synth", DEMO_PIPELINE_CONFIG, artifacts=tmp / "art")
        t0 = time.perf_counter()
        run_reconstruct(ws)
        print(
            f"world: {k * args.videos} videos of {k} categories, reconstructed in {time.perf_counter() - t0:.0f} s; "
            f"loop budgets {budgets[0]} + {budgets[1]}, {args.workers} worker(s)"
        )
        runs = {}
        for mode in ("off", "on"):  # the baseline first: the machine is as warm for the cache's run
            shutil.copytree(tmp / "art", tmp / f"art-{mode}")
            runs[mode] = loop(
                tmp / "world", tmp / f"ws-{mode}", tmp / f"art-{mode}", budgets, args.workers, args.seed, mode == "on"
            )
        off, on = runs["off"], runs["on"]
        print(f"{'':34s}{'no cache (baseline)':>22s}{'pair cache':>14s}")
        print(f"{'cluster + align, 2 iterations (s)':34s}{off['seconds']:22.1f}{on['seconds']:14.1f}")
        print(f"{'pair files stored':34s}{off['pairs']:22d}{on['pairs']:14d}")
        print(f"time with the cache / without: {on['seconds'] / off['seconds']:.2f}")
        same = off["records"] == on["records"] and off["iterations"] == on["iterations"]
        print(
            f"alignments and poses of {len(on['records'])} (iteration, video) records identical: "
            f"{'yes' if same else 'NO'}"
        )
        if not same:
            diff = [key for key in on["records"] if off["records"].get(key) != on["records"][key]]
            print(f"  differing: {diff[:10]}")
            raise SystemExit(1)


if __name__ == "__main__":
    main()
