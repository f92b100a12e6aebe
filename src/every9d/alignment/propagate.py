"""Pose propagation: a reference annotation carried to a source video through `ref_from_src`.

The source's canonical frame is the reference's, by composition of named transforms
(`every9d.geometry.frame_names`):

    world:<src>_from_obj = (world:<ref>_from_world:<src>).inverse() @ world:<ref>_from_obj

Only its rotation is kept. Translation and extent do not come from the reference (another instance has
another size and the similarity's scale is only approximate): the box is refit on the source's own
masked cloud, axis-aligned in that frame (`every9d.geometry.fit_box`: robust [quantile, 1 - quantile]
extents, centred on their middle).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from every9d.errors import InputError
from every9d.features.featured_surface import FeaturedSurface
from every9d.geometry import Camera, Pose9D, Similarity, fit_box


@dataclass
class Propagation:
    """The source video's 9D annotation.

    Attributes:
        world_from_obj: rigid `Similarity` world:<src>_from_obj, columns of R = LEFT/BACK/TOP in the
            source world, t = box centre.
        extent: (3,) full box side lengths (s_left, s_back, s_top) in source world units.
        poses: one `Pose9D` (cam_from_obj + extent) per source camera, in the cameras' order.
    """

    world_from_obj: Similarity
    extent: np.ndarray
    poses: list[Pose9D]


def propagate(
    src: FeaturedSurface,
    src_cameras: list[Camera],
    alignment,
    ref_world_from_obj: Similarity,
    quantile: float = 0.02,
) -> Propagation:
    """Carry the reference's canonical frame to the source and refit its box.

    Args:
        src: the source surface; its `object_points` (M, 3) (or, if empty, its vertices) are refit.
        src_cameras: the source video's cameras (OpenCV cam_from_world, world:<src>).
        alignment: an ok `Alignment` (or any object with `ref_from_src: Similarity`,
            world:<ref>_from_world:<src>).
        ref_world_from_obj: the reference annotation, rigid world:<ref>_from_obj.
        quantile: robust extent quantile of `fit_box`.
    Raises:
        InputError: alignment not ok, non-rigid annotation, too few points.
        FrameMismatchError: the alignment's reference is not the annotation's video.
    """
    if getattr(alignment, "ok", True) is False or getattr(alignment, "ref_from_src", None) is None:
        raise InputError(f"propagate {src.video_id!r}: alignment is not usable ({getattr(alignment, 'reason', '')})")
    ref_from_src: Similarity = alignment.ref_from_src
    if abs(ref_world_from_obj.scale - 1.0) > 1e-6:
        raise InputError(
            f"propagate {src.video_id!r}: ref_world_from_obj must be rigid (scale 1), got scale {ref_world_from_obj.scale}"
        )
    carried = ref_from_src.inverse() @ ref_world_from_obj  # world:<src> <- obj, with the alignment's scale
    points = np.asarray(src.object_points, dtype=np.float64).reshape(-1, 3)
    if len(points) < 4:
        points = np.asarray(src.vertices, dtype=np.float64)
    # obj axes in the source world (rotation only; fit_box centres the box itself)
    axes_from_world = Similarity(R=carried.R.T, dst="axes", src=carried.dst)
    box = fit_box(points, axes_from_world, quantile=quantile, frame=carried.dst)
    world_from_obj = box.frame_from_box
    poses = [Pose9D.from_transforms(cam.cam_from_world, world_from_obj, box.extent) for cam in src_cameras]
    return Propagation(world_from_obj=world_from_obj, extent=box.extent, poses=poses)
