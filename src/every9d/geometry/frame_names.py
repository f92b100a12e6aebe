"""Frame names (written once, here). Every `Similarity` is `dst_from_src` between two named frames, and
composition checks that the inner names agree, so a transform applied in the wrong frame fails loudly:

    world:<video>    a video's reconstruction world (its cameras' world; units of its reconstruction)
    dataset:<video>  the world frame of the video's dataset (CO3D/uCO3D/synthetic ground truth); equal
                     to world:<video> when the reconstruction kept the dataset's cameras
    obj              the canonical object frame (LEFT/BACK/TOP, origin at the box centre); one name for
                     every instance, because alignment makes the instances' canonical frames the same
    cam              a camera's OpenCV frame

With these names a reference annotation `world:<ref>_from_obj` and an alignment
`world:<ref>_from_world:<src>` compose into the source's pose:
`world:<src>_from_obj = ref_from_src.inverse() @ ref_world_from_obj`.
"""

from __future__ import annotations

OBJ = "obj"
CAM = "cam"


def world_frame(video_id: str) -> str:
    """The name of a video's reconstruction world frame."""
    return f"world:{video_id}"


def dataset_frame(video_id: str) -> str:
    """The name of the world frame a video's dataset gives its cameras and ground truth in."""
    return f"dataset:{video_id}"
