"""The `dataset` backend: the cameras (and depth or point cloud) that come with the sequence.

Object candidates are the depth maps unprojected inside the masks of the sampled frames (every
`depth_stride`-th pixel); without depth, the sequence's own point cloud. Scene points are the
depth maps unprojected everywhere (or the sequence's cloud).
"""

from __future__ import annotations

import numpy as np

from every9d.data.sequence import Sequence
from every9d.reconstruction.backends import BackendResult, ReconstructionFailed
from every9d.reconstruction.config import ReconstructionConfig
from every9d.reconstruction.masking import unproject_depth


def dataset_backend(
    seq: Sequence, masks: list[np.ndarray], config: ReconstructionConfig, rest: Sequence | None = None
) -> BackendResult:
    """Cameras from `seq.cameras`; points from `seq.depths` (or `seq.points`). See module docstring.
    `rest` is not used: the dataset has a camera for every frame (the export reads them there)."""
    if seq.cameras is None:
        raise ReconstructionFailed(
            f"sequence {seq.video_id}: backend 'dataset' needs cameras in the data; use backend='colmap'"
        )
    positions = np.arange(len(seq))
    stats: dict = {"frames": len(seq)}
    if seq.depths is not None:
        scene, cand, cols = [], [], []
        for i in positions:
            depth = seq.depth(int(i))
            cam = seq.cameras[int(i)]
            image = seq.image(int(i))
            p_all, _ = unproject_depth(depth, cam, stride=config.depth_stride * 2)
            p_obj, c_obj = unproject_depth(
                depth, cam, stride=config.depth_stride, mask=masks[int(i)], threshold=config.mask_threshold, image=image
            )
            scene.append(p_all)
            cand.append(p_obj)
            cols.append(c_obj)
        points = np.concatenate(scene)
        candidates = np.concatenate(cand)
        colors = np.concatenate(cols)
        stats["points_from"] = "depth"
    elif seq.points is not None and len(seq.points):
        points = seq.points
        candidates = seq.points
        colors = seq.point_colors
        stats["points_from"] = "sequence point cloud"
    elif config.mono_depth:
        raise ReconstructionFailed(
            f"sequence {seq.video_id}: backend 'dataset' has no depth or point cloud to scale monocular depth "
            "against; use backend='colmap' with mono_depth=True"
        )
    else:
        raise ReconstructionFailed(
            f"sequence {seq.video_id}: backend 'dataset' needs depth maps or a point cloud in the data; "
            "use backend='colmap'"
        )
    if len(candidates) == 0:
        raise ReconstructionFailed(f"sequence {seq.video_id}: no depth inside the object masks of the sampled frames")
    return BackendResult(
        positions=positions,
        cameras=list(seq.cameras),
        points=points,
        candidates=candidates,
        candidate_colors=colors,
        stats=stats,
    )
