"""Cluster purity of every video embedding tried (issue 10): what separates categories offline.

For each demo output folder given (OUT/ws: its videos, masks and reconstructed surfaces), every
variant's embedding of every video (bad ones included, as the pipeline clusters them) is
computed with efficientnet-lite0 and clustered by `spherical_kmeans` into k = number of
categories for 10 k-means seeds. Reported per variant, mean over seeds (and worlds):

- NMI and ARI against the true categories (`clustering.purity`);
- no-ref: categories left without a reference (none of their videos is a cluster's medoid);
- covered: share of the seeds for which every category has a reference;
- 1-NN: share of videos whose nearest other video (cosine) has their category (no clustering).

Variants: the crop's background kept (the embedding before this work) or filled with the mean
colour outside the mask; the layer pooled (block 14 / 15 of Lite0, or the 1280-d head the
classifier sees); mean or GeM (p = 3) pooling over the image; 8 or 16 frames; input size 160 or
224 px; the shape descriptor of the surface alone and combined with appearance (shape share of
the cosine similarity 0.2, 0.35); and the k-means with one k-means++ seeding instead of the
restarts (`KMeansConfig.n_init`). Embeddings are cached under OUT/bench_embedding/.

    .venv/bin/python benchmarks/bench_embedding.py OUT [OUT ...]
    # what the offline default costs against DINO per frame (architectures with random weights:
    # the real weights cannot be downloaded here, and time does not depend on the weights)
    .venv/bin/python benchmarks/bench_embedding.py --cost
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def videos(out: Path):
    from every9d.data.loaders import load_sequence
    from every9d.pipeline.workspace import Workspace

    ws = Workspace.open(out / "ws" if (out / "ws").is_dir() else out)
    rows = []
    for vid in ws.done_videos("reconstruct"):
        art = ws.artifacts("reconstruct", vid)
        rows.append((vid, load_sequence(ws.data_root, ws.format, vid), ws.video_dir(vid) / art["surface"]))
    return rows


def appearance_variants(rows, size: int, frames: int, background: str) -> dict[str, np.ndarray]:
    """{"<layer>_<pool>": (N, D)} for one crop setting (one network pass per frame set)."""
    import torch

    from every9d.features.backends import get_extractor
    from every9d.features.config import FeatureConfig
    from every9d.features.embedding import embedding_frames, pool_embedding

    ext = get_extractor("efficientnet-lite0", image_size=size)
    fc = FeatureConfig(image_size=size, embedding_frames=frames, background=background)
    out: dict[str, list] = {}
    for _, seq, _ in rows:
        x = ext.preprocess(embedding_frames(seq, fc, ext.input_size(size, size)[0]))
        with torch.no_grad():
            taps, head = ext.folded.run(x, len(ext.folded.blocks) - 1, (14, 15), True)
        for layer, t in (("block14", taps[14]), ("block15", taps[15]), ("head", head)):
            out.setdefault(f"{layer}_mean", []).append(pool_embedding(t.mean((2, 3)).numpy()))
            gem = t.clamp_min(1e-6).pow(3).mean((2, 3)).pow(1.0 / 3.0)
            out.setdefault(f"{layer}_gem", []).append(pool_embedding(gem.numpy()))
    return {k: np.stack(v) for k, v in out.items()}


def shape_descriptors(rows) -> np.ndarray:
    from every9d.features.config import FeatureConfig
    from every9d.features.embedding import surface_shape_descriptor
    from every9d.features.featured_surface import FeaturedSurface

    fc = FeatureConfig()
    return np.stack([surface_shape_descriptor(FeaturedSurface.load(p), fc) for _, _, p in rows])


def evaluate(E: np.ndarray, cats: list[str], seeds: int, n_init: int | None) -> dict:
    from every9d.clustering import KMeansConfig, medoids, spherical_kmeans
    from every9d.clustering.purity import purity

    En = E / np.linalg.norm(E, axis=1, keepdims=True)
    c = np.asarray(cats)
    S = En @ En.T
    np.fill_diagonal(S, -np.inf)
    k = len(set(cats))
    ps = []
    for s in range(seeds):
        r = spherical_kmeans(En, k, KMeansConfig(seed=s, n_init=n_init))
        ps.append(purity(c, r.labels, list(medoids(En, r.labels).values())))
    return {
        "nmi": float(np.mean([p.nmi for p in ps])),
        "ari": float(np.mean([p.ari for p in ps])),
        "no_ref": float(np.mean([len(p.without_reference) for p in ps])),
        "covered": float(np.mean([not p.without_reference for p in ps])),
        "nn1": float(np.mean(c[S.argmax(1)] == c)),
    }


def cost(frames: int = 16, threads: int = 1) -> None:
    """Seconds per frame of global + dense features: efficientnet-lite0 (the offline default) vs
    the DINOv2 ViT-S/14 and ViT-L/14 and DINOv3 ViT-S/16 architectures (random weights)."""
    import torch
    import transformers

    from every9d.features.backends import get_extractor
    from every9d.features.dino import Dinov2Extractor, Dinov3Extractor

    torch.set_num_threads(threads)
    ims = np.random.default_rng(0).integers(0, 256, (frames, 224, 224, 3)).astype(np.uint8)
    rows = [("efficientnet-lite0 (ImageNet weights)", get_extractor("efficientnet-lite0", image_size=224))]
    torch.manual_seed(0)
    v2 = dict(image_size=224, patch_size=14)
    rows.append(
        (
            "DINOv2 ViT-S/14 architecture",
            Dinov2Extractor(
                image_size=224,
                model=transformers.Dinov2Model(
                    transformers.Dinov2Config(hidden_size=384, num_hidden_layers=12, num_attention_heads=6, **v2)
                ),
            ),
        )
    )
    rows.append(
        (
            "DINOv2 ViT-L/14 architecture (the paper's size)",
            Dinov2Extractor(
                image_size=224,
                model=transformers.Dinov2Model(
                    transformers.Dinov2Config(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, **v2)
                ),
            ),
        )
    )
    rows.append(
        (
            "DINOv3 ViT-S/16 architecture",
            Dinov3Extractor(
                image_size=224,
                model=transformers.DINOv3ViTModel(
                    transformers.DINOv3ViTConfig(
                        hidden_size=384,
                        num_hidden_layers=12,
                        num_attention_heads=6,
                        intermediate_size=1536,
                        patch_size=16,
                        num_register_tokens=4,
                    )
                ),
            ),
        )
    )
    base = None
    print(f"{frames} frames at 224 px, {threads} thread(s): seconds per frame (global + dense), best of 2")
    for name, ext in rows:
        ext.extract(ims[:2])  # warm-up
        best = min(_timed(lambda: ext.extract(ims)) for _ in range(2)) / frames
        base = base or best
        print(f"  {name:50s} {best:.4f} s/frame  {best / base:5.1f}x  dense {ext.dim}-d, global {ext.global_dim}-d")


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", nargs="*")
    ap.add_argument("--cost", action="store_true", help="time per frame of lite0 vs DINO architectures, then exit")
    ap.add_argument("--seeds", type=int, default=10, help="k-means seeds per variant")
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    if args.cost:
        cost()
        return
    import torch

    from every9d.features.embedding import combine_embeddings

    torch.set_num_threads(1)
    table: dict[str, list[dict]] = {}
    for out in map(Path, args.out):
        t0 = time.perf_counter()
        rows = videos(out)
        cats = [seq.category for _, seq, _ in rows]
        cache = out / "bench_embedding"
        cache.mkdir(exist_ok=True)
        emb: dict[str, np.ndarray] = {}
        for size, frames, background in ((160, 8, "keep"), (160, 8, "fill"), (160, 16, "fill"), (224, 8, "fill")):
            tag = f"{background} {size}px {frames}f"
            f = cache / f"{background}_{size}_{frames}.npz"
            if f.exists():
                got = dict(np.load(f))
            else:
                got = appearance_variants(rows, size, frames, background)
                np.savez(f, **got)
            for k, v in got.items():
                emb[f"{tag} {k}"] = v
        f = cache / "shape.npy"
        shape = np.load(f) if f.exists() else shape_descriptors(rows)
        np.save(f, shape)
        emb["shape descriptor alone"] = shape
        base = emb["fill 160px 8f head_mean"]
        for w in (0.2, 0.35):
            emb[f"fill 160px 8f head_mean + shape {w}"] = np.stack(
                [combine_embeddings(a, s, w) for a, s in zip(base, shape)]
            )
        for name, E in emb.items():
            table.setdefault(name, []).append(evaluate(E, cats, args.seeds, None))
        for name in ("keep 160px 8f head_mean", "fill 160px 8f head_mean", "fill 160px 8f head_mean + shape 0.2"):
            table.setdefault(f"{name}, one k-means++ seeding", []).append(evaluate(emb[name], cats, args.seeds, 1))
        print(f"{out}: {len(rows)} videos, {len(set(cats))} categories ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"\nmean over {len(args.out)} world(s) x {args.seeds} k-means seeds (k = number of categories)")
    print("| embedding | NMI | ARI | categories without a reference | all covered | 1-NN same category |")
    print("|---|---|---|---|---|---|")
    for name, rs in table.items():
        m = {k: np.mean([r[k] for r in rs]) for k in rs[0]}
        print(
            f"| {name} | {m['nmi']:.3f} | {m['ari']:.3f} | {m['no_ref']:.2f} | {100 * m['covered']:.0f}% | {100 * m['nn1']:.1f}% |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=1))


if __name__ == "__main__":
    main()
