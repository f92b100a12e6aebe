"""Symmetry-aware evaluation of 9D pose predictions (Acc@30, 3D IoU)."""
