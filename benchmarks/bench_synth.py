"""Seconds per synthetic video at the default settings, against smaller/larger images and the cost
of the options (shadows, anti-aliasing), measured in the same run on the same categories.

    .venv/bin/python benchmarks/bench_synth.py [--videos N] [--frames F]

Reports wall and CPU (process) seconds per video; the machine is shared, so CPU time is the steadier
figure. The default (size 192, no supersampling, shadows) is the baseline row.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from every9d.data.synthetic import CATEGORIES, SynthConfig, generate_video, plan_videos


def time_config(cfg: SynthConfig, n_videos: int) -> tuple[float, float, float]:
    """(wall s/video, cpu s/video, MB/video) over the first `n_videos` videos of `cfg`."""
    specs = plan_videos(cfg)[:n_videos]
    with tempfile.TemporaryDirectory() as d:
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for s in specs:
            generate_video(Path(d), s, cfg)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        mb = sum(p.stat().st_size for p in Path(d).rglob("*") if p.is_file()) / 1e6
    return wall / len(specs), cpu / len(specs), mb / len(specs)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--videos", type=int, default=len(CATEGORIES), help="videos per setting (one per category by default)"
    )
    ap.add_argument("--frames", type=int, default=SynthConfig().frames)
    args = ap.parse_args()
    base = SynthConfig(videos_per_category=1, n_bad=0, frames=args.frames, progress=False)
    # warm-up: imports and first Embree scene
    time_config(replace(base, size=32, frames=2), 1)
    rows = [
        ("default (192 px)", base),
        ("128 px", replace(base, size=128)),
        ("256 px", replace(base, size=256)),
        ("192 px, no shadows", replace(base, shadows=False)),
        ("192 px, 2x2 anti-aliasing", replace(base, supersample=2)),
        ("192 px, png images", replace(base, image_format="png")),
    ]
    print(
        f"{args.videos} videos x {args.frames} frames per setting (one per category: {', '.join(CATEGORIES[: args.videos])})"
    )
    print(f"{'setting':28s} {'wall s/video':>12s} {'cpu s/video':>12s} {'x default':>10s} {'MB/video':>9s}")
    ref = None
    for name, cfg in rows:
        wall, cpu, mb = time_config(cfg, args.videos)
        ref = ref or cpu
        print(f"{name:28s} {wall:12.2f} {cpu:12.2f} {cpu / ref:10.2f} {mb:9.2f}")
    n_demo = 100
    print(
        f"\nestimate for a {n_demo}-video world at the default on 2 workers: {n_demo * ref / 2:.0f} s of CPU per core"
    )


if __name__ == "__main__":
    main()
