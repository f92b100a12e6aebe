"""`data_world_from_world` for a reconstruction that did not use the dataset's cameras (SfM): the
similarity that maps the reconstruction's camera centres and orientations onto the dataset's own.

A reconstruction from the dataset's cameras needs none of this (identity). For an SfM reconstruction of
a dataset that has cameras (CO3D, uCO3D), the two worlds differ by a similarity; `world_alignment`
estimates it from the camera centres (Umeyama) and accepts it only if the centres and the camera
orientations agree after it, so a bad SfM run is not silently exported in the dataset's frame.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from every9d.geometry import Camera, Similarity, geodesic_angle, umeyama


def world_alignment(
    world_cameras: Sequence[Camera],
    data_cameras: Sequence[Camera],
    max_distance: float = 0.01,
    max_angle_deg: float = 1.0,
    data_frame: str = "data",
) -> Similarity | None:
    """data_from_world mapping `world_cameras` onto `data_cameras` (the same frames, in order), or None when
    fewer than 3 cameras, the centres are degenerate, or after alignment a centre is off by more than
    `max_distance` times the spread of the dataset centres or an orientation by more than `max_angle_deg`.
    Named `data_frame`_from_<the world cameras' world>."""
    if len(world_cameras) != len(data_cameras) or len(world_cameras) < 3:
        return None
    src = np.stack([c.center for c in world_cameras])
    dst = np.stack([c.center for c in data_cameras])
    spread = float(np.linalg.norm(dst - dst.mean(axis=0), axis=1).mean())
    if spread <= 0 or np.linalg.matrix_rank(src - src.mean(axis=0), tol=1e-9 * max(spread, 1e-12)) < 2:
        return None
    R, t, s = umeyama(src, dst)
    if not s > 0:
        return None
    T = Similarity(R, t, s, dst=data_frame, src=world_cameras[0].world)
    err = np.linalg.norm(T.apply(src) - dst, axis=1).max() / spread
    # a camera's orientation in the data world: R_data = R_world @ R^T
    angles = [float(geodesic_angle(cw.R @ R.T, cd.R)) for cw, cd in zip(world_cameras, data_cameras)]
    if err > max_distance or np.degrees(max(angles)) > max_angle_deg:
        return None
    return T
