"""The canonicalization loop: workspace, stages, executors, simulated annotator/verifier."""
