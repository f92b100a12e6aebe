"""Image features: backends by name, multi-view projection onto the surface, video embeddings."""

from every9d.features.surface import FeaturedSurface

__all__ = ["FeaturedSurface"]
