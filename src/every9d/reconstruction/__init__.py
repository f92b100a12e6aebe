"""Stage 1, per video: cameras, masked object point cloud, coarse surface (alpha shape)."""
