"""Converters between every9d conventions and external ones (PyTorch3D/CO3D, Objectron, ImageNet3D)."""
