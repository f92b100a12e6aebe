"""Registry of reconstruction backends by name.

A backend turns the sampled frames of a video (and their object masks) into cameras and points:

    backend(seq: Sequence, masks: list[(H, W) float32], config: ReconstructionConfig,
            rest: Sequence | None = None) -> BackendResult

`rest` holds the video's other frames: a backend whose cameras cover only what it was given may register
them to its finished model (cameras only: `BackendResult.extra_positions`/`extra_cameras`); the dataset
backend has a camera for every frame already and ignores it. `reconstruct` then applies multi-view masking and outlier removal to `BackendResult.candidates`.
Backends are entries of `BACKENDS` (an `every9d.choices.Registry`): the built-in ones live in
`dataset_backend`, `colmap_backend` and `learned_backends` and are imported on first lookup; add your
own with `BACKENDS.add(name, "module:function", summary)`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from every9d.choices import Registry
from every9d.errors import Every9DError
from every9d.geometry import Camera


class ReconstructionFailed(Every9DError):
    """A video could not be reconstructed (too few registered frames, no points...); says why."""


@dataclass
class BackendResult:
    """What a backend returns, in its own world frame.

    Attributes:
        positions: (F',) positions (into the sampled sequence) of the frames that have cameras.
        cameras: F' OpenCV cameras for those frames.
        points: (N, 3) all reconstructed scene points.
        candidates: (M, 3) points that may belong to the object (multi-view masking decides).
        candidate_colors: (M, 3) uint8 or None.
        stats: JSON-serialisable numbers/strings/lists only (saved in the reconstruction's metadata).
        extra_positions: (E,) positions into `rest` of the frames registered to the model afterwards.
        extra_cameras: E cameras for them, in the same world as `cameras`.
    """

    positions: np.ndarray
    cameras: list[Camera]
    points: np.ndarray
    candidates: np.ndarray
    candidate_colors: np.ndarray | None = None
    stats: dict = field(default_factory=dict)
    extra_positions: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    extra_cameras: list[Camera] = field(default_factory=list)


BackendFn = Callable[..., BackendResult]

BACKENDS = Registry("reconstruction backend", "ReconstructionConfig.backend")
BACKENDS.add(
    "dataset",
    "every9d.reconstruction.dataset_backend:dataset_backend",
    "the dataset's own cameras and depth / point cloud",
)
BACKENDS.add(
    "colmap",
    "every9d.reconstruction.colmap_backend:colmap_backend",
    "pycolmap SIFT + incremental mapping (the `sfm` extra)",
)
# Written against the packages' documented APIs, but neither package nor weights were ever available here.
BACKENDS.add(
    "vggsfm", "every9d.reconstruction.learned_backends:vggsfm_backend", "VGGSfM (local weights)", experimental=True
)
BACKENDS.add("vggt", "every9d.reconstruction.learned_backends:vggt_backend", "VGGT (local weights)", experimental=True)


def get_backend(name: str) -> BackendFn:
    """The backend registered under `name` (importing the module that defines it)."""
    return BACKENDS.get(name)


def available_backends(experimental: bool = True) -> list[str]:
    """Names of the known backends (`experimental=False`: only those that have run end to end)."""
    return BACKENDS.names(experimental)
