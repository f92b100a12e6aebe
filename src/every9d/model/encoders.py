"""Image encoders of the pose model: a feature backend of `every9d.features` as a torch module.

`ImageEncoder(cfg)(rgb)` maps crops (B, 3, S, S) in [0, 1] to a dense map (B, D, h, w) covering the
whole crop (cell (r, c) describes pixels [c*S/w, (c+1)*S/w) x [r*S/h, (r+1)*S/h)). The networks and
their loading are the backends' own (`features.efficientnet.build_model` / `dense_features`,
`features.dino.load_vit` / `patch_grid`), so there is one loader per backend in the package.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict

from every9d.errors import InputError, require
from every9d.features.backends import IMAGENET_MEAN, IMAGENET_STD
from every9d.model.config import EncoderConfig

torch = require("torch", "neural", "the pose model")
nn = torch.nn
F = torch.nn.functional

_VIT_CLASSES = {
    "dinov2": ("Dinov2Model", "facebook/dinov2-small"),
    "dinov3": ("DINOv3ViTModel", "facebook/dinov3-vits16-pretrain-lvd1689m"),
}


class ImageEncoder(nn.Module):
    """A frozen (default) or trainable image backbone with ImageNet normalisation and resizing.

    Attributes: `dim` (D), `stride` (input pixels per cell), `input_size` (the side fed to the network).
    `model` may be given (an already built network of the backend's class, e.g. a tiny test model).
    """

    def __init__(self, cfg: EncoderConfig, model=None):
        super().__init__()
        self.cfg = cfg
        self.backend = cfg.backend
        if cfg.backend == "efficientnet-lite0":
            from every9d.features import efficientnet

            if cfg.dense_stride not in efficientnet.DENSE_DIMS:
                raise InputError(f"encoder: dense_stride must be 8 or 16, got {cfg.dense_stride}")
            self.net = model if model is not None else efficientnet.build_model(cfg.weights)
            self.dim, self.stride, multiple = efficientnet.DENSE_DIMS[cfg.dense_stride], cfg.dense_stride, 32
            self._n_prefix = 0
        elif cfg.backend in _VIT_CLASSES:
            from every9d.features import dino

            cls, default_id = _VIT_CLASSES[cfg.backend]
            self.net = (
                model if model is not None else dino.load_vit(cls, cfg.backend, cfg.path, cfg.model_id or default_id)
            )
            self.stride, self.dim, self._n_prefix = dino.vit_layout(self.net)
            multiple = self.stride
        else:
            raise InputError(f"encoder backend {cfg.backend!r}: expected efficientnet-lite0, dinov2 or dinov3")
        self.input_size = max(multiple, int(round(cfg.image_size / multiple)) * multiple)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.frozen = bool(cfg.freeze)
        self._folded = None
        self._cache: OrderedDict[str, object] = OrderedDict()
        if self.frozen:
            self.net.requires_grad_(False)
            self.net.eval()

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:  # BatchNorm statistics and dropout of a frozen backbone stay in inference mode
            self.net.eval()
        return self

    def _dense(self, x):
        if self.backend == "efficientnet-lite0":
            from every9d.features import efficientnet as E

            if not self.frozen:
                return E.dense_features(self.net, x, self.cfg.dense_stride)
            # frozen: the backend's BatchNorm-folded copy (same numbers, ~1.5x faster on CPU), per device
            if self._folded is None or self._folded[0] != x.device:
                self._folded = (x.device, E.FoldedLite0(self.net).to(x.device))
            taps, _ = self._folded[1].run(x, E.STRIDE16_BLOCK, (E.STRIDE8_BLOCK, E.STRIDE16_BLOCK), False)
            return E.dense_from_taps(taps, self.cfg.dense_stride)
        from every9d.features.dino import patch_grid

        tokens = self.net(pixel_values=x).last_hidden_state
        h = x.shape[-2] // self.stride
        return patch_grid(tokens, self._n_prefix, h, x.shape[-1] // self.stride, self.backend)

    def forward(self, rgb, keys=None):
        """rgb (B, 3, S, S) float in [0, 1] -> (B, D, h, w) with h = w = input_size / stride.

        With `keys` (one per crop) and a frozen encoder with cache_size > 0, maps of crops seen before
        come from the cache (least recently used entries are dropped beyond cache_size)."""
        if keys is None or not self.frozen or self.cfg.cache_size <= 0:
            return self._encode(rgb)
        missing = [i for i, k in enumerate(keys) if k not in self._cache]
        if missing:
            fresh = self._encode(rgb[missing])
            for j, i in enumerate(missing):
                self._cache[keys[i]] = fresh[j]
        out = torch.stack([self._cache[k] for k in keys])
        for k in keys:
            self._cache.move_to_end(k)
        while len(self._cache) > self.cfg.cache_size:
            self._cache.popitem(last=False)
        return out

    def _encode(self, rgb):
        x = rgb
        if x.shape[-1] != self.input_size or x.shape[-2] != self.input_size:
            x = F.interpolate(
                x,
                size=(self.input_size, self.input_size),
                mode="bilinear",
                align_corners=False,
                antialias=x.shape[-1] > self.input_size,
            ).clamp(0.0, 1.0)
        x = (x - self.mean) / self.std
        if self.frozen:
            with torch.no_grad():
                return self._dense(x)
        return self._dense(x)

    def digest(self) -> str:
        """sha256 of the network's weights: a checkpoint without the frozen encoder checks it on reload."""
        h = hashlib.sha256()
        for name, p in sorted(self.net.state_dict().items()):
            h.update(name.encode())
            h.update(p.detach().to("cpu").contiguous().numpy().tobytes())
        return h.hexdigest()
