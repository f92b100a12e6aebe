"""Seconds per 32-frame video per stage (reconstruct, build_surface, project_features,
video_embedding) and peak memory, on the synthetic world, for several feature backends in one run.

Stages: reconstruct (dataset backend), build_surface, project_features, video_embedding (its own
pass), shared_pass (project_features + embedding from the same forward pass, embedding_source=
"projection"), dense_32_frames (the network alone on 32 crops). "feat total" = project_features +
video_embedding. Each variant runs in its own subprocess (torch limited to --threads threads) so its peak RSS
(resource.ru_maxrss) is its own; tracemalloc gives the peak of Python/numpy allocations per stage
(torch's own buffers are not traced, the RSS includes them). The rgb backend is the baseline.
Wall seconds depend on what else runs on the machine, so CPU seconds (process_time, all threads)
are printed too.

    .venv/bin/python benchmarks/bench_video_stages.py --videos 3 --threads 2
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

VARIANTS = {
    "rgb": {"backend": "rgb", "backend_options": {}},
    "effnet-s16": {"backend": "efficientnet-lite0", "backend_options": {"dense_stride": 16}},
    "effnet-s8": {"backend": "efficientnet-lite0", "backend_options": {"dense_stride": 8}},
    # the projection's maps pooled over four quarter turns of every crop (FeatureConfig.rotation_pooling)
    "effnet-s16-rot4": {
        "backend": "efficientnet-lite0",
        "backend_options": {"dense_stride": 16},
        "rotation_pooling": 4,
    },
}


def worker(root: str, videos: list[str], variant: str, threads: int, image_size: int) -> dict:
    import resource
    import tracemalloc
    from dataclasses import replace

    import torch

    torch.set_num_threads(threads)
    from every9d.data.loaders import load_sequence
    from every9d.features import FeatureConfig, get_extractor, project_features, video_embedding
    from every9d.reconstruction import ReconstructionConfig, build_surface, reconstruct

    cfg = FeatureConfig(image_size=image_size, **VARIANTS[variant])
    t = time.perf_counter()
    ext = get_extractor(cfg.backend, **cfg.extractor_options())
    load_s = time.perf_counter() - t
    rows = []
    for vid in videos:
        seq = load_sequence(Path(root), "synth", vid)
        row = {"video": vid, "frames": len(seq)}

        def timed(name, fn):
            tracemalloc.start()
            t0, c0 = time.perf_counter(), time.process_time()
            out = fn()
            row[name] = time.perf_counter() - t0
            row[name + "_cpu"] = time.process_time() - c0
            row[name + "_py_peak_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
            tracemalloc.stop()
            return out

        recon = timed(
            "reconstruct", lambda: reconstruct(seq, ReconstructionConfig(backend="dataset", sample_frames=32))
        )
        mesh = timed("build_surface", lambda: build_surface(recon.object_points))
        surf = timed("project_features", lambda: project_features(seq, recon, mesh, cfg, extractor=ext))
        # the appearance pass (the default embedding adds the surface's shape descriptor, not timed here)
        timed("video_embedding", lambda: video_embedding(seq, replace(cfg, embedding="appearance"), extractor=ext))
        # embedding_source="projection": dense maps and embedding from one network pass
        from every9d.features.embedding import pool_from_projection

        timed(
            "shared_pass",
            lambda: pool_from_projection(
                project_features(seq, recon, mesh, cfg, extractor=ext, with_global=True)[1], cfg
            ),
        )
        # the network alone on the 32 projection crops' size, for the "~1 s per 32 frames" target
        import numpy as np

        S = ext.input_size(image_size, image_size)[0]
        x = np.random.default_rng(0).integers(0, 255, (32, S, S, 3), dtype=np.uint8)
        timed("dense_32_frames", lambda: ext.dense(x))
        row.update(
            vertices=int(surf.n_vertices),
            views=int(surf.features.shape[1]),
            dim=int(surf.feature_dim),
            observed=float(surf.meta["observed_fraction"]),
            cameras=len(recon.cameras),
        )
        rows.append(row)
    return {
        "variant": variant,
        "load_s": load_s,
        "rows": rows,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--videos", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--size", type=int, default=192, help="synthetic frame size in pixels")
    ap.add_argument("--image-size", type=int, default=224, help="network input size")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--world", default=None, help="an existing synthetic world (else one is generated)")
    ap.add_argument("--worker", nargs=3, metavar=("ROOT", "VIDEOS", "VARIANT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        root, vids, variant = args.worker
        print(json.dumps(worker(root, vids.split(","), variant, args.threads, args.image_size)))
        return

    from every9d.data.synthetic import SynthConfig, generate_world

    tmp = tempfile.TemporaryDirectory() if args.world is None else None
    root = Path(args.world or tmp.name) / "world"
    cats = ("mug", "chair", "car automobile", "shoe", "bottle", "laptop computer")[: max(1, args.videos)]
    t = time.perf_counter()
    if args.world is None:
        ids = generate_world(
            root,
            SynthConfig(categories=cats, videos_per_category=1, frames=32, size=args.size, n_bad=0, progress=False),
        )
    else:
        from every9d.data.loaders import list_sequences

        ids = list_sequences(root, "synth")
    ids = ids[: args.videos]
    print(f"load average before the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"world: {len(ids)} videos x 32 frames at {args.size} px ({time.perf_counter() - t:.1f} s to generate)")
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    results = []
    for variant in args.variants.split(","):
        cmd = [
            sys.executable,
            __file__,
            "--threads",
            str(args.threads),
            "--image-size",
            str(args.image_size),
            "--worker",
            str(root),
            ",".join(ids),
            variant,
        ]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))

    stages = ["reconstruct", "build_surface", "project_features", "video_embedding", "shared_pass", "dense_32_frames"]
    base = results[0]
    mean = lambda res, k: sum(r[k] for r in res["rows"]) / len(res["rows"])
    print(f"\nseconds per video (mean of {len(ids)}), {args.threads} threads, network input {args.image_size} px")
    print(
        f"{'variant':12s}"
        + "".join(f"{s:>17s}" for s in stages)
        + f"{'feat total':>12s}{'x base':>8s}{'peak RSS MB':>13s}"
    )
    for res in results:
        tot = mean(res, "project_features") + mean(res, "video_embedding")
        btot = mean(base, "project_features") + mean(base, "video_embedding")
        print(
            f"{res['variant']:12s}"
            + "".join(f"{mean(res, s):17.3f}" for s in stages)
            + f"{tot:12.3f}{tot / btot:8.1f}{res['peak_rss_mb']:13.0f}"
        )
    print("\nCPU seconds per video (all threads; robust to other load on the machine):")
    for res in results:
        print(f"{res['variant']:12s}" + "".join(f"{mean(res, s + '_cpu'):17.3f}" for s in stages))
    print("\nPython/numpy peak (tracemalloc, MB, max over videos):")
    for res in results:
        print(
            f"{res['variant']:12s}" + "".join(f"{max(r[s + '_py_peak_mb'] for r in res['rows']):17.1f}" for s in stages)
        )
    r0 = results[-1]["rows"][0]
    print(
        f"\nsurface: {r0['vertices']} vertices, K={r0['views']} views, D={r0['dim']}, "
        f"{r0['observed']:.0%} observed, {r0['cameras']} cameras; backend load {results[-1]['load_s']:.2f} s"
    )
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
