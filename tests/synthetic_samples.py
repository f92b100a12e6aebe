"""Samples and batches in the SAMPLES.md contract (the export's per-frame crops) from the synthetic world.

For tests and benchmarks of `every9d.model` while the real path, `every9d.export` and its loader, is
built elsewhere. Each frame of a (good) synthetic video becomes one sample: the frame cropped to a
square box around its mask's bounding box (enlarged by `margin`, zero-padded outside the image),
with the crop's intrinsics, its exact depth and mask and its ground-truth cam_from_obj pose.
`collate(samples, size)` resizes the square crops to size x size (rgb bilinear, depth and mask
nearest) and scales K exactly (the principal point is measured from the pixel corner).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

MIN_MASK_PIXELS = 40


def square_box(mask: np.ndarray, margin: float = 0.15) -> tuple[int, int, int, int]:
    """[x0, y0, x1, y1) square around the mask's bounding box, each side enlarged by `margin` of the box."""
    ys, xs = np.nonzero(mask)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = int(np.ceil(max(x1 - x0, y1 - y0) * (1 + 2 * margin)))
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    bx, by = int(np.floor(cx - side / 2)), int(np.floor(cy - side / 2))
    return bx, by, bx + side, by + side


def crop(a: np.ndarray, box) -> np.ndarray:
    x0, y0, x1, y1 = box
    H, W = a.shape[:2]
    out = np.zeros((y1 - y0, x1 - x0) + a.shape[2:], dtype=a.dtype)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = a[sy0:sy1, sx0:sx1]
    return out


def world_samples(
    root: Path, test_videos: int = 1, frames: int | None = None, max_size: int | None = 96, margin: float = 0.15
) -> list[dict]:
    """Per-frame sample dicts (SAMPLES.md loader output) of every good video of a synthetic world.

    The last `test_videos` videos of each category are the test split; `frames` spreads that many
    frames over each video (all if None); crops larger than `max_size` are resized down to it."""
    from PIL import Image

    from every9d.data.synthetic.layout import list_sequences, load_sequence
    from every9d.orientation.rules import rule_for
    from every9d.orientation.symmetry import group_for

    seqs = [load_sequence(root, v) for v in list_sequences(root)]
    seqs = [s for s in seqs if not s.meta.get("bad")]
    by_cat: dict[str, list] = {}
    for s in seqs:
        by_cat.setdefault(s.category, []).append(s.video_id)
    test = {v for vids in by_cat.values() for v in vids[len(vids) - test_videos :]}
    out = []
    for seq in seqs:
        sub = seq.sample(frames)
        for i in range(len(sub)):
            mask = sub.mask(i) > 0.5
            if mask.sum() < MIN_MASK_PIXELS:
                continue
            rgb, depth, cam, pose = sub.image(i), sub.depth(i), sub.cameras[i], sub.gt_pose(i)
            box = square_box(mask, margin)
            c_rgb, c_depth, c_mask = crop(rgb, box), crop(depth.astype(np.float32), box), crop(mask, box)
            K = cam.K.copy()
            K[0, 2] -= box[0]
            K[1, 2] -= box[1]
            side = box[2] - box[0]
            if max_size is not None and side > max_size:
                f = max_size / side
                c_rgb = np.asarray(Image.fromarray(c_rgb).resize((max_size, max_size), Image.BILINEAR))
                c_depth = np.asarray(Image.fromarray(c_depth).resize((max_size, max_size), Image.NEAREST))
                c_mask = np.asarray(Image.fromarray(c_mask).resize((max_size, max_size), Image.NEAREST))
                K[:2] *= f
            frame = int(sub.frame_numbers[i])
            out.append(
                {
                    "key": f"{seq.video_id}/{frame:06d}",
                    "rgb": c_rgb,
                    "depth": c_depth.astype(np.float32),
                    "mask": c_mask.astype(bool),
                    "video_id": seq.video_id,
                    "frame": frame,
                    "category": seq.category,
                    "rule": rule_for(seq.category).text,
                    "symmetry": group_for(seq.category).name,
                    "K": K.tolist(),
                    "R": pose.R.tolist(),
                    "t": pose.t.tolist(),
                    "extent": pose.extent.tolist(),
                    "crop_box": list(box),
                    "image_size": [cam.width, cam.height],
                    "depth_scale": 1.0,
                    "has_depth": True,
                    "split": "test" if seq.video_id in test else "train",
                    "schema_version": 1,
                }
            )
    return out


def collate(samples: list[dict], size: int) -> dict:
    """The SAMPLES.md batch dict of square crops resized to size x size."""
    import torch
    import torch.nn.functional as F

    rgbs, depths, masks, Ks = [], [], [], []
    for s in samples:
        side = s["rgb"].shape[0]
        rgb = (
            torch.from_numpy(np.array(s["rgb"])).permute(2, 0, 1).float()[None] / 255.0
        )  # copies: PIL arrays are read-only
        depth = torch.from_numpy(np.array(s["depth"]))[None, None]
        mask = torch.from_numpy(np.array(s["mask"])).float()[None, None]
        if side != size:
            rgb = F.interpolate(rgb, size=(size, size), mode="bilinear", align_corners=False, antialias=side > size)
            depth = F.interpolate(depth, size=(size, size), mode="nearest")
            mask = F.interpolate(mask, size=(size, size), mode="nearest")
        K = np.asarray(s["K"], dtype=np.float64).copy()
        K[:2] *= size / side
        rgbs.append(rgb.clamp(0, 1))
        depths.append(depth)
        masks.append(mask)
        Ks.append(torch.from_numpy(K).float())
    f32 = lambda key: torch.tensor(np.array([s[key] for s in samples]), dtype=torch.float32)  # noqa: E731
    return {
        "rgb": torch.cat(rgbs),
        "depth": torch.cat(depths),
        "mask": torch.cat(masks),
        "K": torch.stack(Ks),
        "R": f32("R"),
        "t": f32("t"),
        "extent": f32("extent"),
        "has_depth": torch.tensor([bool(s["has_depth"]) for s in samples]),
        "has_translation": torch.ones(len(samples), dtype=torch.bool),
        "category": [s["category"] for s in samples],
        "symmetry": [s["symmetry"] for s in samples],
        "key": [s["key"] for s in samples],
    }


def make_batches(samples: list[dict], batch_size: int, size: int, seed: int | None = None) -> list[dict]:
    """Batches (each with "image_id" as every9d.model.data adds it), in a seeded random order if `seed`."""
    order = np.arange(len(samples))
    if seed is not None:
        order = np.random.default_rng(seed).permutation(len(samples))
    out = []
    for i in range(0, len(order), batch_size):
        chunk = [samples[j] for j in order[i : i + batch_size]]
        b = collate(chunk, size)
        b["image_id"] = [f"{s['video_id']}/{s['frame']}" for s in chunk]
        out.append(b)
    return out


def gt_records(samples: list[dict]) -> list[dict]:
    """Evaluator ground truth of the samples (as the export's gt/*.jsonl)."""
    return [
        {
            "image_id": f"{s['video_id']}/{s['frame']}",
            "category": s["category"],
            "R": s["R"],
            "t": s["t"],
            "extent": s["extent"],
        }
        for s in samples
    ]


def tiny_world(root: Path, categories=("mug", "bottle"), videos: int = 2, frames: int = 6, size: int = 64) -> Path:
    from every9d.data.synthetic import SynthConfig, generate_world

    if not (root / "world.json").exists():
        generate_world(
            root,
            SynthConfig(
                categories=tuple(categories),
                videos_per_category=videos,
                frames=frames,
                size=size,
                n_bad=0,
                clutter=False,
                shadows=False,
                progress=False,
            ),
        )
    return root
