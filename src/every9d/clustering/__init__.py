"""Clustering videos by embedding (spherical k-means) and choosing medoid references."""

from every9d.clustering.kmeans import (
    KMeansConfig,
    KMeansResult,
    assign,
    center_embeddings,
    clustering_space,
    k_for_budget,
    normalize_rows,
    spherical_kmeans,
    whiten_embeddings,
)
from every9d.clustering.references import (
    REFERENCE_METHODS,
    ReferenceConfig,
    group_labels,
    mean_cosine_distance,
    medoids,
    pick_reference,
    random_references,
    ranked_members,
    reference_plan,
    select_references,
)

__all__ = [
    "KMeansConfig",
    "KMeansResult",
    "assign",
    "center_embeddings",
    "clustering_space",
    "k_for_budget",
    "normalize_rows",
    "spherical_kmeans",
    "whiten_embeddings",
    "REFERENCE_METHODS",
    "ReferenceConfig",
    "pick_reference",
    "ranked_members",
    "reference_plan",
    "group_labels",
    "mean_cosine_distance",
    "medoids",
    "random_references",
    "select_references",
]
