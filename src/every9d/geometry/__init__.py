"""Pure geometry: rotations, named transforms, cameras, 9D poses, boxes and their IoU.

Knows nothing of datasets, features or the pipeline.
"""

from every9d.geometry.box import Box3D, fit_box
from every9d.geometry.camera import Camera
from every9d.geometry.frame_names import CAM, OBJ, dataset_frame, world_frame
from every9d.geometry.iou import box_iou_pairs
from every9d.geometry.pose import Pose9D
from every9d.geometry.rotations import (
    axis_angle_to_matrix,
    check_rotation,
    geodesic_angle,
    is_rotation,
    project_to_rotation,
    random_rotations,
    rotation_from_6d,
    rotation_to_6d,
)
from every9d.geometry.transforms import FrameMismatchError, Similarity, umeyama

__all__ = [
    "geodesic_angle",
    "is_rotation",
    "check_rotation",
    "project_to_rotation",
    "random_rotations",
    "rotation_from_6d",
    "rotation_to_6d",
    "axis_angle_to_matrix",
    "Similarity",
    "FrameMismatchError",
    "CAM",
    "OBJ",
    "dataset_frame",
    "world_frame",
    "umeyama",
    "Camera",
    "Pose9D",
    "Box3D",
    "fit_box",
    "box_iou_pairs",
]
