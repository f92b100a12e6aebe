"""A LitePT-style point backbone in pure PyTorch (CPU and GPU).

LitePT (Yue et al. 2025, github.com/prs-eth/LitePT) stacks stages on a voxel grid: sparse 3x3x3
convolutions in the early, high-resolution stages, point-transformer attention in the late ones,
stride-2 grid pooling between stages, grid unpooling with skip connections back up, and PointROPE, a
training-free 3D rotary position encoding, instead of convolutional position encodings. The paper's
pose model uses it as the point backbone.

Why not LitePT's own code: its model file imports `flash_attn` and `spconv` unconditionally, and its
PointROPE and serialization are CUDA extensions; spconv's CPU build is not supported upstream. Nothing
of that runs on the CPU machines this package is developed and tested on. This module is an
independent re-implementation of the same design from its description (no code copied):

- `SubmanifoldConv`: a submanifold sparse convolution (outputs only at occupied voxels), written as a
  gather of the 27 neighbours found by binary search in the sorted voxel keys, then one matmul.
- `GridPooling` / `GridUnpooling`: stride-2 voxel pooling (linear projection then max over children)
  and unpooling (projected coarse feature broadcast to the children plus a projected skip feature).
- `PointROPEAttention`: attention over windows of `patch_size` consecutive voxels along a z-order
  curve (alternating x-y-z and y-x-z bit orders between blocks, as LitePT alternates its orders),
  with rotary encodings of the integer grid coordinates (each head split into x, y, z thirds of
  rotary pairs, frequencies base^(-i/Q)), through `torch.nn.functional.scaled_dot_product_attention`.
- LayerNorm everywhere (LitePT uses BatchNorm in the embedding and pooling layers): per-voxel norms
  make a sample's output independent of the rest of its batch and need no SyncBatchNorm under DDP.
Not reproduced: the Hilbert curve orders, order shuffling during training and drop path.
"""

from __future__ import annotations

from dataclasses import dataclass

from every9d.errors import require
from every9d.model.config import PointConfig

torch = require("torch", "neural", "the pose model")
nn = torch.nn
F = torch.nn.functional

_BITS = 12  # grid coordinates per axis < 4096 at every stage
_OFFSETS = torch.tensor([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)])


def voxel_keys(batch, grid):
    """One int64 key per (batch, x, y, z); grid coordinates in [-1, 2^12 - 1) (the -1 of a neighbour offset)."""
    g = grid + 1
    return (batch << (3 * _BITS)) | (g[:, 0] << (2 * _BITS)) | (g[:, 1] << _BITS) | g[:, 2]


def neighbour_index(batch, grid):
    """(V, 27) row of each voxel's neighbour at every offset of the 3x3x3 kernel, -1 where unoccupied."""
    keys = voxel_keys(batch, grid)
    order = torch.argsort(keys)
    sorted_keys = keys[order]
    off = _OFFSETS.to(grid.device)
    nk = voxel_keys(batch[:, None].expand(-1, 27).reshape(-1), (grid[:, None, :] + off[None]).reshape(-1, 3))
    pos = torch.searchsorted(sorted_keys, nk).clamp(max=len(keys) - 1)
    hit = sorted_keys[pos] == nk
    return torch.where(hit, order[pos], torch.full_like(pos, -1)).view(-1, 27)


def zorder_code(grid, axes=(0, 1, 2)):
    """Morton code interleaving the bits of grid[:, axes[0]], grid[:, axes[1]], grid[:, axes[2]]."""
    code = torch.zeros(len(grid), dtype=torch.int64, device=grid.device)
    for bit in range(_BITS):
        for j, a in enumerate(axes):
            code |= ((grid[:, a] >> bit) & 1) << (3 * bit + (2 - j))
    return code


@dataclass
class Voxels:
    """A batch of sparse voxel sets: integer `grid` (V, 3), `batch` (V,), features `feat` (V, C).

    `neighbours` caches the (V, 27) kernel map (one per stage, as spconv's indice_key does) and
    `windows` the attention windows per curve order."""

    grid: torch.Tensor
    batch: torch.Tensor
    feat: torch.Tensor
    neighbours: torch.Tensor | None = None
    windows: dict | None = None

    def kernel_map(self):
        if self.neighbours is None:
            self.neighbours = neighbour_index(self.batch, self.grid)
        return self.neighbours

    def with_feat(self, feat) -> Voxels:
        return Voxels(self.grid, self.batch, feat, self.neighbours, self.windows)


class SubmanifoldConv(nn.Module):
    """3x3x3 submanifold sparse convolution: out[v] = sum_k W_k feat[neighbour_k(v)] + b."""

    def __init__(self, c_in: int, c_out: int, bias: bool = True):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(27 * c_in, c_out))
        nn.init.kaiming_uniform_(self.weight.T, a=5**0.5)  # as nn.Linear with fan_in = 27 * c_in
        self.bias = nn.Parameter(torch.zeros(c_out)) if bias else None

    def forward(self, vox: Voxels):
        nbr = vox.kernel_map()
        padded = torch.cat([vox.feat, vox.feat.new_zeros(1, vox.feat.shape[1])])
        gathered = padded[nbr].reshape(len(nbr), -1)  # (V, 27 * C_in); index -1 picks the zero row
        out = gathered @ self.weight
        return out + self.bias if self.bias is not None else out


def point_rope(x, pos, base: float):
    """Rotary encoding of 3D integer positions. x (..., N, D) with D % 6 == 0, pos (N, 3) -> same shape.

    Head dims [a*D/3, (a+1)*D/3) encode axis a: their first and second halves (u, v) are rotated
    pairwise by pos_a * base^(-i/Q), i = 0..Q-1, Q = D/6."""
    D = x.shape[-1]
    Q = D // 6
    dtype = torch.float64 if x.dtype == torch.float64 else torch.float32  # angles reach ~4000 rad
    inv = base ** (-torch.arange(Q, device=x.device, dtype=dtype) / Q)
    ang = pos.to(dtype)[:, :, None] * inv  # (N, 3, Q)
    cos, sin = torch.cos(ang).to(x.dtype), torch.sin(ang).to(x.dtype)
    xs = x.reshape(*x.shape[:-1], 3, 2, Q)
    u, v = xs[..., 0, :], xs[..., 1, :]
    return torch.stack([u * cos - v * sin, v * cos + u * sin], dim=-2).reshape(x.shape)


def attention_windows(vox: Voxels, patch_size: int, axes) -> tuple:
    """Windows of <= patch_size voxels consecutive along the z-order curve of each sample.

    Returns (index (W, K) of voxel rows with -1 for padding, key mask (W, K) True where real) with
    K = min(patch_size, largest sample)."""
    key = (vox.batch << (3 * _BITS)) | zorder_code(vox.grid, axes)
    order = torch.argsort(key)
    b_sorted = vox.batch[order]
    counts = torch.bincount(b_sorted)
    counts = counts[counts > 0]
    K = int(min(patch_size, int(counts.max())))
    starts = torch.cumsum(counts, 0) - counts
    rank_in_sample = torch.arange(len(order), device=order.device) - torch.repeat_interleave(starts, counts)
    n_win = (counts + K - 1) // K
    win_start = torch.cumsum(n_win, 0) - n_win
    slot = (torch.repeat_interleave(win_start, counts) * K) + rank_in_sample
    index = torch.full((int(n_win.sum()) * K,), -1, dtype=torch.int64, device=order.device)
    index[slot] = order
    index = index.view(-1, K)
    return index, index >= 0


class PointROPEAttention(nn.Module):
    def __init__(self, channels: int, heads: int, patch_size: int, rope_base: float, axes):
        super().__init__()
        self.heads, self.patch_size, self.rope_base, self.axes = heads, patch_size, rope_base, tuple(axes)
        self.qkv = nn.Linear(channels, 3 * channels)
        self.proj = nn.Linear(channels, channels)

    def forward(self, vox: Voxels, feat):
        if vox.windows is None:
            vox.windows = {}
        if self.axes not in vox.windows:
            vox.windows[self.axes] = attention_windows(vox, self.patch_size, self.axes)
        index, valid = vox.windows[self.axes]
        V, C = feat.shape
        H, Dh = self.heads, C // self.heads
        qkv = self.qkv(feat).view(V, 3, H, Dh)
        q = point_rope(qkv[:, 0].transpose(0, 1), vox.grid, self.rope_base)  # (H, V, Dh)
        k = point_rope(qkv[:, 1].transpose(0, 1), vox.grid, self.rope_base)
        v = qkv[:, 2].transpose(0, 1)
        safe = index.clamp(min=0)
        W, K = index.shape
        gather = lambda t: t[:, safe].permute(1, 0, 2, 3)  # noqa: E731 - (H, W, K, Dh) -> (W, H, K, Dh)
        mask = valid[:, None, None, :]  # keys that exist; padded queries are dropped below
        out = F.scaled_dot_product_attention(gather(q), gather(k), gather(v), attn_mask=mask)
        out = out.permute(0, 2, 1, 3).reshape(W * K, C)
        result = feat.new_zeros(V, C)
        flat = index.view(-1)
        keep = flat >= 0
        result[flat[keep]] = out[keep]
        return self.proj(result)


class Block(nn.Module):
    """LitePT block: [conv residual: x + LN(Linear(subm_conv(x)))] then [pre-norm attention + MLP]."""

    def __init__(
        self,
        channels: int,
        heads: int,
        conv: bool,
        attention: bool,
        patch_size: int,
        rope_base: float,
        mlp_ratio: float,
        axes,
    ):
        super().__init__()
        self.conv = SubmanifoldConv(channels, channels) if conv else None
        self.conv_out = nn.Sequential(nn.Linear(channels, channels), nn.LayerNorm(channels)) if conv else None
        self.norm0 = None if conv else nn.LayerNorm(channels)
        self.attn = None
        if attention:
            self.norm1 = nn.LayerNorm(channels)
            self.attn = PointROPEAttention(channels, heads, patch_size, rope_base, axes)
            self.norm2 = nn.LayerNorm(channels)
            hidden = int(channels * mlp_ratio)
            self.mlp = nn.Sequential(nn.Linear(channels, hidden), nn.GELU(), nn.Linear(hidden, channels))

    def forward(self, vox: Voxels) -> Voxels:
        x = vox.feat
        x = x + self.conv_out(self.conv(vox)) if self.conv is not None else self.norm0(x)
        if self.attn is not None:
            x = x + self.attn(vox, self.norm1(x))
            x = x + self.mlp(self.norm2(x))
        return vox.with_feat(x)


class GridPooling(nn.Module):
    """Stride-2 pooling: project, max over the children of each coarse voxel, LayerNorm, GELU."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.proj = nn.Linear(c_in, c_out)
        self.norm = nn.LayerNorm(c_out)

    def forward(self, vox: Voxels):
        coarse = torch.div(vox.grid, 2, rounding_mode="floor")
        keys = voxel_keys(vox.batch, coarse)
        uniq, inverse = torch.unique(keys, sorted=True, return_inverse=True)
        first = torch.full((len(uniq),), len(keys), dtype=torch.int64, device=keys.device)
        first.scatter_reduce_(0, inverse, torch.arange(len(keys), device=keys.device), reduce="amin")
        x = self.proj(vox.feat)
        pooled = x.new_zeros(len(uniq), x.shape[1]).scatter_reduce(
            0, inverse[:, None].expand_as(x), x, reduce="amax", include_self=False
        )
        out = Voxels(coarse[first], vox.batch[first], F.gelu(self.norm(pooled)))
        return out, inverse


class GridUnpooling(nn.Module):
    """Back to the finer voxels: GELU(LN(Linear(skip))) + GELU(LN(Linear(coarse)))[parent of each voxel]."""

    def __init__(self, c_coarse: int, c_skip: int, c_out: int):
        super().__init__()
        self.proj = nn.Sequential(nn.Linear(c_coarse, c_out), nn.LayerNorm(c_out), nn.GELU())
        self.proj_skip = nn.Sequential(nn.Linear(c_skip, c_out), nn.LayerNorm(c_out), nn.GELU())

    def forward(self, coarse: Voxels, skip: Voxels, inverse) -> Voxels:
        return skip.with_feat(self.proj_skip(skip.feat) + self.proj(coarse.feat)[inverse])


class PointBackbone(nn.Module):
    """Per-point features from normalised points: forward(xyz (B, N, 3), feat (B, N, C_in)) -> (B, N, C_out).

    The points are voxelised at `grid_size` (features averaged per voxel; the coordinates are clamped to
    +-clamp beforehand, so the grid has at most 2*clamp/grid_size cells per axis), embedded by a
    submanifold convolution, passed through the encoder stages and unpooled back to stage 0; each point
    gets its voxel's feature."""

    def __init__(self, c_in: int, cfg: PointConfig, clamp: float):
        super().__init__()
        cfg.validate()
        if 2 * clamp / cfg.grid_size + 2 >= 2**_BITS:
            raise ValueError(f"points: grid too fine ({2 * clamp / cfg.grid_size:.0f} cells per axis)")
        self.cfg, self.clamp = cfg, float(clamp)
        ch = cfg.channels
        self.embed = SubmanifoldConv(c_in, ch[0], bias=False)
        self.embed_norm = nn.LayerNorm(ch[0])
        self.down = nn.ModuleList([GridPooling(ch[s - 1], ch[s]) for s in range(1, len(ch))])
        self.stages = nn.ModuleList()
        for s in range(len(ch)):
            self.stages.append(
                nn.ModuleList(
                    [
                        Block(
                            ch[s],
                            cfg.heads[s],
                            cfg.conv[s],
                            cfg.attention[s],
                            cfg.patch_size,
                            cfg.rope_base,
                            cfg.mlp_ratio,
                            axes=(0, 1, 2) if i % 2 == 0 else (1, 0, 2),
                        )
                        for i in range(cfg.depths[s])
                    ]
                )
            )
        dec = list(cfg.decoder_channels) + [ch[-1]]
        self.up = nn.ModuleList([GridUnpooling(dec[s + 1], ch[s], dec[s]) for s in range(len(ch) - 1)])
        self.out_channels = dec[0]

    def forward(self, xyz, feat):
        B, N, _ = xyz.shape
        batch = torch.arange(B, device=xyz.device).repeat_interleave(N)
        grid = torch.floor((xyz.reshape(-1, 3) + self.clamp) / self.cfg.grid_size).long().clamp_(min=0)
        keys = voxel_keys(batch, grid)
        uniq, point_voxel = torch.unique(keys, sorted=True, return_inverse=True)
        counts = torch.bincount(point_voxel, minlength=len(uniq)).clamp(min=1)
        f = feat.reshape(B * N, -1)
        mean = f.new_zeros(len(uniq), f.shape[1]).index_add_(0, point_voxel, f) / counts[:, None].to(f.dtype)
        first = torch.full((len(uniq),), B * N, dtype=torch.int64, device=xyz.device)
        first.scatter_reduce_(0, point_voxel, torch.arange(B * N, device=xyz.device), reduce="amin")
        vox = Voxels(grid[first], batch[first], mean)
        vox = vox.with_feat(F.gelu(self.embed_norm(self.embed(vox))))
        skips, inverses = [], []
        for s, blocks in enumerate(self.stages):
            if s > 0:
                skips.append(vox)
                vox, inv = self.down[s - 1](vox)
                inverses.append(inv)
            for block in blocks:
                vox = block(vox)
        for s in reversed(range(len(self.stages) - 1)):
            vox = self.up[s](vox, skips[s], inverses[s])
        return vox.feat[point_voxel].view(B, N, -1)
