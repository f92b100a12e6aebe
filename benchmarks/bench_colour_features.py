"""Would the crop's colour, appended to the efficientnet-lite0 features, settle the within-category
flips (books above all)? A measurement, not a backend: benchmarks/RESULTS.md, "Colour channels in
the projected features (measured, not adopted)".

For one finished world (a demo output folder or a held-out run's workspace, as `bench_design.py`
reads them), every video's surface (the workspace's own mesh) is featurized again with a composite
extractor: the lite0 dense map, upsampled to the `rgb` backend's stride-4 grid and L2-normalised per
cell, followed by `weight` times the rgb backend's first channels (mean colour, or all 13 with the
local colour averages and gradients), centred at 0.5. Every ordered within-category pair of the
non-bad videos is then aligned with the workspace's `AlignConfig` and scored against ground truth
(symmetry-aware, <= 30 degrees). Weight 0 is the workspace's own surfaces (its pairs read from
`bench_design`'s cache), the baseline of the same run.

    .venv/bin/python benchmarks/bench_colour_features.py OUT --weights 0 0.5 --channels colour
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

ACCEPT_DEG = 30.0
CHANNELS = {"colour": 3, "all": 13}  # leading channels of the rgb backend's dense map


def composite_extractor(base, colour, weight: float, n_channels: int):
    """An extractor whose dense map is [l2n(lite0 upsampled), weight * (rgb[:n] - 0.5 on colours)]."""
    from every9d.features.backends import Extractor

    class Composite(Extractor):
        name = base.name  # the alignment's alpha is chosen by this name: lite0's

        def __init__(self):
            self.dim = base.dim + n_channels
            self.global_dim = base.global_dim
            self.stride = colour.stride
            self.size_multiple = base.size_multiple
            self.image_size, self.batch_size, self.device = base.image_size, base.batch_size, base.device

        def dense(self, images):
            import torch
            import torch.nn.functional as F

            a = torch.from_numpy(base.dense(images))
            c = torch.from_numpy(colour.dense(images))[:, :n_channels].clone()
            a = F.interpolate(a, size=c.shape[-2:], mode="bilinear", align_corners=False)
            a = a / a.norm(dim=1, keepdim=True).clamp_min(1e-8)
            c[:, : min(n_channels, 9)] -= 0.5  # the colour channels (the gradients are signed already)
            return torch.cat([a, weight * c], 1).numpy()

        def describe(self):
            return {**base.describe(), "colour_weight": weight, "colour_channels": n_channels}

    return Composite()


def featurize_again(world, ws, vids, weight: float, n_channels: int) -> dict:
    from types import SimpleNamespace

    from every9d.data.loaders import load_sequence
    from every9d.features.backends import get_extractor
    from every9d.features.projection import project_features
    from every9d.reconstruction.types import ObjectReconstruction

    fc = world.feature_config
    base = get_extractor(fc.backend, **fc.extractor_options())
    colour = get_extractor("rgb", image_size=fc.image_size, stride=4)
    ext = composite_extractor(base, colour, weight, n_channels)
    out = {}
    for v in vids:
        s0 = world.surface(v)
        seq = load_sequence(ws.data_root, ws.format, v)
        recon = ObjectReconstruction.load(ws.video_dir(v) / ws.artifacts("reconstruct", v)["recon"])
        mesh = SimpleNamespace(vertices=np.asarray(s0.vertices, np.float64), faces=np.asarray(s0.faces))
        out[v] = project_features(seq, recon, mesh, fc, extractor=ext)
    return out


def pair_accuracy(world, surfaces: dict | None, vids: list[str]) -> dict[str, float]:
    """Per category, the share of ordered within-category pairs placed within ACCEPT_DEG."""
    from every9d.alignment import align
    from every9d.pipeline.simulation import symmetry_group

    by_cat: dict[str, list[str]] = {}
    for v in vids:
        by_cat.setdefault(world.videos[v].category, []).append(v)
    acc = {}
    for cat, members in sorted(by_cat.items()):
        group, right, n = symmetry_group(cat), 0, 0
        for a in members:
            for r in members:
                if a == r:
                    continue
                n += 1
                if surfaces is None:
                    p = world.align(a, r)
                    R = np.asarray(p["R"]) if p["ok"] else None
                else:
                    al = align(surfaces[a], surfaces[r], world.align_config)
                    R = al.ref_from_src.R if al.ok else None
                if R is not None:
                    pred = R.T @ world.videos[r].gt_R
                    right += float(np.degrees(group.error(world.videos[a].gt_R, pred))) <= ACCEPT_DEG
        acc[cat] = 100.0 * right / max(n, 1)
    return acc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("out", type=Path, help="a demo output folder or a workspace folder")
    ap.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.5], help="colour weights (0 = baseline)")
    ap.add_argument("--channels", choices=sorted(CHANNELS), default="colour", help="which rgb channels")
    ap.add_argument("--categories", nargs="*", default=None, help="only these categories (default: all)")
    args = ap.parse_args()
    from bench_design import load_world

    from every9d.pipeline.workspace import Workspace

    world = load_world(args.out)
    ws = Workspace.open(args.out / "ws" if (args.out / "ws").is_dir() else args.out)
    vids = [
        v
        for v in sorted(world.videos)
        if not world.videos[v].bad and (not args.categories or world.videos[v].category in args.categories)
    ]
    rows = {}
    for w in args.weights:
        t = time.perf_counter()
        surfaces = featurize_again(world, ws, vids, w, CHANNELS[args.channels]) if w > 0 else None
        rows[w] = pair_accuracy(world, surfaces, vids)
        print(
            f"weight {w:g} ({args.channels}): mean {np.mean(list(rows[w].values())):.1f}  ({time.perf_counter() - t:.0f} s)"
        )
    world.save()
    cats = sorted(next(iter(rows.values())))
    print(f"{'category':18s}" + "".join(f"  w={w:<5g}" for w in rows))
    for c in cats:
        print(f"{c:18s}" + "".join(f"  {rows[w][c]:7.1f}" for w in rows))


if __name__ == "__main__":
    main()
