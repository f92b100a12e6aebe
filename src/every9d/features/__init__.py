"""Image features: backends by name, multi-view projection onto the surface, video embeddings.

Heavy dependencies (torch, transformers) are imported only when a backend is built.
"""

from every9d.features.backends import BACKENDS, Extractor, available, get_extractor
from every9d.features.config import FeatureConfig
from every9d.features.embedding import embed_video, featurize_video, video_embedding
from every9d.features.featured_surface import FeaturedSurface
from every9d.features.projection import project_features
from every9d.features.visibility import render_depth, visible_vertices

__all__ = [
    "BACKENDS",
    "Extractor",
    "FeatureConfig",
    "FeaturedSurface",
    "available",
    "embed_video",
    "featurize_video",
    "get_extractor",
    "project_features",
    "render_depth",
    "video_embedding",
    "visible_vertices",
]
