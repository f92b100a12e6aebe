"""Stage 1, per video: cameras, masked object point cloud, coarse surface (alpha shape).

reconstruct(seq, ReconstructionConfig()) -> ObjectReconstruction
build_surface(recon.object_points, SurfaceConfig()) -> SurfaceMesh
"""

from every9d.reconstruction.alpha_shape import SurfaceConfig, alpha_shape, build_surface
from every9d.reconstruction.backends import (
    BACKENDS,
    BackendResult,
    ReconstructionFailed,
    available_backends,
    get_backend,
)
from every9d.reconstruction.config import ColmapConfig, ReconstructionConfig, TextMaskConfig
from every9d.reconstruction.run import reconstruct
from every9d.reconstruction.types import ObjectReconstruction, SurfaceMesh

__all__ = [
    "BackendResult",
    "ColmapConfig",
    "ObjectReconstruction",
    "ReconstructionConfig",
    "ReconstructionFailed",
    "SurfaceConfig",
    "SurfaceMesh",
    "TextMaskConfig",
    "alpha_shape",
    "available_backends",
    "build_surface",
    "get_backend",
    "reconstruct",
    "BACKENDS",
]
