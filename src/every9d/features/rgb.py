"""A trivial, weight-free backend for tests and fast runs: colour and local gradients.

dense (13 channels, stride `stride`, default 4): the cell's mean RGB, the RGB averaged over 3x3 and
7x7 cells around it, and the luminance gradient (Sobel x, y) at the cell and at the 3x3 scale.
Nothing depends on the position in the image, so a surface point seen in two views gets similar
descriptors wherever it lands. global (70): a joint 4x4x4 RGB histogram (sums to 1), mean and std RGB.
"""

from __future__ import annotations

from every9d.errors import InputError
from every9d.features.backends import Extractor


class RGBExtractor(Extractor):
    name = "rgb"
    dim = 13
    global_dim = 70
    normalize_input = False  # works on [0, 1] colours

    def __init__(self, image_size: int = 224, device: str = "cpu", batch_size: int = 16, stride: int = 4):
        if int(stride) < 1:
            raise InputError(f"rgb backend: stride must be >= 1, got {stride}")
        self.stride = self.size_multiple = int(stride)
        super().__init__(image_size=image_size, device=device, batch_size=batch_size)

    def _forward(self, x, want_dense: bool, want_global: bool):
        import torch
        import torch.nn.functional as F

        dense = glob = None
        if want_dense:
            c = F.avg_pool2d(x, self.stride) if self.stride > 1 else x
            c3 = F.avg_pool2d(c, 3, stride=1, padding=1, count_include_pad=False)
            c7 = F.avg_pool2d(c, 7, stride=1, padding=3, count_include_pad=False)
            lum = 0.299 * c[:, :1] + 0.587 * c[:, 1:2] + 0.114 * c[:, 2:3]
            sob = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]], device=x.device) / 8.0
            kern = torch.stack([sob, sob.T])[:, None]
            g1 = F.conv2d(F.pad(lum, (1, 1, 1, 1), mode="replicate"), kern)
            l3 = F.avg_pool2d(lum, 3, stride=1, padding=1, count_include_pad=False)
            g3 = F.conv2d(F.pad(l3, (1, 1, 1, 1), mode="replicate"), kern)
            dense = torch.cat([c, c3, c7, 2.0 * g1, 2.0 * g3], dim=1)  # colour dominates; gradients disambiguate
        if want_global:
            B = x.shape[0]
            q = (x.clamp(0, 1 - 1e-6) * 4).long()  # 4 bins per channel
            idx = (q[:, 0] * 16 + q[:, 1] * 4 + q[:, 2]).reshape(B, -1)
            hist = torch.zeros(B, 64, device=x.device).scatter_add_(1, idx, torch.ones_like(idx, dtype=torch.float32))
            hist = hist / idx.shape[1]
            flat = x.reshape(B, 3, -1)
            glob = torch.cat([hist, flat.mean(-1), flat.std(-1)], dim=1)
        return dense, glob

    def describe(self) -> dict:
        return {**super().describe(), "rgb_stride": self.stride}
