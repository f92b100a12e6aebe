"""Registry of reconstruction backends by name.

A backend turns the sampled frames of a video (and their object masks) into cameras and points:

    backend(seq: Sequence, masks: list[(H, W) float32], config: ReconstructionConfig) -> BackendResult

`reconstruct` then applies multi-view masking and outlier removal to `BackendResult.candidates`.
Backends register themselves with `@register_backend("name")`; the built-in ones live in
`dataset_backend`, `colmap_backend` and `learned_backends` and are imported lazily on first lookup.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from every9d.errors import Every9DError, InputError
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
        stats: plain numbers/strings/lists only (saved with repr / read back with literal_eval).
    """

    positions: np.ndarray
    cameras: list[Camera]
    points: np.ndarray
    candidates: np.ndarray
    candidate_colors: np.ndarray | None = None
    stats: dict = field(default_factory=dict)


BackendFn = Callable[..., BackendResult]
_REGISTRY: dict[str, BackendFn] = {}
_BUILTIN_MODULES = {
    "dataset": "every9d.reconstruction.dataset_backend",
    "colmap": "every9d.reconstruction.colmap_backend",
    "vggsfm": "every9d.reconstruction.learned_backends",
    "vggt": "every9d.reconstruction.learned_backends",
}


def register_backend(name: str) -> Callable[[BackendFn], BackendFn]:
    """Decorator: make `fn` available as `get_backend(name)`."""

    def deco(fn: BackendFn) -> BackendFn:
        _REGISTRY[name] = fn
        return fn

    return deco


def get_backend(name: str) -> BackendFn:
    """The backend registered under `name` (importing the built-in module that defines it)."""
    if name not in _REGISTRY and name in _BUILTIN_MODULES:
        importlib.import_module(_BUILTIN_MODULES[name])
    if name not in _REGISTRY:
        raise InputError(f"ReconstructionConfig.backend: unknown backend {name!r}; expected one of {available_backends()}")
    return _REGISTRY[name]


def available_backends() -> list[str]:
    """Names of all known backends (registered or built in)."""
    return sorted(set(_REGISTRY) | set(_BUILTIN_MODULES))
