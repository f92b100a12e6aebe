"""Image feature backends, looked up by name.

Every backend maps a batch of RGB images `(B, H, W, 3) uint8` to
- `dense(images) -> (B, D, h, w) float32`: a feature map; cell (r, c) describes the input pixels
  [c*sx, (c+1)*sx) x [r*sy, (r+1)*sy) of the image, where (sx, sy) = (W/w, H/h), i.e. the map covers
  the whole image (inputs are resized to a multiple of the backend's stride first);
- `global_features(images) -> (B, Dg) float32`: one descriptor per image;
- `extract(images) -> (dense, global)`: both from one forward pass.

Inputs are resized so that their longer side is about `image_size` (rounded to a multiple of
`size_multiple`), scaled to [0, 1] and normalised with the ImageNet mean/std, and processed in batches
of `batch_size` under `torch.no_grad` on `device`. Extractors are built once per process and options
(`every9d.cache.shared_model`), so asking for the same backend twice does not load the weights twice.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Any

import numpy as np

from every9d.cache import shared_model
from every9d.choices import Registry
from every9d.errors import BASE, InputError, require

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

BACKENDS = Registry("feature backend", "FeatureConfig.backend")
BACKENDS.add(
    "efficientnet-lite0",
    "every9d.features.efficientnet:EfficientNetLite0",
    "ImageNet EfficientNet-lite0, weights shipped on PyPI (offline default)",
)
# Tested only with tiny random transformers configs: real DINO weights were never available here.
BACKENDS.add(
    "dinov2", "every9d.features.dino:Dinov2Extractor", "DINOv2 via transformers (local weights)", experimental=True
)
BACKENDS.add(
    "dinov3", "every9d.features.dino:Dinov3Extractor", "DINOv3 via transformers (local weights)", experimental=True
)
BACKENDS.add("rgb", "every9d.features.rgb:RGBExtractor", "pixel colours, no network")


def available(experimental: bool = True) -> list[str]:
    """Names accepted by `get_extractor` (and by the CLI's `--feature-backend`)."""
    return BACKENDS.names(experimental)


def get_extractor(name: str, **options: Any) -> Extractor:
    """The backend `name` built with `options`, once per process (`every9d.cache.shared_model`)."""
    factory = BACKENDS.get(name)

    def build() -> Extractor:
        try:
            return factory(**options)
        except TypeError as exc:
            raise InputError(f"feature backend {name!r}: bad options {sorted(options)} ({exc})") from exc

    return shared_model("extractor", {"name": name, "options": options}, build)


def _torch():
    return require("torch", BASE, "image feature extraction")


@contextmanager
def flush_denormals(torch):
    """Subnormal floats flushed to zero in this thread's torch work (`torch.set_flush_denormal`), then the
    default (off) again. The network's activations come near zero where a crop is filled with the mean
    colour; on x86 each subnormal operand costs the multiply-adds dozens of cycles: 15 % of the features'
    CPU time, for maps that are bitwise the same on the benchmark's videos (benchmarks/RESULTS.md,
    "Per-video cost")."""
    flushed = torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if flushed:
            torch.set_flush_denormal(False)


def check_images(images: np.ndarray) -> np.ndarray:
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise InputError(f"feature extraction: images must be (B, H, W, 3) uint8, got {images.shape} {images.dtype}")
    return images


class Extractor:
    """Base class: preprocessing and batching; subclasses implement `_forward(x, want_dense, want_global)`.

    Attributes (set by subclasses):
        name: registry name.
        dim: D of the dense map; global_dim: Dg of the global descriptor.
        stride: input pixels per dense-map cell (at the network's input resolution).
        size_multiple: inputs are resized to a multiple of this.
    """

    name = "base"
    dim = 0
    global_dim = 0
    stride = 1
    size_multiple = 1
    normalize_input = True

    def __init__(self, image_size: int = 224, device: str = "cpu", batch_size: int = 16):
        if int(image_size) < self.size_multiple:
            raise InputError(
                f"feature backend {self.name}: image_size must be >= {self.size_multiple}, got {image_size}"
            )
        self.image_size = int(image_size)
        self.batch_size = max(1, int(batch_size))
        torch = _torch()
        try:
            self.device = torch.device(device)
        except (RuntimeError, TypeError) as exc:
            raise InputError(f"feature backend {self.name}: bad torch device {device!r} ({exc})") from exc

    # ---- preprocessing -------------------------------------------------------------------------
    def input_size(self, height: int, width: int) -> tuple[int, int]:
        """(H', W') the network sees for an (height, width) image."""
        m = self.size_multiple
        s = self.image_size / max(height, width)
        return max(m, int(round(height * s / m)) * m), max(m, int(round(width * s / m)) * m)

    def preprocess(self, images: np.ndarray):
        """(B, H, W, 3) uint8 -> (B, 3, H', W') float32 tensor on the device, normalised."""
        torch = _torch()
        import torch.nn.functional as F

        x = torch.from_numpy(np.ascontiguousarray(images)).to(self.device).permute(0, 3, 1, 2).float().div_(255.0)
        size = self.input_size(*images.shape[1:3])
        if tuple(x.shape[-2:]) != size:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True).clamp_(0.0, 1.0)
        if self.normalize_input:
            mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(1, 3, 1, 1)
            std = torch.tensor(IMAGENET_STD, device=self.device).view(1, 3, 1, 1)
            x = (x - mean) / std
        return x

    # ---- public API ----------------------------------------------------------------------------
    def _run(
        self, images: np.ndarray, want_dense: bool, want_global: bool, rotations: int = 1, keep_plain: bool = False
    ):
        torch = _torch()
        images = check_images(images)
        if rotations not in (1, 2, 4):
            raise InputError(f"feature backend {self.name}: rotations must be 1, 2 or 4, got {rotations}")
        dense, glob = [], []
        with torch.no_grad(), flush_denormals(torch):
            for start in range(0, len(images), self.batch_size):
                x = self.preprocess(images[start : start + self.batch_size])
                d, g = self._forward_rotations(x, want_dense, want_global, rotations, keep_plain)
                if want_dense:
                    dense.append(d.float().cpu().numpy())
                if want_global:
                    glob.append(g.float().cpu().numpy())
        h, w = (s // self.stride for s in self.input_size(*images.shape[1:3]))
        dim = self.dim * (2 if keep_plain and rotations > 1 else 1)
        d_out = np.concatenate(dense) if dense else np.zeros((0, dim, h, w), np.float32)
        g_out = np.concatenate(glob) if glob else np.zeros((0, self.global_dim), np.float32)
        return d_out.astype(np.float32, copy=False), g_out.astype(np.float32, copy=False)

    def _forward_rotations(self, x, want_dense: bool, want_global: bool, rotations: int, keep_plain: bool = False):
        """`_forward` averaged over the input turned by `rotations` equal steps in the image plane,
        each dense map turned back, so a surface point gets the same descriptor however the object
        lies in the frame (a CNN's features are not rotation invariant). `keep_plain`: the dense map
        is the unturned pass's channels followed by the pooled ones (2 D channels); the global
        descriptor is the pooled one either way."""
        torch = _torch()
        if rotations == 1:
            return self._forward(x, want_dense, want_global)
        d_sum = g_sum = d_plain = None
        for k in range(0, 4, 4 // rotations):
            d, g = self._forward(torch.rot90(x, k, dims=(2, 3)), want_dense, want_global)
            if want_dense:
                d = torch.rot90(d.float(), -k, dims=(2, 3))
                d_plain = d if k == 0 else d_plain
                d_sum = d if d_sum is None else d_sum + d
            if want_global:
                g_sum = g.float() if g_sum is None else g_sum + g.float()
        dense = None if d_sum is None else d_sum / rotations
        if dense is not None and keep_plain:
            dense = torch.cat([d_plain, dense], dim=1)
        return dense, None if g_sum is None else g_sum / rotations

    def dense(self, images: np.ndarray, rotations: int = 1, keep_plain: bool = False) -> np.ndarray:
        """(B, H, W, 3) uint8 -> (B, D, h, w) float32 feature maps (`rotations`, `keep_plain`:
        `_forward_rotations`)."""
        return self._run(images, True, False, rotations, keep_plain)[0]

    def global_features(self, images: np.ndarray, rotations: int = 1) -> np.ndarray:
        """(B, H, W, 3) uint8 -> (B, Dg) float32 image descriptors."""
        return self._run(images, False, True, rotations)[1]

    def extract(
        self, images: np.ndarray, rotations: int = 1, keep_plain: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Both `dense` and `global_features` from one forward pass (per rotation)."""
        return self._run(images, True, True, rotations, keep_plain)

    def _forward(self, x, want_dense: bool, want_global: bool):  # pragma: no cover - abstract
        raise NotImplementedError

    def describe(self) -> dict:
        """Plain-data description stored in the surface's meta."""
        return {
            "backend": self.name,
            "dim": self.dim,
            "global_dim": self.global_dim,
            "stride": self.stride,
            "image_size": self.image_size,
        }
