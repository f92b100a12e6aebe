"""Cross-instance alignment: accuracy on the synthetic world against baselines, confidence
calibration, and speed / memory per pair.

    # accuracy (generates the world and its featured surfaces once, cached under --work)
    .venv/bin/python benchmarks/bench_alignment.py accuracy --work /tmp/e9d_align_bench
    # refit the logistic confidence model on synthetic pairs (prints the weights for AlignConfig)
    .venv/bin/python benchmarks/bench_alignment.py calibrate
    # speed and memory per pair at 500 vertices
    .venv/bin/python benchmarks/bench_alignment.py speed

Accuracy: every video of a category is aligned to the category's first video (the reference,
annotated with its ground truth), the reference's frame is propagated, and the rotation error is
the symmetry-aware error of `every9d.orientation.symmetry.group_for(category)`. Acc@30 per
category, then the mean over categories. Baselines, in the same run on the same surfaces:
  pca        uCO3D-style normalisation: up = the mean of the cameras' up vectors (-y of OpenCV),
             yaw = the principal axis of the object cloud projected onto the plane normal to up
             (sign: positive third moment), frame columns (a, up x a, up); ref_from_src rotation
             = F_ref F_src^T;
  geo-only   alpha = 0; app-only alpha = 1; no-cycle: all correspondence weights 1; no-refine:
             refine_steps = 0;
  open3d     a generic geometric registration that knows nothing of this method: Open3D's FPFH
             features + RANSAC on feature matches + point-to-point ICP, both estimating a scale
             (`open3d-cpu` on PyPI, the `baselines` extra; it needs the system library libusb-1.0).
             Each masked object cloud is centred and scaled to unit RMS radius, voxel-downsampled
             (`--o3d-voxel`, in RMS radii), normals from 30 neighbours within 2 voxels, FPFH within
             5 voxels; RANSAC: 3-point samples, 100000 iterations, 0.999 confidence, edge-length
             (0.9) and distance (1.5 voxels) checkers, no mutual filter (it left too few matches
             across instances); ICP within 1 voxel. The voxel sizes given are all run and each is
             reported (the best one tuned on these very pairs, which favours the baseline).

The confidence is refitted on the product's own pairs of demo worlds and real meshes by
`bench_real_pairs.py --json` (a demo output or a real-mesh set) and `bench_confidence_fit.py`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------------
# The synthetic world and its featured surfaces


def build_world(work: Path, videos_per_category: int, frames: int, size: int, seed: int):
    from every9d.data.synthetic import SynthConfig, generate_world

    world = work / "world"
    if not (world / "world.json").exists():
        t = time.perf_counter()
        generate_world(
            world,
            SynthConfig(
                videos_per_category=videos_per_category,
                frames=frames,
                size=size,
                seed=seed,
                n_bad=0,
                progress=False,
                workers=1,
            ),
        )
        print(f"world: generated in {time.perf_counter() - t:.0f} s", flush=True)
    return world


def surfaces(work: Path, world: Path):
    """{video_id: (category, FeaturedSurface, cameras, gt)}; each surface cached on disk."""
    from every9d.cache import cached
    from every9d.data.sequence import GroundTruth
    from every9d.data.synthetic.layout import list_sequences, load_sequence
    from every9d.features.config import FeatureConfig
    from every9d.features.featured_surface import FeaturedSurface
    from every9d.features.projection import project_features
    from every9d.pipeline.simulation import simulated_annotation
    from every9d.reconstruction.alpha_shape import SurfaceConfig, build_surface
    from every9d.reconstruction.config import ReconstructionConfig
    from every9d.reconstruction.run import reconstruct
    from every9d.reconstruction.types import ObjectReconstruction

    rc, sc, fc = ReconstructionConfig(), SurfaceConfig(), FeatureConfig()
    out = {}
    t0 = time.perf_counter()
    extractor = None
    for vid in list_sequences(world):
        seq = load_sequence(world, vid)
        vdir = work / "artifacts" / vid
        recon, _ = cached(
            vdir, "recon", rc, lambda: reconstruct(seq, rc), lambda r, p: r.save(p), ObjectReconstruction.load
        )

        def featurize():
            nonlocal extractor
            if extractor is None:
                from every9d.features.backends import get_extractor

                extractor = get_extractor(fc.backend, **fc.extractor_options())
            return project_features(seq, recon, build_surface(recon.object_points, sc), fc, extractor=extractor)

        surf, _ = cached(
            vdir, "surface", {"r": rc, "s": sc, "f": fc}, featurize, lambda s, p: s.save(p), FeaturedSurface.load
        )
        # the ground truth in the reconstruction's world (named world:<video>), as the simulated annotator gives it
        W, extent = simulated_annotation(seq, recon.frame_numbers, recon.cameras)
        out[vid] = (seq.category, surf, recon.cameras, GroundTruth(W, extent))
    print(f"surfaces: {len(out)} videos ready in {time.perf_counter() - t0:.0f} s", flush=True)
    return out


# ---------------------------------------------------------------------------------------------
# Baseline: gravity + PCA yaw


def pca_frame(points: np.ndarray, cameras) -> np.ndarray:
    """(3, 3) frame columns (a, up x a, up) of the uCO3D-style normalisation (see module doc)."""
    up = np.mean([-c.R[1] for c in cameras], axis=0)  # OpenCV +y is down: camera up = -row 1 of R
    up /= np.linalg.norm(up)
    P = points - points.mean(0)
    flat = P - np.outer(P @ up, up)
    w, E = np.linalg.eigh(flat.T @ flat)
    a = E[:, np.argmax(w)]
    a -= (a @ up) * up
    a /= np.linalg.norm(a)
    if np.mean((P @ a) ** 3) < 0:
        a = -a
    return np.stack([a, np.cross(up, a), up], axis=1)


# ---------------------------------------------------------------------------------------------
# Baseline: Open3D FPFH + RANSAC + ICP with scale


def o3d_rotation(src_points: np.ndarray, ref_points: np.ndarray, voxel: float, seed: int = 0) -> np.ndarray:
    """ref_from_src rotation by Open3D's FPFH + RANSAC + ICP, both with scale (see module doc)."""
    from every9d.errors import require

    o3d = require("open3d", "baselines", "the Open3D registration baseline")
    reg = o3d.pipelines.registration

    def prep(P):
        P = np.asarray(P, np.float64)
        c = P.mean(0)
        r = np.sqrt(((P - c) ** 2).sum(1).mean())
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector((P - c) / r)
        pc = pc.voxel_down_sample(voxel)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
        f = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        return pc, f

    o3d.utility.random.seed(seed)
    a, fa = prep(src_points)
    b, fb = prep(ref_points)
    est = reg.TransformationEstimationPointToPoint(with_scaling=True)
    r = reg.registration_ransac_based_on_feature_matching(
        a,
        b,
        fa,
        fb,
        False,
        1.5 * voxel,
        est,
        3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    T = np.asarray(reg.registration_icp(a, b, voxel, r.transformation, est).transformation)
    M = T[:3, :3]
    if not np.all(np.isfinite(M)) or abs(np.linalg.det(M)) < 1e-12:  # ICP lost every match: keep RANSAC's
        M = np.asarray(r.transformation)[:3, :3]
    from every9d.geometry import project_to_rotation

    return project_to_rotation(M / np.cbrt(np.linalg.det(M))) if np.linalg.det(M) > 0 else np.eye(3)


# ---------------------------------------------------------------------------------------------
# Accuracy


METHODS = {
    "every9d (default)": {},
    "paper's alpha (0.2)": {"appearance_weight": 0.2},
    "geometry only (alpha=0)": {"appearance_weight": 0.0},
    "appearance only (alpha=1)": {"appearance_weight": 1.0},
    "no cycle weights": {"use_cycle_weights": False},
    "no refinement": {"refine_steps": 0},
}


def accuracy(args):
    import torch

    torch.set_num_threads(args.threads)
    from every9d.alignment import AlignConfig, align_many, propagate
    from every9d.orientation.symmetry import group_for

    work = Path(args.work)
    world = build_world(work, args.videos, args.frames, args.size, args.seed)
    data = surfaces(work, world)
    cats: dict[str, list[str]] = {}
    for vid, (cat, *_rest) in data.items():
        cats.setdefault(cat, []).append(vid)
    errors = {m: {} for m in list(METHODS) + ["pca axes (gravity + PCA yaw)"]}
    confs, correct = [], []
    times = []
    for cat, vids in sorted(cats.items()):
        vids = sorted(vids)
        group = group_for(cat)
        for ref_id in vids if args.all_pairs else vids[:1]:
            src_ids = [v for v in vids if v != ref_id]
            _, ref, ref_cams, ref_gt = data[ref_id]
            for name, over in METHODS.items():
                cfg = replace(AlignConfig(), **over)
                res = align_many([data[s][1] for s in src_ids], ref, cfg)
                errs = errors[name].setdefault(cat, [])
                for sid, a in zip(src_ids, res):
                    _, src, cams, gt = data[sid]
                    if not a.ok:
                        errs.append(180.0)
                        continue
                    prop = propagate(src, cams, a, ref_gt.world_from_obj)
                    e = float(np.degrees(group.error(gt.world_from_obj.R, prop.world_from_obj.R)))
                    errs.append(e)
                    if name == "every9d (default)":
                        confs.append(a.confidence)
                        correct.append(e < 30)
                        times.append(a.timings["total"])
            F_ref = pca_frame(np.asarray(ref.object_points, float), ref_cams)
            errs = errors["pca axes (gravity + PCA yaw)"].setdefault(cat, [])
            for sid in src_ids:
                _, src, cams, gt = data[sid]
                R = F_ref @ pca_frame(np.asarray(src.object_points, float), cams).T  # ref_from_src rotation
                R_src = R.T @ ref_gt.world_from_obj.R
                errs.append(float(np.degrees(group.error(gt.world_from_obj.R, R_src))))
            for voxel in args.o3d_voxel:
                errs = errors.setdefault(f"open3d FPFH+RANSAC+ICP (voxel {voxel:g})", {}).setdefault(cat, [])
                for sid in src_ids:
                    _, src, cams, gt = data[sid]
                    R = o3d_rotation(np.asarray(src.object_points, float), np.asarray(ref.object_points, float), voxel)
                    errs.append(float(np.degrees(group.error(gt.world_from_obj.R, R.T @ ref_gt.world_from_obj.R))))
        print(
            f"{cat:16s} {group.name:14s} default errs {np.round(errors['every9d (default)'][cat], 1).tolist()}",
            flush=True,
        )

    cat_names = sorted(cats)
    print("\n| method | mean Acc@30 over categories | median error (deg) |")
    print("|---|---|---|")
    summary = {}
    for name, per in errors.items():
        acc = [np.mean(np.asarray(per[c]) < 30) for c in cat_names]
        med = float(np.median(np.concatenate([per[c] for c in cat_names])))
        summary[name] = (float(np.mean(acc)), med)
        print(f"| {name} | {100 * np.mean(acc):.1f}% | {med:.1f} |")
    print("\nper category Acc@30 (%):")
    short = list(errors)
    print("| category | symmetry | n | " + " | ".join(short) + " |")
    print("|---|---|---|" + "---|" * len(short))
    for c in cat_names:
        row = [f"{100 * np.mean(np.asarray(errors[m][c]) < 30):.0f}" for m in short]
        print(f"| {c} | {group_for(c).name} | {len(errors[short[0]][c])} | " + " | ".join(row) + " |")
    confs, correct = np.asarray(confs), np.asarray(correct)
    if correct.any() and (~correct).any():
        auc = np.mean([(ci > cj) + 0.5 * (ci == cj) for ci in confs[correct] for cj in confs[~correct]])
        print(
            f"\nconfidence: mean {confs[correct].mean():.3f} when right (n={correct.sum()}), "
            f"{confs[~correct].mean():.3f} when wrong (n={(~correct).sum()}), AUROC {auc:.3f}"
        )
    else:
        print(
            f"\nconfidence: mean {confs.mean():.3f}; all {len(confs)} default alignments {'right' if correct.all() else 'wrong'}"
        )
    print(f"default: median {np.median(times):.3f} s per pair over {len(times)} pairs ({args.threads} torch threads)")
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "errors": errors}, indent=1))


# ---------------------------------------------------------------------------------------------
# Confidence calibration on synthetic featured surfaces


def calibration_pairs(n_per_setting: int, seed: int = 0):
    """(src, ref, gt) triples over a range of difficulties, so that some alignments fail."""
    from every9d.alignment.synthetic_surfaces import FAMILIES, make_instance, true_ref_from_src

    rng = np.random.default_rng(seed)
    settings = [
        dict(),  # easy
        dict(view_noise=1.0, drop_side=(2, -1, 0.2)),
        dict(view_noise=2.0, unobserved_fraction=0.4),
        dict(view_noise=4.0, unobserved_fraction=0.5),  # features nearly pure noise
        dict(feature_seed=7),  # appearance unrelated to the reference's
        dict(feature_seed=7, drop_side=(1, 1, 0.3)),
        dict(drop_side=(2, -1, 0.35), view_noise=1.0),
        dict(proportion_jitter=0.35, view_noise=1.5),
        "other family",  # a source of another family (a mis-clustered video)
    ]
    out = []
    for k, over in enumerate(settings):
        for i in range(n_per_setting):
            fam = FAMILIES[int(rng.integers(len(FAMILIES)))]
            ref = make_instance(fam, rng.integers(2**31))
            if over == "other family":
                other = [f for f in FAMILIES if f != fam][int(rng.integers(len(FAMILIES) - 1))]
                src = make_instance(other, rng.integers(2**31), view_noise=1.0)
            else:
                src = make_instance(fam, rng.integers(2**31), **over)
            out.append((src, ref, true_ref_from_src(src, ref), k))
    return out


def calibrate(args):
    import torch

    torch.set_num_threads(args.threads)
    from every9d.alignment import AlignConfig, align
    from every9d.alignment.confidence import CONFIDENCE_FEATURES, confidence_from_features, fit_logistic
    from every9d.geometry import geodesic_angle

    cfg = AlignConfig()
    X, y, groups = [], [], []
    for src, ref, gt, k in calibration_pairs(args.pairs, args.seed):
        a = align(src.surface, ref.surface, cfg)
        if not a.ok:
            continue
        X.append(a.confidence_features())
        y.append(np.degrees(geodesic_angle(a.ref_from_src.R, gt.R)) < 30)
        groups.append(k)
    X, y = np.asarray(X), np.asarray(y)
    w = fit_logistic(X, y, l2=args.l2)
    p = confidence_from_features(X, w)
    auc = (
        np.mean([(pi > pj) + 0.5 * (pi == pj) for pi in p[y] for pj in p[~y]])
        if y.any() and (~y).any()
        else float("nan")
    )
    print(f"pairs {len(y)}, right {int(y.sum())}, wrong {int((~y).sum())}; in-sample AUROC {auc:.3f}")
    for k in sorted(set(groups)):
        m = np.asarray(groups) == k
        print(f"  setting {k}: right {int(y[m].sum())}/{int(m.sum())}, mean confidence {p[m].mean():.3f}")
    print("feature means (right / wrong):")
    for j, name in enumerate(CONFIDENCE_FEATURES):
        print(f"  {name:16s} {X[y, j].mean():.4f} / {X[~y, j].mean() if (~y).any() else float('nan'):.4f}")
    print("confidence_weights = (" + ", ".join(f"{v:.3f}" for v in w) + ")")


# ---------------------------------------------------------------------------------------------
# Confidence recalibration on the demo's own pairs


def auroc(p: np.ndarray, y: np.ndarray) -> float:
    """P(score of a right pair > score of a wrong one), ties half."""
    pos, neg = p[y], p[~y]
    if not len(pos) or not len(neg):
        return float("nan")
    d = pos[:, None] - neg[None, :]
    return float(((d > 0) + 0.5 * (d == 0)).mean())


# ---------------------------------------------------------------------------------------------
# Speed and memory


def _one_pair_memory(threads: int, pair_dir: Path, pca_dim: int) -> dict:
    """Fresh process: peak RSS growth of one alignment over the warmed-up baseline (surfaces
    loaded from disk, so their construction does not set the high-water mark)."""
    code = f"""
import json, torch
torch.set_num_threads({threads})
from every9d.alignment import AlignConfig, align
from every9d.features.featured_surface import FeaturedSurface
d = '{pair_dir}'
ref, src = FeaturedSurface.load(d + '/ref.npz'), FeaturedSurface.load(d + '/src.npz')
small_r, small_s = FeaturedSurface.load(d + '/small_ref.npz'), FeaturedSurface.load(d + '/small_src.npz')
import os
cfg = AlignConfig(pca_dim={pca_dim})
page = os.sysconf("SC_PAGE_SIZE") / 2**20
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * page
imported = rss()  # torch + every9d imported, surfaces loaded
align(small_s, small_r, cfg)  # warm up: torch's lazily loaded kernels and thread pools
warm = rss()
for _ in range(3):
    a = align(src, ref, cfg)
# VmHWM: this process image's own high-water mark (ru_maxrss would carry the forking parent's over exec)
peak = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")][0] / 1024
print(json.dumps({{"imported_mb": imported, "warm_mb": warm, "peak_mb": peak, "ok": a.ok}}))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def speed(args):
    import torch

    from every9d.alignment import AlignConfig, align, align_many
    from every9d.alignment.synthetic_surfaces import make_instance

    D = args.feature_dim
    ref = make_instance("chair", 1, feature_dim=D, n_views=16)
    srcs = [
        make_instance("chair", 10 + i, feature_dim=D, n_views=16, drop_side=(2, -1, 0.1)) for i in range(args.pairs)
    ]
    print(
        f"surfaces: ref {ref.surface.n_vertices} vertices, sources {[s.surface.n_vertices for s in srcs][:3]}..., "
        f"{D}-dim features, 16 views per vertex"
    )
    rows = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for label, cfg in [
            ("default (max_views 8, pca_dim 32)", AlignConfig()),
            (
                "UOP3D-like (all 16 views, no PCA, 20 steps, 1 restart)",
                AlignConfig(max_views=16, pca_dim=0, refine_steps=20, top_k=1),
            ),
        ]:
            align(srcs[0].surface, ref.surface, cfg)  # warm-up
            res = align_many([s.surface for s in srcs], ref.surface, cfg)
            t = np.array([a.timings["total"] for a in res])
            steps = {k: np.median([a.timings[k] for a in res]) for k in ("features", "ransac", "refine")}
            rows.append((threads, label, float(np.median(t)), steps))
            print(
                f"threads {threads} | {label}: median {np.median(t):.3f} s/pair ({3600 / np.median(t):.0f} pairs/h), "
                + ", ".join(f"{k} {v:.3f}" for k, v in steps.items()),
                flush=True,
            )
    import tempfile

    pair_dir = Path(tempfile.mkdtemp(prefix="e9d_align_mem"))
    ref.surface.save(pair_dir / "ref.npz")
    srcs[0].surface.save(pair_dir / "src.npz")
    make_instance("lshape", 3, n_vertices=40, feature_dim=D).surface.save(pair_dir / "small_ref.npz")
    make_instance("lshape", 4, n_vertices=40, feature_dim=D).surface.save(pair_dir / "small_src.npz")
    for threads in (1, 2):
        m = _one_pair_memory(threads, pair_dir, 32)
        print(
            f"memory, {threads} thread(s): RSS after imports {m['imported_mb']:.0f} MB, after a 40-vertex warm-up pair "
            f"{m['warm_mb']:.0f} MB, peak over three 500-vertex pairs {m['peak_mb']:.0f} MB: "
            f"per-pair working memory {m['peak_mb'] - m['warm_mb']:.0f} MB"
        )


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("accuracy")
    a.add_argument("--work", default="/tmp/e9d_align_bench")
    a.add_argument("--videos", type=int, default=4, help="videos per category")
    a.add_argument("--frames", type=int, default=24)
    a.add_argument("--size", type=int, default=160)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--threads", type=int, default=1)
    a.add_argument("--json", default="")
    a.add_argument("--all-pairs", action="store_true", help="every video of a category is the reference in turn")
    a.add_argument(
        "--o3d-voxel",
        type=float,
        nargs="*",
        default=[0.05, 0.1, 0.2],
        help="voxel sizes (RMS radii) of the Open3D baseline; none to skip it",
    )
    c = sub.add_parser("calibrate")
    c.add_argument("--pairs", type=int, default=12, help="pairs per difficulty setting")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--l2", type=float, default=1e-2)
    c.add_argument("--threads", type=int, default=1)
    s = sub.add_parser("speed")
    s.add_argument("--pairs", type=int, default=8)
    s.add_argument("--feature-dim", type=int, default=112, help="feature dimension of the synthetic surfaces")
    args = ap.parse_args()
    {"accuracy": accuracy, "calibrate": calibrate, "speed": speed}[args.cmd](args)


if __name__ == "__main__":
    main()
