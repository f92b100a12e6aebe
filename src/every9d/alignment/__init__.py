"""Cross-instance alignment of a video's surface to its reference (RANSAC + refinement).

`align(src, ref, AlignConfig) -> Alignment` estimates `ref_from_src` (src world -> ref world);
`align_many(srcs, ref, config)` reuses the reference's precomputation; `propagate(...)` carries a
reference annotation to the source video (box refit on the source's own cloud, one 9D pose per frame).
"""

from every9d.alignment.align import Alignment, Placement, align, align_many, place_rotations, prepare_reference
from every9d.alignment.config import AlignConfig
from every9d.alignment.propagate import Propagation, propagate

__all__ = [
    "AlignConfig",
    "Alignment",
    "Placement",
    "align",
    "align_many",
    "place_rotations",
    "prepare_reference",
    "Propagation",
    "propagate",
]
