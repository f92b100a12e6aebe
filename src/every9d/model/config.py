"""Configs of the monocular 9D pose baseline (dataclasses with working defaults).

The defaults follow the paper where it says something (`seed/000_b14fee034fb07af7.txt`, "Monocular 9D
Pose Estimation" and "Training Details"): a frozen pretrained image encoder, a LitePT point backbone of
LitePT-S's shape, a two-layer MLP head to 12 numbers, loss weights 1 (translation) / 0.1 (rotation) /
1 (size), AdamW lr 1e-4 with weight decay 5e-4 and an exponential decay of 0.98. What the paper leaves
open is chosen here and said so in the field's comment.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Literal

from every9d.errors import InputError

EncoderBackend = Literal["efficientnet-lite0", "dinov2", "dinov3"]
ENCODER_BACKENDS = ("efficientnet-lite0", "dinov2", "dinov3")
Device = str  # "auto", "cpu", "cuda", "cuda:1", ...


@dataclass
class EncoderConfig:
    """The image encoder: a backend of `every9d.features` whose dense map gives each pixel its patch feature.

    backend: "efficientnet-lite0" (ImageNet weights shipped on PyPI, works offline) or "dinov2"/"dinov3"
        (transformers, from a local folder or the local hub cache only; the paper uses DINO).
    image_size: side the square crop is resized to before the encoder (rounded to the backend's stride).
    freeze: keep the encoder's weights fixed (the paper's 37M parameters, 15M trainable, fit a frozen
        DINOv2 ViT-S/14 of 22M); a frozen encoder runs without gradients and is not saved in checkpoints.
    dense_stride: efficientnet-lite0 only, 16 (112 channels) or 8 (152-channel hypercolumn).
    path / model_id: DINO weights folder (`save_pretrained`) or hub id looked up in the local cache.
    weights: efficientnet-lite0 checkpoint file instead of the shipped one.
    cache_size: a frozen encoder keeps the dense maps of this many samples (by sample key) and reuses
        them in later epochs (0: off). Valid because crops are not augmented: a key's pixels never change.
    """

    backend: EncoderBackend = "efficientnet-lite0"
    image_size: int = 224
    freeze: bool = True
    dense_stride: int = 16
    path: str | None = None
    model_id: str | None = None
    weights: str | None = None
    cache_size: int = 0


@dataclass
class PointConfig:
    """The LitePT-style point backbone (see `every9d.model.points`). Per-stage tuples have one entry per stage.

    enabled: False gives the image-only model (no point backbone; translation and size stay expressed
        in the depth points' median/IQR frame, so depth still sets the scale).
    n_points: pixels sampled per crop (inside the mask, with depth), each back-projected to 3D.
    grid_size: stage-0 voxel side in normalised units (points are median/IQR normalised, so ~0.1 gives
        a few dozen voxels across an object); each later stage doubles it (grid pooling, stride 2).
    channels, depths, conv, attention, heads: LitePT-S's stages (36..504 channels, depths 2-2-2-6-2,
        sparse convolutions in the first three, PointROPE attention in the last two).
    decoder_channels: channels after unpooling back to stage s (s = 0 .. stages-2); stage 0's are the
        per-point geometry feature.
    patch_size: points per attention window along the space-filling curve.
    rope_base: PointROPE frequency base (LitePT's default 100); head dim must be a multiple of 6.
    image_feature_dim: each point's patch feature is projected to this before it enters the backbone.
    """

    enabled: bool = True
    n_points: int = 1024
    grid_size: float = 0.08
    channels: tuple[int, ...] = (36, 72, 144, 252, 504)
    depths: tuple[int, ...] = (2, 2, 2, 6, 2)
    conv: tuple[bool, ...] = (True, True, True, False, False)
    attention: tuple[bool, ...] = (False, False, False, True, True)
    heads: tuple[int, ...] = (2, 4, 8, 14, 28)
    decoder_channels: tuple[int, ...] = (72, 72, 144, 252)
    patch_size: int = 1024
    rope_base: float = 100.0
    mlp_ratio: float = 4.0
    image_feature_dim: int = 64

    def validate(self) -> None:
        n = len(self.channels)
        for name in ("depths", "conv", "attention", "heads"):
            if len(getattr(self, name)) != n:
                raise InputError(f"PointConfig.{name}: expected {n} entries (one per stage), got {getattr(self, name)}")
        if len(self.decoder_channels) != n - 1:
            raise InputError(f"PointConfig.decoder_channels: expected {n - 1} entries, got {self.decoder_channels}")
        for s in range(n):
            if self.attention[s] and (self.channels[s] % self.heads[s] or (self.channels[s] // self.heads[s]) % 6):
                raise InputError(
                    f"PointConfig stage {s}: channels/heads = {self.channels[s]}/{self.heads[s]} must be "
                    "an integer multiple of 6 (PointROPE splits each head into x, y, z rotary pairs)"
                )
        if self.n_points < 8 or self.grid_size <= 0 or self.patch_size < 1:
            raise InputError("PointConfig: n_points >= 8, grid_size > 0 and patch_size >= 1 expected")


@dataclass
class ModelConfig:
    """The whole network. `clamp`: normalised points farther than this from the median are pulled onto
    the sphere of that radius (the paper clamps "beyond a predefined maximum distance"); `fusion_dim`:
    width of the shared per-point layer applied to the concatenated features before pooling (0: none;
    our addition, see `network`); `head_hidden`: width of the two-layer MLP head."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    points: PointConfig = field(default_factory=PointConfig)
    clamp: float = 4.0
    fusion_dim: int = 256
    head_hidden: int = 512

    def validate(self) -> None:
        if self.encoder.backend not in ENCODER_BACKENDS:
            raise InputError(f"EncoderConfig.backend: expected one of {ENCODER_BACKENDS}, got {self.encoder.backend!r}")
        self.points.validate()
        if self.clamp <= 0 or self.head_hidden < 1 or self.fusion_dim < 0:
            raise InputError("ModelConfig: clamp > 0, fusion_dim >= 0 and head_hidden >= 1 expected")


@dataclass
class LossConfig:
    """Weights of the paper (translation 1, rotation 0.1, size 1) and the symmetry-aware rotation term.

    symmetry_aware: the rotation loss is the geodesic angle to the nearest symmetric equivalent of the
        ground truth under the category's group (closed form for continuous groups), instead of the
        angle to the ground truth itself (the paper's loss).
    """

    w_translation: float = 1.0
    w_rotation: float = 0.1
    w_size: float = 1.0
    symmetry_aware: bool = True


@dataclass
class TrainConfig:
    """The optimisation. `batch_size` is per process (the CLI divides a global batch by the world size).

    lr_decay is applied every `decay_every` steps (StepLR): the paper gives the factor 0.98 but not the
    interval; 1000 steps makes 100K iterations end at 0.98^100 = 0.13 of the initial rate.
    checkpoint_every: steps between resumable checkpoints (one is always written at the end).
    second_orientation_only: samples of the second (mixed-in) dataset get only the rotation loss.
    crop_size: side the exported crops are collated to (used by the CLI's data loading and `predict`).
    grad_clip: clip the gradient norm to this (0: off; the paper does not mention clipping).
    """

    steps: int = 1000
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 5e-4
    lr_decay: float = 0.98
    decay_every: int = 1000
    checkpoint_every: int = 500
    seed: int = 0
    device: Device = "auto"
    loss: LossConfig = field(default_factory=LossConfig)
    second_orientation_only: bool = True
    crop_size: int = 224
    grad_clip: float = 0.0
    progress: bool = True

    def validate(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.decay_every < 1 or self.checkpoint_every < 1:
            raise InputError("TrainConfig: steps, batch_size, decay_every and checkpoint_every must be >= 1")
        if not (self.lr > 0 and 0 < self.lr_decay <= 1 and self.weight_decay >= 0):
            raise InputError("TrainConfig: lr > 0, 0 < lr_decay <= 1 and weight_decay >= 0 expected")


def to_dict(cfg) -> dict:
    """A config as plain JSON data (tuples become lists)."""
    return asdict(cfg)


def _build(cls, data: dict, where: str):
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected an object, got {type(data).__name__}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise InputError(f"{where}: unknown fields {unknown}; expected some of {sorted(known)}")
    kwargs = {}
    nested = {"encoder": EncoderConfig, "points": PointConfig, "loss": LossConfig}
    for name, value in data.items():
        if name in nested:
            kwargs[name] = _build(nested[name], value, f"{where}.{name}")
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def model_config_from_dict(data: dict, where: str = "model config") -> ModelConfig:
    cfg = _build(ModelConfig, data, where)
    cfg.validate()
    return cfg


def train_config_from_dict(data: dict, where: str = "train config") -> TrainConfig:
    cfg = _build(TrainConfig, data, where)
    cfg.validate()
    return cfg


def tiny_model_config(**encoder) -> ModelConfig:
    """A small network for tests and CPU benchmarks: three stages (conv, conv, attention), 32-96 channels."""
    return ModelConfig(
        encoder=EncoderConfig(image_size=encoder.pop("image_size", 64), **encoder),
        points=PointConfig(
            n_points=256,
            grid_size=0.2,
            channels=(24, 48, 96),
            depths=(1, 1, 1),
            conv=(True, True, False),
            attention=(False, False, True),
            heads=(1, 2, 4),
            decoder_channels=(32, 48),
            patch_size=128,
            image_feature_dim=32,
        ),
        fusion_dim=128,
        head_hidden=128,
    )
