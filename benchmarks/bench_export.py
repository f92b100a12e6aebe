"""Export and loader throughput (frames/s) against reading the same frames from the dataset folder
directly, in the same run on the same synthetic world.

    PYTHONPATH=src .venv/bin/python benchmarks/bench_export.py [--categories 6] [--videos 4] [--frames 32]
        [--size 192] [--workers 2] [--world DIR]

Rows (frames per second of wall time, CPU seconds per frame; the machine is shared, CPU is steadier):
- read (baseline): load_sequence + decode image, mask and depth of every frame (what any consumer pays);
- read + crop: the baseline plus the square mask crop of every frame (what a loader reading the dataset
  folder would do per sample, no encoding);
- export: `export_dataset` of the ground truth (reads, crops, encodes JPEG/PNG, writes Parquet, shards,
  sidecar);
- loader: `ShardDataset` over the train shards, decoding samples (one process), then collated to 224 px
  batches of 32 in one process and through a DataLoader with `--workers` workers.
Then the traced peak memory of exporting half of the videos and all of them (it should not grow).
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
import tracemalloc
from pathlib import Path

from every9d.data.loaders import list_sequences, load_sequence
from every9d.export import crops
from every9d.export.dataset import export_dataset
from every9d.export.from_ground_truth import ground_truth_input
from every9d.export.inputs import ExportOptions


def timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    n = fn()
    return n, time.perf_counter() - wall, time.process_time() - cpu


def read_all(root: Path, ids: list[str], crop: bool) -> int:
    n = 0
    for vid in ids:
        seq = load_sequence(root, "synth", vid)
        for i in range(len(seq)):
            img, mask, depth = seq.image(i), seq.mask(i), seq.depth(i)
            if crop:
                box = crops.square_box(crops.mask_bbox(mask), 0.1)
                side = crops.stored_side(box[2] - box[0], 512)
                crops.resize_rgb(crops.crop_padded(img, box), side)
                crops.resize_nearest(crops.crop_padded(mask > 0.5, box), side)
                crops.resize_nearest(crops.crop_padded(depth, box), side)
            n += 1
    return n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--categories", type=int, default=6)
    ap.add_argument("--videos", type=int, default=4, help="videos per category")
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--world", type=Path, default=None, help="reuse (or write) the synthetic world here")
    args = ap.parse_args()

    import torch
    from torch.utils.data import DataLoader

    from every9d.data.synthetic import CATEGORIES, SynthConfig, generate_world
    from every9d.export.loader import ShardDataset

    torch.set_num_threads(1)
    tmp = tempfile.TemporaryDirectory()
    root = args.world or Path(tmp.name) / "world"
    if not (root / "world.json").is_file():
        generate_world(
            root,
            SynthConfig(
                categories=CATEGORIES[: args.categories],
                videos_per_category=args.videos,
                frames=args.frames,
                size=args.size,
                n_bad=0,
                overwrite=True,
                progress=False,
            ),
        )
    ids = list_sequences(root, "synth")
    read_all(root, ids[:1], crop=True)  # warm-up: imports, file cache
    rows = []
    n, wall, cpu = timed(lambda: read_all(root, ids, crop=False))
    rows.append(("read (baseline)", n, wall, cpu))
    base_rate = n / wall
    n, wall, cpu = timed(lambda: read_all(root, ids, crop=True))
    rows.append(("read + crop", n, wall, cpu))

    out = Path(tmp.name) / "DIR"
    options = ExportOptions(min_videos=min(args.videos, 3), test_videos=1, progress=False)
    rep, wall, cpu = timed(lambda: export_dataset(ground_truth_input(root), out, options))
    rows.append(("export", rep.n_frames, wall, cpu))
    mb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6

    ds = ShardDataset(out, "train", seed=0)
    n, wall, cpu = timed(lambda: sum(1 for _ in ds))
    rows.append(("loader: samples, 1 process", n, wall, cpu))
    dsb = ShardDataset(out, "train", seed=0, batch_size=32, image_size=224)
    n, wall, cpu = timed(lambda: sum(len(b["key"]) for b in dsb))
    rows.append(("loader: 224 px batches, 1 process", n, wall, cpu))
    n, wall, cpu = timed(lambda: sum(len(b["key"]) for b in DataLoader(dsb, batch_size=None, num_workers=args.workers)))
    rows.append((f"loader: 224 px batches, {args.workers} workers", n, wall, float("nan")))

    print(
        f"{len(ids)} videos x {args.frames} frames of {args.size} px ({len(ids) * args.frames} frames); "
        f"export {mb:.1f} MB ({rep.n_train_samples} train + {rep.n_test_samples} test samples)"
    )
    print(f"{'what':36s} {'frames':>7s} {'frames/s':>9s} {'x read':>7s} {'cpu ms/frame':>13s}")
    for name, n, wall, cpu in rows:
        print(f"{name:36s} {n:7d} {n / wall:9.1f} {n / wall / base_rate:7.2f} {1000 * cpu / n:13.2f}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS of this process: {peak:.0f} MB")

    # memory is bounded by one video, not the dataset: traced peak of exporting half vs all the videos
    for part in (ids[: len(ids) // 2], ids):
        tracemalloc.start()
        export_dataset(ground_truth_input(root, video_ids=part), Path(tmp.name) / f"M{len(part)}", options)
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        print(f"export of {len(part):3d} videos: peak traced Python/numpy memory {top / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
