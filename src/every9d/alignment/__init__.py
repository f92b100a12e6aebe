"""Cross-instance alignment of a video's surface to its reference (RANSAC + refinement)."""
