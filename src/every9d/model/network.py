"""The monocular 9D pose network: image encoder + back-projected points + LitePT-style backbone + MLP head.

    crop rgb, depth, mask, K
      -> encoder dense map (B, D, h, w)
      -> n sampled pixels: camera-frame points (median/IQR normalised) with their patch feature
      -> per-point geometry feature (point backbone on xyz, colour and the projected patch feature)
      -> [projected patch feature, geometry feature] per point, mean- and max-pooled over the points
      -> two-layer MLP -> 12 numbers: t (3), size (3), rotation (6D, first two columns, Gram-Schmidt)

Translation and size are predicted in the normalised frame of the crop's points (see `fusion`), so the
output is in the units of the depth; size goes through softplus to stay positive. With the point
backbone disabled (image-only) the per-point feature is the projected patch feature alone.
"""

from __future__ import annotations

from every9d.errors import InputError, require
from every9d.model import fusion
from every9d.model.config import ModelConfig
from every9d.model.encoders import ImageEncoder
from every9d.model.points import PointBackbone

torch = require("torch", "neural", "the pose model")
nn = torch.nn
F = torch.nn.functional

BATCH_TENSORS = ("rgb", "depth", "mask", "K", "R", "t", "extent", "has_depth", "has_translation")


def rotation_from_6d(d6):
    """(B, 6) -> (B, 3, 3) with columns b1, b2, b1 x b2 (Zhou et al.; as geometry.rotation_from_6d)."""
    a1, a2 = d6[:, :3], d6[:, 3:]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    return torch.stack([b1, b2, torch.cross(b1, b2, dim=-1)], dim=-1)


def check_batch(batch: dict) -> None:
    """One clear error when a batch does not follow the batch contract of docs/export-format.md."""
    missing = [k for k in ("rgb", "depth", "mask", "K", "has_depth", "key", "symmetry", "category") if k not in batch]
    if missing:
        raise InputError(f"pose model batch: missing {missing} (expected the export's collate() batch dict)")
    rgb = batch["rgb"]
    if rgb.ndim != 4 or rgb.shape[1] != 3 or rgb.shape[2] != rgb.shape[3]:
        raise InputError(f"pose model batch: rgb must be (B, 3, S, S), got {tuple(rgb.shape)}")
    B, S = rgb.shape[0], rgb.shape[-1]
    for k, shape in (("depth", (B, 1, S, S)), ("mask", (B, 1, S, S)), ("K", (B, 3, 3))):
        if tuple(batch[k].shape) != shape:
            raise InputError(f"pose model batch: {k} must be {shape}, got {tuple(batch[k].shape)}")


class PoseNet(nn.Module):
    def __init__(self, cfg: ModelConfig, encoder_model=None):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.encoder = ImageEncoder(cfg.encoder, model=encoder_model)
        p = cfg.points
        self.image_proj = nn.Sequential(
            nn.Linear(self.encoder.dim, p.image_feature_dim), nn.LayerNorm(p.image_feature_dim)
        )
        fused = p.image_feature_dim + 2  # + the pixel's position in the crop (pooling alone would lose it)
        self.points = None
        if p.enabled:
            self.points = PointBackbone(3 + 3 + p.image_feature_dim, p, cfg.clamp)
            fused += self.points.out_channels + 3  # + the normalised point
        self.fuse = None
        if cfg.fusion_dim:
            self.fuse = nn.Sequential(nn.Linear(fused, cfg.fusion_dim), nn.LayerNorm(cfg.fusion_dim), nn.GELU())
            fused = cfg.fusion_dim
        self.head = nn.Sequential(nn.Linear(2 * fused, cfg.head_hidden), nn.GELU(), nn.Linear(cfg.head_hidden, 12))

    def forward(self, batch: dict, seed: int = 0, step: int = -1) -> dict:
        """Predictions for a batch (a docs/export-format.md batch dict, tensors on the model's device).

        Returns t (B, 3), extent (B, 3), R (B, 3, 3) in camera units, the normalised-frame t_n, e_n,
        the normalisation center/scale and `geometry` (B,) (False: no usable depth, t/extent meaningless).
        """
        check_batch(batch)
        rgb, depth, mask, K = batch["rgb"], batch["depth"], batch["mask"], batch["K"]
        S = rgb.shape[-1]
        dense = self.encoder(rgb, batch["key"])
        index, geometry = fusion.sample_pixels(
            mask, depth, batch["has_depth"], batch["key"], self.cfg.points.n_points, seed, step
        )
        pts = fusion.backproject(index, depth, K, geometry)
        xyz, center, scale = fusion.normalize_points(pts, self.cfg.clamp)
        img = self.image_proj(fusion.gather_cells(dense, index, S))
        feats = [img, fusion.pixel_position(index, S).to(img.dtype)]
        if self.points is not None:
            feats += [self.points(xyz, torch.cat([xyz, fusion.rgb_at(rgb, index), img], dim=-1)), xyz]
        per_point = torch.cat(feats, dim=-1)
        if self.fuse is not None:
            per_point = self.fuse(per_point)
        pooled = torch.cat([per_point.mean(dim=1), per_point.max(dim=1).values], dim=-1)
        out = self.head(pooled)
        t_n, e_n = out[:, :3], F.softplus(out[:, 3:6])
        R = rotation_from_6d(out[:, 6:])
        t, extent = fusion.denormalize(t_n, e_n, center, scale)
        return {
            "t": t,
            "extent": extent,
            "R": R,
            "t_n": t_n,
            "e_n": e_n,
            "center": center,
            "scale": scale,
            "geometry": geometry,
        }

    def train(self, mode: bool = True):
        super().train(mode)
        self.encoder.train(mode)  # keeps a frozen backbone in eval mode
        return self

    def trainable_state_dict(self) -> dict:
        """The state to checkpoint: everything except a frozen encoder's weights (rebuilt from its source)."""
        state = self.state_dict()
        if self.encoder.frozen:
            state = {k: v for k, v in state.items() if not k.startswith("encoder.")}
        return state

    def load_trainable_state_dict(self, state: dict, where: str = "checkpoint") -> None:
        missing, unexpected = self.load_state_dict(state, strict=False)
        missing = [k for k in missing if not (self.encoder.frozen and k.startswith("encoder."))]
        if missing or unexpected:
            raise InputError(
                f"{where}: weights do not match the model config (missing {missing[:5]}, "
                f"unexpected {list(unexpected)[:5]})"
            )


def count_parameters(model) -> dict:
    """{"total", "trainable", "frozen", "parts": {name: {"total", "trainable"}}} for the top-level parts."""

    def counts(module):
        ps = list(module.parameters())
        return {"total": sum(p.numel() for p in ps), "trainable": sum(p.numel() for p in ps if p.requires_grad)}

    parts = {name: counts(m) for name, m in model.named_children()}
    c = counts(model)
    return {"total": c["total"], "trainable": c["trainable"], "frozen": c["total"] - c["trainable"], "parts": parts}


def format_parameters(counts: dict) -> str:
    """'parameters: 9.62M total, 4.97M trainable (encoder 4.65M/0, points ...)'."""
    m = lambda n: f"{n / 1e6:.2f}M"  # noqa: E731
    parts = ", ".join(f"{k} {m(v['total'])}/{m(v['trainable'])}" for k, v in counts["parts"].items())
    return f"parameters: {m(counts['total'])} total, {m(counts['trainable'])} trainable ({parts}; total/trainable)"
