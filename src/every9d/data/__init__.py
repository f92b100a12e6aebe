"""Object-centric videos: the in-memory `Sequence` type, loaders and the synthetic world."""

from every9d.data.options import LoaderOptions, Note, PassSummary
from every9d.data.sequence import FrameSource, GroundTruth, LoadFailure, Sequence, uniform_indices

__all__ = [
    "FrameSource",
    "GroundTruth",
    "LoadFailure",
    "LoaderOptions",
    "Note",
    "PassSummary",
    "Sequence",
    "uniform_indices",
]
