"""Masks without a model (mask_source "orbit", issue 31): how close to the true masks, and what the loop
loses with them.

1. Mask IoU: for every video of the demo's synthetic world (`every9d demo`'s settings) and of a
   held-out world in the CO3Dv2 layout (`benchmarks/heldout.py make`, its perturbed masks as the
   reference), the sampled frames through the product's backend on whole frames, `orbit_object`,
   `project_masks`, against the data's masks: mean IoU per video, summarised per category.
2. The loop: the demo's first iteration (budget 12, simulated annotator and verifier) on the same world,
   once with the data's masks and once with reconstruction.mask_source = "orbit" (a shared world, two
   workspaces): symmetry-aware Acc@30 of the good videos and the verification counts side by side.
3. With --colmap-clip: one synthetic clip as a phone gives it (no masks, no depth) through COLMAP.

    .venv/bin/python benchmarks/bench_orbit_masks.py --out /tmp/e9d/orbit --heldout /tmp/e9d/effort/heldout
    .venv/bin/python benchmarks/bench_orbit_masks.py --out /tmp/e9d/orbit --colmap-clip   # 3. the SfM path
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

import numpy as np


def iou_table(root: Path, fmt: str, ids: list[str], sample: int) -> dict[str, list[float]]:
    from every9d.data.loaders import load_sequence
    from every9d.errors import InputError
    from every9d.reconstruction.config import ReconstructionConfig
    from every9d.reconstruction.dataset_backend import dataset_backend
    from every9d.reconstruction.orbit_masks import orbit_object, project_masks

    per_cat: dict[str, list[float]] = {}
    for vid in ids:
        seq = load_sequence(root, fmt, vid).sample(sample)
        if seq.masks is None or seq.meta.get("bad"):
            continue
        ones = [np.ones(seq.image(0).shape[:2], np.float32)] * len(seq)
        res = dataset_backend(seq, ones, ReconstructionConfig())
        try:
            on = orbit_object(res.candidates, res.cameras)
            masks = project_masks(res.candidates[on], res.cameras, [seq.image(i).shape[:2] for i in range(len(seq))])
            ious = []
            for i in range(len(seq)):
                a, b = masks[i] > 0.5, np.asarray(seq.mask(i), np.float64) > 0.5 * max(1.0, float(np.max(seq.mask(i))))
                ious.append((a & b).sum() / max(1, (a | b).sum()))
            score = float(np.mean(ious))
        except InputError:
            score = 0.0  # no object found: a failed video
        per_cat.setdefault(seq.category, []).append(score)
    return per_cat


def print_ious(name: str, per_cat: dict[str, list[float]]) -> None:
    allv = [x for v in per_cat.values() for x in v]
    print(
        f"\n{name}: mean IoU {np.mean(allv):.3f} over {len(allv)} videos (min {np.min(allv):.2f}, "
        f"{sum(x < 0.5 for x in allv)} below 0.5)"
    )
    print("| category | videos | mean IoU | min |")
    print("|---|---|---|---|")
    for c in sorted(per_cat):
        print(f"| {c} | {len(per_cat[c])} | {np.mean(per_cat[c]):.3f} | {np.min(per_cat[c]):.2f} |")


def loop_row(root: Path, world: Path, cfg, orbit: bool) -> dict:
    from every9d.demo import _workspace, accuracy_over
    from every9d.pipeline.executors import make_executor
    from every9d.pipeline.iterate import run_simulated_loop
    from every9d.pipeline.stages import run_reconstruct

    c = copy.deepcopy(cfg)
    if orbit:
        c.pipeline.setdefault("reconstruction", {})["mask_source"] = "orbit"
    t = time.perf_counter()
    ws, _ = _workspace(root / ("ws-orbit" if orbit else "ws-dataset"), world, c, root / "artifacts")
    executor = make_executor("local", c.workers)
    rep = run_reconstruct(ws, executor)
    run_simulated_loop(ws, [c.budgets[0]], executor, seed=c.seed)
    executor.close() if hasattr(executor, "close") else None
    from every9d.data.loaders import load_sequence

    done = set(ws.done_videos("reconstruct"))
    good = [v for v in ws.done_videos("reconstruct") if not load_sequence(world, "synth", v).meta.get("bad")]
    acc = accuracy_over(ws, good)[0]["acc30_sym"]
    counts = ws.decision_counts(1)
    ws.close()
    return {
        "masks": "orbit (no model)" if orbit else "the data's",
        "reconstructed": len(done),
        "failed": rep.failed,
        "acc": acc,
        "counts": counts,
        "seconds": time.perf_counter() - t,
    }


def colmap_clip(out: Path) -> None:
    """One 24-frame synthetic mug clip as a phone gives it (no masks, no depth) through COLMAP and the orbit:
    how many SfM points lie on the mug (the mesh, placed by the similarity the cameras agree on), how many
    the orbit picks, and the object cloud's precision."""
    import trimesh

    from every9d.data.synthetic import SynthConfig, generate_world, layout
    from every9d.geometry import umeyama
    from every9d.reconstruction.colmap_backend import colmap_backend
    from every9d.reconstruction.config import ColmapConfig, ReconstructionConfig
    from every9d.reconstruction.orbit_masks import orbit_object

    root = out / "clip"
    if not (root / "world.json").exists():
        generate_world(
            root, SynthConfig(categories=("mug",), videos_per_category=1, frames=24, n_bad=0, progress=False)
        )
    seq = layout.load_sequence(root, layout.list_sequences(root)[0])
    truth = list(seq.cameras)
    seq.masks, seq.depths = None, None
    cfg = ReconstructionConfig(backend="colmap", sample_frames=24, colmap=ColmapConfig(num_threads=2))
    sampled = seq.sample(24)
    res = colmap_backend(sampled, [np.ones(sampled.image(0).shape[:2], np.float32)] * len(sampled), cfg)
    # the dataset's world from the reconstruction's: the similarity of the camera centres
    pos = np.asarray(res.positions, dtype=int)
    R, t, scale = umeyama(np.stack([c.center for c in res.cameras]), np.stack([truth[int(p)].center for p in pos]))
    C = np.asarray(res.candidates)
    mesh = trimesh.load(seq.meta["object_mesh"], force="mesh")
    _, d, _ = trimesh.proximity.closest_point(mesh, seq.gt.world_from_obj.inverse().apply(scale * C @ R.T + t))
    on_mug = d < 0.02 * np.linalg.norm(mesh.extents)
    picked = orbit_object(C, res.cameras)
    print(
        f"\nCOLMAP on one synthetic clip without masks or depth: {len(C)} SfM points, {int(on_mug.sum())} on the mug; "
        f"the orbit picks {int(picked.sum())}, {int((picked & on_mug).sum())} of them on the mug "
        f"(precision {(picked & on_mug).sum() / max(1, picked.sum()):.0%} at 2% of the mesh diagonal)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--heldout", type=Path, default=None, help="a heldout.py world (OUT of `heldout.py make`)")
    ap.add_argument("--sample", type=int, default=32, help="frames sampled per video (the reconstruction's default)")
    ap.add_argument("--colmap-clip", action="store_true", help="only the COLMAP clip (no masks, no depth)")
    args = ap.parse_args()
    if args.colmap_clip:
        colmap_clip(args.out)
        return

    import torch

    torch.set_num_threads(2)
    from every9d.data.loaders import list_sequences
    from every9d.demo import DemoConfig, _world

    cfg = DemoConfig(seed=0)
    world = args.out / "world"
    ids = _world(world, cfg, lambda s: None)
    print_ious("demo world (seed 0)", iou_table(world, "synth", ids, args.sample))
    if args.heldout is not None:
        data = args.heldout / "data"
        print_ious(
            "held-out world (CO3Dv2 layout; its perturbed masks)",
            iou_table(data, "co3d", list_sequences(data, "co3d"), args.sample),
        )
    print(
        "\n| masks | reconstructed | failed | Acc@30 sym (good videos, iteration 1) | accept / skip / filter | seconds |"
    )
    print("|---|---|---|---|---|---|")
    for orbit in (False, True):
        r = loop_row(args.out, world, cfg, orbit)
        n = r["counts"]
        print(
            f"| {r['masks']} | {r['reconstructed']} | {r['failed']} | {100 * r['acc']:.1f}% | "
            f"{n.get('accept', 0)} / {n.get('skip', 0)} / {n.get('filter', 0)} | {r['seconds']:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
