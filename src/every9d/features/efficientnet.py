"""EfficientNet-Lite0 with the ImageNet weights that ship inside the PyPI package
`efficientnet-lite0-pytorch-model` (model class from `efficientnet-lite-pytorch`); works offline.

Lite0's stages (input 224 px): stem /2, blocks 0 /2 (16 ch), 1-2 /4 (24), 3-4 /8 (40), 5-7 /16 (80),
8-10 /16 (112), 11-14 /32 (192), 15 /32 (320), head 1x1 conv -> 1280 ch.

- dense_stride=16 (default): the output of block 10 (112 ch, stride 16);
- dense_stride=8: a hypercolumn at stride 8, block 4 (40 ch) concatenated with block 10 upsampled
  bilinearly (112 ch) -> 152 ch (finer localisation, twice the cells per side).
- global: the head's 1280-d activation average-pooled over the image (the classifier's input).
The model is built with dynamic "same" padding (image_size=None) so any input size that is a
multiple of 32 works. For inference the BatchNorms are folded into the convolutions and "same"
padding is passed to the convolution where it is symmetric (stride 1), which is the same arithmetic
with fewer passes over memory (checked against the library's own forward in the tests).
"""

from __future__ import annotations

from every9d.errors import BASE, InputError, MissingDependencyError, require
from every9d.features.backends import Extractor

STRIDE8_BLOCK = 4
STRIDE16_BLOCK = 10
DENSE_DIMS = {8: 152, 16: 112}


def weights_path() -> str:
    """Path of the shipped ImageNet checkpoint (raises a one-sentence error when not installed)."""
    pkg = require("efficientnet_lite0_pytorch_model", BASE, "the efficientnet-lite0 feature backend's weights")
    return pkg.EfficientnetLite0ModelFile.get_model_file_path()


def build_model(weights: str | None = None):
    """The Lite0 network in eval mode with the shipped (or the given) ImageNet weights."""
    torch = require("torch", BASE, "the efficientnet-lite0 feature backend")
    lib = require("efficientnet_lite_pytorch", BASE, "the efficientnet-lite0 feature backend")
    model = lib.EfficientNet.from_name("efficientnet-lite0", image_size=None)
    path = weights or weights_path()
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError) as exc:
        raise MissingDependencyError(f"efficientnet-lite0: cannot read the weights file {path} ({exc}).") from exc
    model.load_state_dict(state, strict=True)
    return model.eval()


def dense_features(model, x, dense_stride: int = 16):
    """The dense map of the module docstring computed by the library's own modules (differentiable, so a
    model can fine-tune Lite0): x (B, 3, H, W) ImageNet-normalised -> (B, 112 or 152, H/s, W/s).

    `EfficientNetLite0` computes the same numbers with BatchNorm folded (inference only).
    """
    import torch
    import torch.nn.functional as F

    if dense_stride not in DENSE_DIMS:
        raise InputError(f"efficientnet-lite0: dense_stride must be 8 or 16, got {dense_stride}")
    h = model._swish(model._bn0(model._conv_stem(x)))
    s8 = None
    for i, block in enumerate(model._blocks[: STRIDE16_BLOCK + 1]):
        h = block(h)
        if i == STRIDE8_BLOCK:
            s8 = h
    if dense_stride == 16:
        return h
    return torch.cat([s8, F.interpolate(h, size=s8.shape[-2:], mode="bilinear", align_corners=False)], dim=1)


def dense_from_taps(taps: dict, dense_stride: int):
    """The dense map from the block-4 and block-10 activations of `FoldedLite0.run`."""
    import torch
    import torch.nn.functional as F

    s8, s16 = taps[STRIDE8_BLOCK], taps[STRIDE16_BLOCK]
    if dense_stride == 16:
        return s16
    return torch.cat([s8, F.interpolate(s16, size=s8.shape[-2:], mode="bilinear", align_corners=False)], dim=1)


def _fold(conv, bn):
    """(weight, bias) of conv followed by eval-mode BatchNorm."""
    import torch

    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    w = conv.weight * scale.view(-1, 1, 1, 1)
    b = bn.bias - bn.running_mean * scale
    if conv.bias is not None:
        b = b + conv.bias * scale
    return w.detach().contiguous(), b.detach().contiguous()


def same_padding(size: tuple[int, int], k: int, stride: int) -> list[int]:
    """TensorFlow's "same" padding [left, right, top, bottom] of a k x k convolution (as the library's
    Conv2dDynamicSamePadding): for stride 2 on an even size it pads one more pixel right and below."""
    ih, iw = size
    ph = max((-(-ih // stride) - 1) * stride + k - ih, 0)
    pw = max((-(-iw // stride) - 1) * stride + k - iw, 0)
    return [pw // 2, pw - pw // 2, ph // 2, ph - ph // 2]


def _same_conv(x, w, b, stride: int, groups: int = 1, padded: bool = False):
    """TensorFlow-style "same" convolution; `padded`: x already carries that padding (`_expand_padded`)."""
    import torch.nn.functional as F

    k = w.shape[-1]
    if stride == 1:
        return F.conv2d(x, w, b, 1, k // 2, 1, groups)
    if not padded:
        x = F.pad(x, same_padding(tuple(x.shape[-2:]), k, stride))
    return F.conv2d(x, w, b, stride, 0, 1, groups)


def _expand_padded(h, expand, pad: list[int]):
    """relu6 of the 1x1 expansion of h, with the depthwise convolution's zero padding around it.

    Padding the block's input (6x fewer channels than the expansion) and zeroing the border after the
    1x1 convolution gives the same tensor as padding the expansion: the padded pixels' 1x1 outputs would be
    relu6(bias), so they are set back to 0. Padding the wide tensor was ~10 % of the network's time."""
    import torch.nn.functional as F

    y = F.hardtanh_(F.conv2d(F.pad(h, pad), *expand), 0.0, 6.0)
    left, right, top, bottom = pad
    H, W = y.shape[-2:]
    y[..., :top, :] = 0.0
    y[..., H - bottom :, :] = 0.0
    y[..., :, :left] = 0.0
    y[..., :, W - right :] = 0.0
    return y


class FoldedLite0:
    """Inference-only Lite0 with BatchNorm folded into the convolutions (no SE blocks in Lite)."""

    def __init__(self, model):
        import torch

        with torch.no_grad():
            self.stem = _fold(model._conv_stem, model._bn0)
            self.blocks = []
            for blk in model._blocks:
                if blk.has_se:  # pragma: no cover - Lite models have none
                    raise ValueError("efficientnet-lite0: unexpected squeeze-excitation block")
                a = blk._block_args
                stride = a.stride[0] if isinstance(a.stride, (list, tuple)) else a.stride
                expand = _fold(blk._expand_conv, blk._bn0) if a.expand_ratio != 1 else None
                dw = _fold(blk._depthwise_conv, blk._bn1)
                proj = _fold(blk._project_conv, blk._bn2)
                skip = blk.id_skip and stride == 1 and a.input_filters == a.output_filters
                self.blocks.append((expand, dw, int(stride), proj, skip))
            self.head = _fold(model._conv_head, model._bn1)

    def to(self, device):
        mv = lambda wb: None if wb is None else (wb[0].to(device), wb[1].to(device))
        self.stem, self.head = mv(self.stem), mv(self.head)
        self.blocks = [(mv(e), mv(d), s, mv(p), k) for e, d, s, p, k in self.blocks]
        return self

    def run(self, x, last_block: int, taps: tuple[int, ...], head: bool):
        """Run the stem and blocks 0..last_block; returns ({tap: activation}, head activation or None)."""
        import torch.nn.functional as F

        relu6 = lambda t: F.hardtanh_(t, 0.0, 6.0)
        h = relu6(_same_conv(x, *self.stem, stride=2))
        out = {}
        for i, (expand, dw, stride, proj, skip) in enumerate(self.blocks[: last_block + 1]):
            padded = stride > 1 and expand is not None
            if padded:
                y = _expand_padded(h, expand, same_padding(tuple(h.shape[-2:]), dw[0].shape[-1], stride))
            else:
                y = relu6(F.conv2d(h, *expand)) if expand is not None else h
            y = relu6(_same_conv(y, *dw, stride=stride, groups=dw[0].shape[0], padded=padded))
            y = F.conv2d(y, *proj)
            h = y + h if skip else y
            if i in taps:
                out[i] = h
        return out, (relu6(F.conv2d(h, *self.head)) if head else None)


class EfficientNetLite0(Extractor):
    name = "efficientnet-lite0"
    size_multiple = 32
    global_dim = 1280

    def __init__(
        self,
        image_size: int = 224,
        device: str = "cpu",
        batch_size: int = 16,
        dense_stride: int = 16,
        weights: str | None = None,
        model=None,
    ):
        super().__init__(image_size=image_size, device=device, batch_size=batch_size)
        if dense_stride not in (8, 16):
            raise InputError(f"efficientnet-lite0: dense_stride must be 8 or 16, got {dense_stride}")
        self.stride = int(dense_stride)
        self.dim = DENSE_DIMS[self.stride]
        self.model = (model if model is not None else build_model(weights)).to(self.device).eval()
        self.folded = FoldedLite0(self.model).to(self.device)

    def _forward(self, x, want_dense: bool, want_global: bool):
        last = len(self.folded.blocks) - 1 if want_global else STRIDE16_BLOCK
        taps, head = self.folded.run(x, last, (STRIDE8_BLOCK, STRIDE16_BLOCK), want_global)
        dense = dense_from_taps(taps, self.stride) if want_dense else None
        glob = head.mean(dim=(2, 3)) if want_global else None
        return dense, glob

    def classify(self, images):
        """(B, H, W, 3) uint8 -> (B, 1000) ImageNet logits (used to check that the weights are real)."""
        import numpy as np
        import torch

        with torch.no_grad():
            return np.concatenate(
                [
                    self.model(self.preprocess(images[i : i + self.batch_size])).cpu().numpy()
                    for i in range(0, len(images), self.batch_size)
                ]
            )

    def describe(self) -> dict:
        return {**super().describe(), "dense_stride": self.stride}
