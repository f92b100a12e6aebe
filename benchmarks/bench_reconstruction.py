"""Seconds per reconstruction stage for one 32-frame synthetic video, dataset vs colmap backend.

Baseline in the same run: the `dataset` backend (cameras and depth from the data) against the
`colmap` backend (SfM from pixels), both followed by the same masking, filtering and surface.

    .venv/bin/python benchmarks/bench_reconstruction.py [--frames 32] [--size 192] [--threads 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--category", default="mug")
    args = ap.parse_args()

    import trimesh

    from every9d.data.synthetic import SynthConfig, generate_world, layout
    from every9d.geometry import umeyama
    from every9d.geometry.rotations import geodesic_angle
    from every9d.reconstruction import ColmapConfig, ReconstructionConfig, SurfaceConfig, build_surface, reconstruct

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        generate_world(
            Path(tmp),
            SynthConfig(
                categories=(args.category,),
                videos_per_category=1,
                frames=args.frames,
                size=args.size,
                n_bad=0,
                progress=False,
            ),
        )
        seq = layout.load_sequence(Path(tmp), layout.list_sequences(Path(tmp))[0])
        print(
            f"synthetic video {seq.video_id}: {len(seq)} frames {args.size}px, generated in {time.perf_counter() - t:.1f} s"
        )
        mesh = trimesh.load(seq.meta["object_mesh"], force="mesh")
        diag = float(np.linalg.norm(mesh.extents))
        print(
            f"{'backend':8s} {'masks':>7s} {'backend':>8s} {'mvmask':>7s} {'filter':>7s} {'surface':>8s} {'total':>7s}  points  prec@1%  prec@2%  rot_err_max"
        )
        for backend in ("dataset", "colmap"):
            t0 = time.perf_counter()
            rec = reconstruct(
                seq,
                ReconstructionConfig(
                    backend=backend, n_frames=args.frames, colmap=ColmapConfig(num_threads=args.threads)
                ),
            )
            t1 = time.perf_counter()
            build_surface(rec.object_points, SurfaceConfig())
            t_surf = time.perf_counter() - t1
            pts, rot = rec.object_points, 0.0
            if backend != "dataset":
                src = np.stack([c.center for c in rec.cameras])
                pos = [int(np.nonzero(seq.frame_numbers == f)[0][0]) for f in rec.frame_numbers]
                R, tt, s = umeyama(src, np.stack([seq.cameras[p].center for p in pos]))
                pts = s * pts @ R.T + tt
                rot = max(np.degrees(geodesic_angle(c.R @ R.T, seq.cameras[p].R)) for c, p in zip(rec.cameras, pos))
            _, d, _ = trimesh.proximity.closest_point(mesh, seq.gt.world_from_obj.inverse().apply(pts))
            sec = rec.stats["seconds"]
            print(
                f"{backend:8s} {sec['masks']:7.2f} {sec['backend']:8.2f} {sec['multiview_mask']:7.2f} {sec['filter']:7.2f} "
                f"{t_surf:8.2f} {t1 - t0 + t_surf:7.2f}  {len(pts):6d}  {(d < 0.01 * diag).mean():7.3f}  "
                f"{(d < 0.02 * diag).mean():7.3f}  {rot:8.2f} deg"
            )


if __name__ == "__main__":
    main()
