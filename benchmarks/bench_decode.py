"""Lazy video decoding (every9d.data.frame_sources.VideoSource) vs decoding the whole video once.

Generates an H.264 mp4 (default 300 frames, 320x240, keyframe every 30 frames), then runs each
mode in its own subprocess so that peak memory is per mode:

- full:        decode every frame into a list (the baseline: what a loader without lazy frames does);
- sequential:  VideoSource.read(k) for k = 0..N-1 (one frame held at a time);
- random:      VideoSource.read at R random positions;
- uniform:     VideoSource.read at Sequence.sample-style uniform positions (n frames);
- undistorted: sequential reads through `every9d.data.undistort.UndistortedSource` (uCO3D's default:
               numpy remap of every frame with a k1/k2 lens model; the map is built once per video).

Reports frames/s and peak memory: the process's peak RSS (VmHWM) minus its RSS just before decoding
(after imports and opening the file), i.e. what decoding added, decoder buffers included.

    .venv/bin/python benchmarks/bench_decode.py [--frames 300] [--width 320] [--height 240]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def make_video(path: Path, n: int, width: int, height: int, gop: int) -> None:
    import av

    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    container = av.open(str(path), mode="w")
    stream = container.add_stream("libx264", rate=30, options={"crf": "23", "preset": "veryfast"})
    stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
    stream.codec_context.gop_size = gop
    for k in range(n):
        img = np.roll(base, 3 * k, axis=1)  # moving texture: realistic inter-frame coding
        img[:, : 4 + k % 50] //= 2
        for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
    container.close()


def _status_kb(field: str) -> float:
    """A field of /proc/self/status in kB (Linux); falls back to ru_maxrss."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return float(line.split()[1])
    except OSError:
        pass
    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def run_mode(mode: str, path: Path, n_random: int, n_uniform: int) -> dict:
    import av  # noqa: F401  (imports are not the decoder's memory)

    from every9d.data.frame_sources import VideoSource, decode_all_frames
    from every9d.data.sequence import uniform_indices

    base_kb = _status_kb("VmRSS")
    t0 = time.perf_counter()
    checksum = 0
    if mode == "full":
        frames = decode_all_frames(path)
        n = len(frames)
        checksum = int(sum(int(f[0, 0, 0]) for f in frames))
        extra = {}
    else:
        src = VideoSource(path)
        reader = src
        if mode == "undistorted":
            from every9d.data.undistort import UndistortedSource, undistortion_maps

            h, w = src.index.height, src.index.width
            K = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]])
            maps, which = undistortion_maps([K], [[-0.08, 0.02] + [0] * 10], (w, h))
            reader = UndistortedSource(src, maps, np.zeros(len(src), np.int64))
        if mode in ("sequential", "undistorted"):
            order = np.arange(len(src))
        elif mode == "random":
            order = np.random.default_rng(1).integers(0, len(src), n_random)
        else:
            order = uniform_indices(len(src), n_uniform)
        for k in order:
            checksum += int(reader.read(int(k))[0, 0, 0])
        n = len(order)
        extra = {"decoded_frames": src.decoded_frames, "seeks": src.seeks}
    dt = time.perf_counter() - t0
    peak_kb = _status_kb("VmHWM")
    return {
        "mode": mode,
        "frames": n,
        "seconds": dt,
        "fps": n / dt,
        "peak_added_mb": (peak_kb - base_kb) / 1024,
        "peak_rss_mb": peak_kb / 1024,
        "checksum": checksum,
        **extra,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--gop", type=int, default=30)
    ap.add_argument("--random", type=int, default=60, help="random reads")
    ap.add_argument("--uniform", type=int, default=30, help="uniformly sampled frames")
    ap.add_argument("--_child", nargs=2, metavar=("MODE", "PATH"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._child:
        print(json.dumps(run_mode(args._child[0], Path(args._child[1]), args.random, args.uniform)))
        return

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mp4"
        make_video(path, args.frames, args.width, args.height, args.gop)
        print(
            f"video: {args.frames} frames {args.width}x{args.height} H.264, keyframe every {args.gop}, {path.stat().st_size / 1e6:.2f} MB"
        )
        results = {}
        for mode in ("full", "sequential", "random", "uniform", "undistorted"):
            out = subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--random",
                    str(args.random),
                    "--uniform",
                    str(args.uniform),
                    "--_child",
                    mode,
                    str(path),
                ],
                check=True,
                capture_output=True,
                text=True,
            )
            results[mode] = json.loads(out.stdout.strip().splitlines()[-1])
    base = results["full"]
    print(
        f"{'mode':11s} {'frames':>6s} {'s':>7s} {'frames/s':>9s} {'fps/full':>8s} {'time/full':>9s} {'+peak MB':>9s} {'peak RSS MB':>12s}  decoder"
    )
    for mode, r in results.items():
        dec = f"decoded {r['decoded_frames']}, seeks {r['seeks']}" if "decoded_frames" in r else "decoded all"
        print(
            f"{mode:11s} {r['frames']:6d} {r['seconds']:7.3f} {r['fps']:9.1f} {r['fps'] / base['fps']:7.2f}x {r['seconds'] / base['seconds']:8.2f}x "
            f"{r['peak_added_mb']:9.1f} {r['peak_rss_mb']:12.1f}  {dec}"
        )
    frame_mb = args.width * args.height * 3 / 2**20
    print(f"(one RGB frame = {frame_mb:.2f} MB; the full decode holds {args.frames} of them)")


if __name__ == "__main__":
    main()
