"""Clustering videos by embedding (spherical k-means) and choosing medoid references."""
