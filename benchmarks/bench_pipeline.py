"""Pipeline throughput on the synthetic world, and its projection to 109K videos.

Runs one iteration of the loop (reconstruct -> cluster -> simulated annotation -> align ->
simulated verification) on a freshly generated world with the demo's pipeline config, twice from
scratch: in one process (the baseline) and on a local process pool of `--workers` processes, and
reports videos per hour (per-video work: reconstruct + featurize + embed + align + verify).
The projection to the paper's 109K videos assumes the per-video work scales linearly over
workers (it is embarrassingly parallel; the driver only records results) and adds the measured
clustering time of benchmarks/bench_clustering.py (given with --cluster-seconds).

    .venv/bin/python benchmarks/bench_pipeline.py                  # 4 categories x 4 videos
    .venv/bin/python benchmarks/bench_pipeline.py --categories 6 --videos 4 --workers 2
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def one_run(world: Path, ws_dir: Path, executor, budget: int) -> dict:
    from every9d.demo import DEMO_PIPELINE_CONFIG
    from every9d.pipeline.simulation import simulate_annotations, simulate_verification
    from every9d.pipeline.stages import init_workspace, run_align, run_cluster, run_reconstruct

    ws, _, _ = init_workspace(ws_dir, world, "synth", DEMO_PIPELINE_CONFIG)
    t = {}
    t0 = time.perf_counter()
    rep = run_reconstruct(ws, executor)
    t["reconstruct"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    run_cluster(ws, budget=budget)
    t["cluster"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    simulate_annotations(ws)
    t["annotate (sim)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    run_align(ws, executor)
    t["align"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    simulate_verification(ws)
    t["verify (sim)"] = time.perf_counter() - t0
    t["total"] = sum(t.values())
    t["videos"] = rep.done
    return t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--categories", type=int, default=4)
    ap.add_argument("--videos", type=int, default=4, help="videos per category")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--size", type=int, default=112)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--cluster-seconds", type=float, default=47.5, help="109K x 1024 -> 1000 clustering time (bench_clustering.py)"
    )
    ap.add_argument(
        "--ray-workers", type=int, nargs="*", default=[16, 64, 256], help="worker CPUs for the Ray projection"
    )
    args = ap.parse_args()

    from every9d.data.synthetic import CATEGORIES, SynthConfig, generate_world
    from every9d.pipeline.executors import ProcessExecutor, SerialExecutor

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        generate_world(
            tmp / "world",
            SynthConfig(
                categories=CATEGORIES[: args.categories],
                videos_per_category=args.videos,
                frames=args.frames,
                size=args.size,
                n_bad=1,
                workers=args.workers,
                progress=False,
            ),
        )
        n = args.categories * args.videos
        print(
            f"world: {n} videos, {args.frames} frames, {args.size} px (generated in {time.perf_counter() - t0:.0f} s)"
        )
        # One thread per process in both runs: torch's default of one thread per core makes its
        # small per-video ops spin against each other (and against the pool) on a busy machine.
        import torch

        torch.set_num_threads(1)
        runs = {}
        for name, ex in (
            ("serial (1 process)", SerialExecutor()),
            (f"process pool ({args.workers})", ProcessExecutor(args.workers)),
        ):
            try:
                runs[name] = one_run(tmp / "world", tmp / name.split()[0], ex, budget=args.categories)
            finally:
                ex.close()
        keys = ["reconstruct", "cluster", "annotate (sim)", "align", "verify (sim)", "total"]
        print(f"{'stage (s)':22s}" + "".join(f"{k:>16s}" for k in runs))
        for k in keys:
            print(f"{k:22s}" + "".join(f"{r[k]:16.1f}" for r in runs.values()))
        per_hour = {k: 3600 * r["videos"] / r["total"] for k, r in runs.items()}
        print(f"{'videos / hour':22s}" + "".join(f"{v:16.0f}" for v in per_hour.values()))
        base, pool = list(per_hour.values())
        print(f"speed-up of the pool over the serial baseline: {pool / base:.2f}x")

        serial = list(runs.values())[0]
        cpu_s = (serial["reconstruct"] + serial["align"] + serial["annotate (sim)"] + serial["verify (sim)"]) / serial[
            "videos"
        ]
        print(f"\nper-video work (serial): {cpu_s:.2f} CPU-seconds")
        N = 109_000
        print(f"projection to {N} videos (one iteration; + {args.cluster_seconds:.0f} s clustering):")
        for cpus in dict.fromkeys([args.workers, 16] + list(args.ray_workers)):
            hours = (N * cpu_s / cpus + args.cluster_seconds) / 3600
            where = (
                "this machine"
                if cpus == args.workers
                else ("one 16-core machine" if cpus == 16 else f"{cpus} Ray worker CPUs")
            )
            print(f"  {where:24s} {hours:8.1f} h")


if __name__ == "__main__":
    main()
