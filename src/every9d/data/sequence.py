"""The in-memory video type that every loader produces and every stage consumes.

All geometry is already in every9d conventions (see `every9d.geometry.camera` and
`every9d.geometry.pose`): cameras are OpenCV `cam_from_world`, the ground-truth object frame is
LEFT/BACK/TOP. Frames are decoded lazily, one at a time, through a `FrameSource`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from collections.abc import Sequence as Seq
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from every9d.errors import InputError
from every9d.geometry import Camera, Pose9D, Similarity


class FrameSource(Protocol):
    """Random access to the frames of one video; decodes only the frame asked for."""

    def __len__(self) -> int: ...

    def read(self, i: int) -> np.ndarray:
        """Frame `i` (0-based position in this source): image (H, W, 3) uint8, mask (H, W) float32 in [0, 1]
        or depth (H, W) float32 (0 = unknown)."""
        ...


@dataclass
class CallableSource:
    """A FrameSource from a count and a function; the building block of most loaders."""

    n: int
    fn: Callable[[int], np.ndarray]
    describe: str = ""

    def __len__(self) -> int:
        return self.n

    def read(self, i: int) -> np.ndarray:
        if not 0 <= i < self.n:
            raise IndexError(f"{self.describe or 'frame source'}: frame {i} out of range [0, {self.n})")
        return self.fn(i)


@dataclass
class SubsetSource:
    """A FrameSource restricted to some positions of another."""

    base: FrameSource
    positions: np.ndarray

    def __len__(self) -> int:
        return len(self.positions)

    def read(self, i: int) -> np.ndarray:
        return self.base.read(int(self.positions[i]))


@dataclass(frozen=True)
class LoadFailure:
    """A sequence that could not be loaded: which one, which file, and why. Loading goes on."""

    video_id: str
    path: str
    message: str

    def __str__(self) -> str:
        # a loader's message often names the sequence and the file already: say each once
        prefix, message = f"sequence {self.video_id}: ", self.message
        message = message[len(prefix) :] if message.startswith(prefix) else message
        message = message[len(self.path) + 2 :] if message.startswith(f"{self.path}: ") else message
        return f"{prefix}{self.path}: {message}"


@dataclass(frozen=True)
class GroundTruth:
    """Known canonical pose of the video's object: `world_from_obj` (rigid) and box extent (3,).

    `cameras_by_frame`: for data without cameras (phone clips whose truth is kept outside them, as the
    evaluator's per-frame records), the true `cam_from_world` of each frame number in the truth's own world
    (the object's frame when the truth is per-frame cam_from_obj); None where the data has cameras."""

    world_from_obj: Similarity
    extent: np.ndarray
    cameras_by_frame: Mapping[int, Similarity] | None = None

    def pose_in(self, camera: Camera) -> Pose9D:
        return Pose9D.from_transforms(camera.cam_from_world, self.world_from_obj, self.extent)


def uniform_indices(n_total: int, n: int | None) -> np.ndarray:
    """`n` indices spread uniformly over [0, n_total) (all of them if n is None or >= n_total)."""
    if n is None or n >= n_total:
        return np.arange(n_total)
    if n <= 0:
        raise InputError(f"frame sampling: count must be positive, got {n}")
    return np.unique(np.round(np.linspace(0, n_total - 1, n)).astype(int))


@dataclass
class Sequence:
    """One object-centric video.

    Attributes:
        video_id: unique id (`<category>/<sequence_name>` for CO3Dv2/uCO3D, the folder name otherwise).
        category: LVIS category name (as the orientation rules spell it), or "" if unknown.
        frame_numbers: (F,) the dataset's frame numbers, used in image ids `<video_id>/<frame_number>`.
        images: FrameSource of (H, W, 3) uint8 RGB.
        cameras: F cameras (OpenCV, `cam_from_world`) or None before reconstruction.
        masks: FrameSource of (H, W) float32 object probability in [0, 1], or None.
        depths: FrameSource of (H, W) float32 z-depth in world units (0 = unknown), or None.
        points: (N, 3) world-frame point cloud that came with the data, or None.
        point_colors: (N, 3) uint8 colours of `points`, or None.
        gt: ground-truth canonical pose, or None.
        meta: free-form extras (source paths, flags such as the synthetic world's `bad` reason).
    """

    video_id: str
    category: str
    frame_numbers: np.ndarray
    images: FrameSource
    cameras: list[Camera] | None = None
    masks: FrameSource | None = None
    depths: FrameSource | None = None
    points: np.ndarray | None = None
    point_colors: np.ndarray | None = None
    gt: GroundTruth | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.frame_numbers = np.asarray(self.frame_numbers, dtype=np.int64)
        n = len(self.frame_numbers)
        for name in ("images", "masks", "depths"):
            src = getattr(self, name)
            if src is not None and len(src) != n:
                raise InputError(
                    f"sequence {self.video_id}: {name} has {len(src)} frames, expected {n} (one per frame number)"
                )
        if self.cameras is not None and len(self.cameras) != n:
            raise InputError(f"sequence {self.video_id}: {len(self.cameras)} cameras for {n} frames")
        if self.points is not None:
            self.points = np.asarray(self.points, dtype=np.float64)
            if self.points.ndim != 2 or self.points.shape[1] != 3:
                raise InputError(f"sequence {self.video_id}: points must be (N, 3), got {self.points.shape}")

    def __len__(self) -> int:
        return len(self.frame_numbers)

    def image(self, i: int) -> np.ndarray:
        return self.images.read(i)

    def mask(self, i: int) -> np.ndarray | None:
        return None if self.masks is None else self.masks.read(i)

    def depth(self, i: int) -> np.ndarray | None:
        return None if self.depths is None else self.depths.read(i)

    def image_id(self, i: int) -> str:
        return f"{self.video_id}/{int(self.frame_numbers[i])}"

    def subset(self, positions: Seq[int] | np.ndarray) -> Sequence:
        """A view on some frames (by position); nothing is decoded."""
        pos = np.asarray(positions, dtype=np.int64)
        return replace(
            self,
            frame_numbers=self.frame_numbers[pos],
            images=SubsetSource(self.images, pos),
            masks=None if self.masks is None else SubsetSource(self.masks, pos),
            depths=None if self.depths is None else SubsetSource(self.depths, pos),
            cameras=None if self.cameras is None else [self.cameras[int(p)] for p in pos],
        )

    def sample(self, n: int | None) -> Sequence:
        """`n` frames spread uniformly over the video (all if n is None)."""
        return self.subset(uniform_indices(len(self), n))

    def gt_pose(self, i: int) -> Pose9D | None:
        if self.gt is None or self.cameras is None:
            return None
        return self.gt.pose_in(self.cameras[i])


def sequence_fingerprint(seq: Sequence) -> str:
    """A digest of what identifies a video's content cheaply: id, frame numbers, first and last frame and
    their cameras. Part of every per-video artifact key, so regenerated data never reuses stale artifacts."""
    import hashlib

    h = hashlib.sha1(seq.video_id.encode())
    h.update(np.asarray(seq.frame_numbers, np.int64).tobytes())
    for i in sorted({0, len(seq) - 1}):
        h.update(np.ascontiguousarray(seq.image(i)).tobytes())
        if seq.cameras is not None:
            h.update(np.round(seq.cameras[i].cam_from_world.matrix, 9).tobytes())
    return h.hexdigest()[:16]
