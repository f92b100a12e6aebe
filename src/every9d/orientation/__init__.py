"""Cross-category orientation rules (paper supplementary "Orientations") and their symmetry groups."""
