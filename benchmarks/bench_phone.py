"""Phone-style copies of a synthetic world through the whole loop offline: SfM cameras, no masks, no depth
(issue 31), against the same videos with the dataset's cameras, masks and depth.

Rows (one simulated iteration each: a reference per category, the simulated annotator and verifier):
1. "dataset": the default config (the data's cameras, masks and depth);
2. "phone, points": reconstruction.backend=colmap, mask_source=orbit, data.depths=off, and the orbit's SfM
   points projected as the masks (OrbitMaskConfig.silhouettes="points": what there was before);
3. "phone, parallax": the same with silhouettes="parallax" (the support plane's parallax and the visual
   hull, `every9d.reconstruction.plane_parallax`: what "auto" chooses on SfM without depth);
4. "phone cameras, data masks" (not run unless named in --rows): SfM cameras and no depth, but the data's
   masks, which splits the phone rows' loss between the masks and the rest of the SfM path.
The phone rows also register every other frame to the SfM model (register_every=1), so that all frames
are posed as with the dataset's cameras. Printed: videos reconstructed and failed (and why), frames with a
pose per video, symmetry-aware Acc@30 over every posed frame of the reconstructed videos (a reconstructed video
without a pose counts as wrong; a failed one is only counted as failed), accept / skip / filter, seconds.

With `--iou`, first the mask IoU of each silhouette kind against the true masks, per video, on the mapped
frames of the colmap backend (the product's functions on the backend's result): the orbit's points, the
parallax alone and the parallax colour-refined (the default); `--figure PNG` draws one frame per category.

    .venv/bin/python benchmarks/bench_phone.py --out /tmp/e9d/phone [--iou] [--seed 7]
    .venv/bin/python benchmarks/bench_phone.py --out /tmp/e9d/phone_ho --heldout /tmp/e9d_heldout --rows dataset "phone, parallax"
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

CATEGORIES = ("mug", "bowl", "shoe", "book", "bottle", "apple")
# COLMAP's mapper thresholds loosened for small frames (benchmarks/RESULTS.md, "SfM on small frames")
LOOSE = {"init_min_num_inliers": 50, "abs_pose_min_num_inliers": 15, "min_num_matches": 10, "init_min_tri_angle": 8.0}


def phone_config(silhouettes: str, threads: int, mask_source: str = "orbit") -> dict:
    return {
        "data": {"depths": "off"},
        "reconstruction": {
            "backend": "colmap",
            "mask_source": mask_source,
            "colmap": {"register_every": 1, "num_threads": threads},
            "orbit_masks": {"silhouettes": silhouettes},
        },
    }


def _with(config: dict, **reconstruction) -> dict:
    return {**config, "reconstruction": {**config["reconstruction"], **reconstruction}}


def _overlay(image: np.ndarray, mask: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The frame with a mask against the truth: green where both, red where only the mask, blue where only the truth."""
    out = np.asarray(image)[..., :3].astype(np.float32)
    m = mask > 0.5
    for sel, tint in ((m & truth, (0, 110, 0)), (m & ~truth, (140, 0, 0)), (~m & truth, (0, 0, 140))):
        out[sel] = 0.5 * out[sel] + tint
    return np.clip(out, 0, 255).astype(np.uint8)


def iou_rows(world: Path, ids: list[str], threads: int, fmt: str = "synth", figure: Path | None = None) -> None:
    from every9d.data.loaders import load_sequence
    from every9d.errors import InputError
    from every9d.reconstruction import ColmapConfig, ReconstructionConfig, ReconstructionFailed
    from every9d.reconstruction.colmap_backend import colmap_backend
    from every9d.reconstruction.config import OrbitMaskConfig
    from every9d.reconstruction.orbit_masks import orbit_object, orbit_support, project_masks
    from every9d.reconstruction.plane_parallax import colour_refined, parallax_silhouettes

    print("\n| video | mapped | IoU, orbit points | IoU, parallax | IoU, parallax colour-refined |")
    print("|---|---|---|---|---|")
    allp, allx, allr = [], [], []
    tiles: dict[str, np.ndarray] = {}  # one video per category: its middle mapped frame
    for vid in ids:
        seq = load_sequence(world, fmt, vid).sample(32)
        truth = [np.asarray(seq.mask(i)) > 0.5 for i in range(len(seq))]
        seq.masks, seq.depths = None, None
        cfg = ReconstructionConfig(backend="colmap", colmap=ColmapConfig(num_threads=threads))
        try:
            res = colmap_backend(seq, [np.ones(truth[0].shape, np.float32)] * len(seq), cfg)
        except ReconstructionFailed as exc:
            print(f"| {vid} | SfM failed: {exc} | | |")
            continue
        gt = [truth[int(p)] for p in res.positions]
        sizes = [m.shape for m in gt]

        def iou(masks):
            return float(np.mean([(a & (m > 0.5)).sum() / max(1, (a | (m > 0.5)).sum()) for a, m in zip(gt, masks)]))

        try:
            on = orbit_object(res.candidates, res.cameras)
            p = iou(project_masks(np.asarray(res.candidates)[on], res.cameras, sizes))
        except InputError:
            p = 0.0
        try:
            support = orbit_support(res.candidates, res.cameras)
            images = [seq.image(int(q)) for q in res.positions]
            raw = parallax_silhouettes(images, res.cameras, support, OrbitMaskConfig(refine_rounds=0))
            x = iou(raw)
            refined = raw
            for _ in range(OrbitMaskConfig().refine_rounds):  # the default: the same rounds on the same silhouettes
                refined = colour_refined(images, refined)
            r = iou(refined)
            k = len(images) // 2
            if seq.category not in tiles:
                tiles[seq.category] = np.concatenate(
                    [
                        np.asarray(images[k])[..., :3],
                        _overlay(images[k], raw[k], gt[k]),
                        _overlay(images[k], refined[k], gt[k]),
                    ],
                    axis=1,
                )
        except InputError:
            x = r = 0.0
        allp.append(p)
        allx.append(x)
        allr.append(r)
        print(f"| {vid} | {len(res.positions)} of {len(seq)} | {p:.3f} | {x:.3f} | {r:.3f} |", flush=True)
    print(f"| mean ({len(allp)} videos) | | {np.mean(allp):.3f} | {np.mean(allx):.3f} | {np.mean(allr):.3f} |")
    if figure is not None and tiles:
        from PIL import Image

        width = max(t.shape[1] for t in tiles.values())
        rows = [np.pad(t, ((0, 0), (0, width - t.shape[1]), (0, 0))) for t in tiles.values()]
        figure.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.concatenate(rows, axis=0)).save(figure)
        print(
            f"figure: {figure} (per row: a frame, the parallax silhouette, the colour-refined one; green both, "
            "red only the mask, blue only the truth)"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("/tmp/e9d/phone"))
    ap.add_argument("--seed", type=int, default=7, help="the world's seed")
    ap.add_argument("--videos-per-category", type=int, default=4)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iou", action="store_true", help="first the masks' IoU per video")
    ap.add_argument("--figure", type=Path, help="with --iou: a PNG of one frame per category, the silhouettes on it")
    ap.add_argument("--rows", nargs="*", default=["dataset", "phone, points", "phone, parallax"])
    ap.add_argument(
        "--heldout",
        type=Path,
        help="a world of benchmarks/heldout.py make (CO3Dv2 layout, perturbed frames, truth in DIR/gt) instead of "
        "a synthetic one: its phone-style copy ignores the data's cameras, masks and depth",
    )
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    from every9d.data.loaders import list_sequences
    from every9d.data.synthetic import SynthConfig, generate_world

    world, fmt, truth, budget = args.out / "world", "synth", None, len(CATEGORIES)
    if args.heldout is not None:
        from every9d.pipeline.simulation import load_truth_file

        world = args.heldout / ("data" if (args.heldout / "data").is_dir() else "co3d")
        fmt = "co3d"
        gt = args.heldout / "gt"  # heldout.py's annotations, or a real-mesh set's sequences.json (heldout-dev)
        truth = load_truth_file(
            gt / "annotations.jsonl" if (gt / "annotations.jsonl").is_file() else gt / "sequences.json"
        )
        budget = len([d for d in world.iterdir() if d.is_dir()])
    elif not (world / "world.json").exists():
        generate_world(
            world,
            SynthConfig(
                categories=CATEGORIES,
                videos_per_category=args.videos_per_category,
                frames=args.frames,
                n_bad=0,
                seed=args.seed,
                progress=True,
            ),
        )
    ids = list_sequences(world, fmt)
    if args.iou:
        iou_rows(world, ids, args.threads, fmt, args.figure)
    configs = {
        "dataset": {},
        "phone, points": phone_config("points", args.threads),
        "phone, parallax": phone_config("parallax", args.threads),
        # SfM cameras with the data's masks: how much of the phone rows' loss is the masks' and how much the SfM's
        "phone cameras, data masks": phone_config("auto", args.threads, mask_source="dataset"),
        "phone, parallax, loose mapper": _with(
            phone_config("parallax", args.threads), colmap={"num_threads": args.threads, "register_every": 1, **LOOSE}
        ),
        "phone, parallax, SIFT 384 + loose mapper": _with(
            phone_config("parallax", args.threads),
            colmap={"num_threads": args.threads, "register_every": 1, "sift_min_size": 384, **LOOSE},
        ),
        "phone, defaults": phone_config("auto", args.threads),
        "phone, defaults, 30% registered": _with(
            phone_config("auto", args.threads),
            colmap={"num_threads": args.threads, "register_every": 1, "min_registered_fraction": 0.3},
        ),
        # no second SfM run on enlarged frames for a clip that maps too few (ColmapConfig.retry_sift_min_size 0)
        "phone, defaults, no retry": _with(
            phone_config("auto", args.threads),
            colmap={"num_threads": args.threads, "register_every": 1, "retry_sift_min_size": 0},
        ),
        # the registration threshold before 2026-12-25 #5 (0.3 since)
        "phone, defaults, 50% registered": _with(
            phone_config("auto", args.threads),
            colmap={"num_threads": args.threads, "register_every": 1, "min_registered_fraction": 0.5},
        ),
        "phone, defaults, no retry, 30% registered": _with(
            phone_config("auto", args.threads),
            colmap={
                "num_threads": args.threads,
                "register_every": 1,
                "retry_sift_min_size": 0,
                "min_registered_fraction": 0.3,
            },
        ),
        # the parallax silhouettes without their colour refinement (OrbitMaskConfig.refine_rounds 0; before 2026-12-25 #5)
        "phone, defaults, parallax only": _with(phone_config("auto", args.threads), orbit_masks={"refine_rounds": 0}),
        "phone cameras, data masks, hull": _with(
            phone_config("auto", args.threads, mask_source="dataset"), mask_hull="auto"
        ),
    }
    from every9d.demo.phone import format_rows, loop_row

    rows = []
    for name in args.rows:
        ws = args.out / f"ws-{name.replace(', ', '-').replace(' ', '-')}"
        rows.append(loop_row(name, ws, world, fmt, configs[name], budget, args.frames, workers=1, truth=truth))
        print(f"{name}: done ({rows[-1].seconds:.0f} s)", flush=True)
    print("\n" + format_rows(rows))
    for r in rows:
        for v, e in list(r.failed.items())[:5]:
            print(f"  {r.name}: failed {v}: {e}")


if __name__ == "__main__":
    main()
