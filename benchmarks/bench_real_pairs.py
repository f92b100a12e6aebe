"""Within-category alignment on real meshes, by pose mix, with Open3D beside it (issue 29's benchmark).

A real-mesh set in the CO3Dv2 layout with its ground truth outside the data (`../shared/heldout-dev`:
`co3d/` and `gt/sequences.json`, whose `upright` says whether each object stands on its base) goes
through the product as a user runs it: `init_workspace` with the default config (or `--config`), then
`run_reconstruct` (cameras, masked cloud, surface, features). Then every ordered pair (src, ref) of two
videos of one category is aligned with the product's `PairCache` (the align stage's pairs, cached in
the workspace's artifacts; a `--set`/`--config` run gets its own workspace sharing the default run's
artifact folder) and the reference's true pose is propagated through it; the pair is right when
the symmetry-aware rotation error of the source's propagated pose is at most 30 degrees.

`--diagnose` scores, for each wrong pair, the truth's rotation with the same objective
(`alignment.place_rotations`, refined from it): where it scores worse than the chosen placement the
objective prefers the wrong pose; where better, the search missed it.

Reported, per pose mix (both upright / one upright, one lying / both lying) and in all:
- Acc@30 of every9d and of Open3D's FPFH + RANSAC + scaled ICP (`bench_alignment.o3d_rotation`, the
  `baselines` extra) at each `--o3d-voxel`, on the same reconstructed clouds, in the same run;
- the AUROC of the alignment confidence for "the pair is right", and the mean confidence of right and
  wrong pairs (a confidence that measures "same pose" has a high mean on both-upright pairs whether or
  not they are right).
A check first composes the loader's cameras with the ground truth and compares the result with
`gt/frames.jsonl` (the printed discrepancy must be ~0, or the ground truth is in another world).

    .venv/bin/python benchmarks/bench_real_pairs.py ../shared/heldout-dev --work /tmp/e9d/real_dev \\
        [--o3d-voxel 0.05 0.1] [--set alignment.n_hypotheses=500] [--json OUT.json]

ROOT may also be a demo output (`every9d demo --out OUT`) or a workspace (`heldout.py run`'s, its ground truth at
<data>/../gt/annotations.jsonl): its world, its workspace's config (under `--set`), its
per-video artifacts shared, the ground truth the synthetic world carries, its bad videos left out; the pose
mix is then unknown. `--refs-per-video N` aligns each video against N seeded references of its category
instead of every ordered pair. `--json` keeps each pair's confidence features (for refitting the confidence).

    .venv/bin/python benchmarks/bench_real_pairs.py demo_out --work /tmp/e9d/pairs_demo0 --o3d-voxel --refs-per-video 2
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

MIXES = ("both upright", "one lying", "both lying")


def pose_mix(upright_a: bool, upright_b: bool) -> str:
    return MIXES[2 - int(upright_a) - int(upright_b)]


def auroc(score: np.ndarray, right: np.ndarray) -> float | None:
    """P(score of a right pair > score of a wrong one), ties half; None without both kinds."""
    score, right = np.asarray(score, float), np.asarray(right, bool)
    pos, neg = score[right], score[~right]
    if len(pos) == 0 or len(neg) == 0:
        return None
    greater = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(greater / (len(pos) * len(neg)))


def check_truth_world(ws, truth, frames_jsonl: Path) -> float:
    """Max rotation discrepancy (degrees) between the loader's cameras composed with `truth` and the
    per-frame ground truth of `frames_jsonl` (cam_from_obj)."""
    from every9d.data.loaders import load_sequence
    from every9d.pipeline.config import PipelineConfig

    per_frame = {}
    for line in frames_jsonl.read_text().splitlines():
        if line.strip():
            d = json.loads(line)
            per_frame[d["image_id"]] = np.asarray(d["R"], float)
    worst = 0.0
    opts = PipelineConfig.from_dict(ws.config).data
    for vid in sorted(truth)[:6]:
        seq = load_sequence(ws.data_root, ws.format, vid, opts)
        R_obj = truth[vid].world_from_obj.R
        for i, f in enumerate(seq.frame_numbers[:4]):
            R = seq.cameras[i].R @ R_obj
            R_gt = per_frame.get(f"{vid}/{int(f)}")
            if R_gt is not None:
                c = np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1, 1)
                worst = max(worst, float(np.degrees(np.arccos(c))))
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "root",
        type=Path,
        help="the set: ROOT/co3d (CO3Dv2 layout) and ROOT/gt/sequences.json, or a demo output (ROOT/ws: its world, "
        "its config under --set, its ground truth; pose mix unknown)",
    )
    ap.add_argument("--work", type=Path, required=True, help="workspace folder (kept: reruns reuse it)")
    ap.add_argument("--config", type=Path, default=None, help="a pipeline config JSON for the workspace")
    ap.add_argument("--set", dest="settings", action="append", default=[], help="SECTION.FIELD=VALUE")
    ap.add_argument("--o3d-voxel", type=float, nargs="*", default=[0.05, 0.1], help="Open3D voxel sizes (RMS radii)")
    ap.add_argument("--o3d-seeds", type=int, default=1, help="Open3D RANSAC seeds per pair (mean reported)")
    ap.add_argument("--json", type=Path, default=None, help="write the figures and every pair here")
    ap.add_argument(
        "--refs-per-video",
        type=int,
        default=0,
        help="align each video against this many seeded references of its category (0: every ordered pair)",
    )
    ap.add_argument(
        "--diagnose",
        action="store_true",
        help="for each wrong pair, score the truth's rotation with the same objective (alignment.place_rotations)",
    )
    ap.add_argument(
        "--second-opinion",
        action="store_true",
        help="for each pair, the TOP-reversed placement the verification page offers (alignment.top_reversed): "
        "how many wrong pairs it makes right",
    )
    args = ap.parse_args()

    import torch

    torch.set_num_threads(2)
    from scipy.spatial.transform import Rotation

    from every9d.alignment.align import channel_view, place_rotations, second_placement
    from every9d.alignment.confidence import CONFIDENCE_FEATURES
    from every9d.cache import config_key
    from every9d.data.loaders import load_sequence
    from every9d.features.featured_surface import FeaturedSurface
    from every9d.geometry.camera import world_up
    from every9d.pipeline.artifacts import VideoArtifacts
    from every9d.pipeline.config import PipelineConfig, load_config_file, parse_overrides
    from every9d.pipeline.poses import recon_cameras
    from every9d.pipeline.simulation import load_truth_file, simulated_annotation, symmetry_group
    from every9d.pipeline.stages import init_workspace, run_reconstruct
    from every9d.pipeline.tasks import PairCache, pose_confidence_of
    from every9d.pipeline.workspace import Workspace

    t0 = time.perf_counter()
    ws_dir = args.root / "ws" if (args.root / "ws").is_dir() else args.root
    demo = not (args.root / "co3d").is_dir() and (ws_dir / "workspace.sqlite").is_file()
    base = load_config_file(args.config) if args.config else None
    if demo:  # a demo output or a workspace: its world and config, its per-video artifacts shared
        ws0 = Workspace.open(ws_dir)
        data_root, fmt, shared = Path(ws0.data_root), ws0.format, ws0.artifact_root
        overrides = parse_overrides(args.settings, base or ws0.config)
        name = f"ws-{config_key(overrides)}"
    else:
        data_root, fmt = args.root / "co3d", "co3d"
        overrides = parse_overrides(args.settings, base)
        if overrides:  # a workspace per setting, sharing the default one's artifact folder (keyed by config)
            name, shared = f"ws-{config_key(overrides)}", args.work / "ws" / "videos"
        else:
            name, shared = "ws", None
    ws, added, failures = init_workspace(args.work / name, data_root, fmt, overrides or None, shared)
    rep = run_reconstruct(ws, progress=True)
    print(f"reconstruct: {rep.done} done, {rep.failed} failed ({time.perf_counter() - t0:.0f} s)", flush=True)
    pc = PipelineConfig.from_dict(ws.config)
    done = set(ws.done_videos("reconstruct"))
    if demo:  # the world's own ground truth (or the held-out world's, beside its data); bad videos left out
        truth, meta = {}, {}
        beside = Path(ws.data_root).parent / "gt" / "annotations.jsonl"
        outside = load_truth_file(beside) if beside.is_file() else {}
        for v in sorted(done):
            seq = load_sequence(ws.data_root, ws.format, v, pc.data)
            gt = seq.gt if seq.gt is not None else outside.get(v)
            if gt is not None and not seq.meta.get("bad"):
                truth[v] = gt
                meta[v] = {"category": seq.category, "upright": None}
    else:
        truth = load_truth_file(args.root / "gt" / "sequences.json")
        meta = json.loads((args.root / "gt" / "sequences.json").read_text())
        frames_jsonl = args.root / "gt" / "frames.jsonl"
        if frames_jsonl.is_file():
            print(f"ground truth vs frames.jsonl: max discrepancy {check_truth_world(ws, truth, frames_jsonl):.3f} deg")

    vids = sorted(v for v in truth if v in done)
    surfaces, gt_pose, ups = {}, {}, {}
    for v in vids:
        art = VideoArtifacts.from_dict(ws.artifacts("reconstruct", v), v)
        surfaces[v] = str(ws.video_dir(v) / art.surface)
        seq = load_sequence(ws.data_root, ws.format, v, pc.data)
        seq.gt = truth[v]
        frames, cams = recon_cameras(ws, v)
        gt_pose[v] = simulated_annotation(seq, frames, cams)[0]  # world:<v>_from_obj
        ups[v] = world_up(cams)  # which way is up for the person filming
    cache = PairCache(surfaces, pc.alignment)
    by_cat: dict[str, list[str]] = {}
    for v in vids:
        by_cat.setdefault(meta[v]["category"], []).append(v)
    sampled = set()
    rng = np.random.default_rng(0)
    for members in by_cat.values():
        for v in members:
            others = [r for r in members if r != v]
            sampled.update((v, r) for r in rng.choice(others, min(args.refs_per_video, len(others)), replace=False))
    pairs = []
    for cat, members in sorted(by_cat.items()):
        group = symmetry_group(cat)
        loaded = {v: FeaturedSurface.load(surfaces[v]) for v in members}
        for ref in members:
            srcs = [v for v in members if v != ref]
            if args.refs_per_video:  # a seeded sample: each source against that many references
                srcs = [v for v in srcs if (v, ref) in sampled]
            for src, a in zip(srcs, cache([loaded[s] for s in srcs], loaded[ref])):
                diag = None
                err, axis, second, second_gap, second_kind, other_err = 180.0, None, None, None, None, None
                pose_conf = None
                if a.ok:
                    pred = a.ref_from_src.inverse() @ gt_pose[ref]  # world:<src>_from_obj, propagated
                    err = float(np.degrees(group.error(gt_pose[src].R, pred.R)))
                    resid = gt_pose[src].R.T @ pred.R  # obj_from_obj: the error in the object's own axes
                    axis = Rotation.from_matrix(resid).as_rotvec()
                    axis = (axis / max(np.linalg.norm(axis), 1e-9)).round(2).tolist()
                    if a.alternative is not None:  # the other channel set's placement (pooled_choice)
                        other_pred = a.alternative.inverse() @ gt_pose[ref]
                        other_err = float(np.degrees(group.error(gt_pose[src].R, other_pred.R)))
                    if args.second_opinion:  # what the verification page offers (the product's rule)
                        # the TOP reversal and the confidence of the pose (the align stage's own function)
                        reversal, pose_conf = pose_confidence_of(
                            loaded[src], loaded[ref], a, gt_pose[ref], pc.alignment
                        )
                        alt = second_placement(
                            loaded[src], loaded[ref], a, gt_pose[ref].R, pc.alignment, group, reversal=reversal
                        )
                        alt_pred = alt.ref_from_src.inverse() @ gt_pose[ref]
                        second = float(np.degrees(group.error(gt_pose[src].R, alt_pred.R)))
                        second_kind = alt.kind
                        second_gap = None if np.isnan(alt.total) else float(alt.total - a.total)
                    if args.diagnose and err > 30:
                        R_true = gt_pose[ref].R @ gt_pose[src].R.T  # ref_from_src rotation of the truth
                        view_s, view_r = channel_view(loaded[src], a.channels), channel_view(loaded[ref], a.channels)
                        truth = place_rotations(view_s, view_r, [R_true], pc.alignment)[0]
                        diag = {"chosen_total": float(a.total), "truth_total": truth.total}
                pairs.append(
                    {
                        "category": cat,
                        "src": src,
                        "ref": ref,
                        "mix": pose_mix(meta[src]["upright"], meta[ref]["upright"])
                        if meta[src]["upright"] is not None and meta[ref]["upright"] is not None
                        else "unknown",
                        "err": err,
                        "error_axis": axis,  # LEFT/BACK/TOP components of the residual's axis
                        "confidence": float(a.confidence) if a.ok else 0.0,
                        # the confidence of the propagated pose (with --second-opinion), as the align stage gives it
                        "pose_confidence": pose_conf,
                        "o3d": {},
                        "diagnosis": diag,
                        "second_opinion_err": second,
                        "second_opinion_gap": second_gap,  # its objective minus the chosen one's
                        "second_opinion_kind": second_kind,
                        "channels": a.channels if a.ok else None,
                        "other_channels_err": other_err,
                        "features": dict(zip(CONFIDENCE_FEATURES, map(float, a.confidence_features())))
                        if a.ok
                        else None,
                        # the angle between the two filmers' up once the alignment carries one onto the other
                        "up_angle": float(
                            np.degrees(np.arccos(np.clip(ups[ref] @ (a.ref_from_src.R @ ups[src]), -1, 1)))
                        )
                        if a.ok
                        else None,
                    }
                )
        if args.o3d_voxel:
            from bench_alignment import o3d_rotation

            pts = {v: np.asarray(loaded[v].object_points, float) for v in members}
            for p in (q for q in pairs if q["category"] == cat):
                for voxel in args.o3d_voxel:
                    errs = []
                    for seed in range(args.o3d_seeds):
                        R = o3d_rotation(pts[p["src"]], pts[p["ref"]], voxel, seed)  # ref_from_src rotation
                        errs.append(float(np.degrees(group.error(gt_pose[p["src"]].R, R.T @ gt_pose[p["ref"]].R))))
                    p["o3d"][f"{voxel:g}"] = float(np.mean(np.asarray(errs) <= 30))
        print(f"{cat}: {sum(p['category'] == cat for p in pairs)} pairs ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"pair alignments: {cache.hits} read, {cache.computed} computed")

    def row(sel: list[dict]) -> dict:
        right = np.array([p["err"] <= 30 for p in sel])
        conf = np.array([p["confidence"] for p in sel])
        out = {
            "pairs": len(sel),
            "every9d": float(right.mean()) if sel else None,
            "auroc": auroc(conf, right),
            "conf_right": float(conf[right].mean()) if right.any() else None,
            "conf_wrong": float(conf[~right].mean()) if (~right).any() else None,
        }
        if args.second_opinion:  # the pose confidence (a failed alignment's: its 0)
            pose = np.array([p["confidence"] if p["pose_confidence"] is None else p["pose_confidence"] for p in sel])
            out["pose_auroc"] = auroc(pose, right)
        for voxel in args.o3d_voxel:
            out[f"open3d {voxel:g}"] = float(np.mean([p["o3d"][f"{voxel:g}"] for p in sel])) if sel else None
        return out

    table = {
        m: row([p for p in pairs if p["mix"] == m]) for m in (*MIXES, "unknown") if any(p["mix"] == m for p in pairs)
    }
    table["all"] = row(pairs)

    def pct(x):
        return "-" if x is None else f"{100 * x:.1f}"

    def num(x):
        return "-" if x is None else f"{x:.2f}"

    o3d_cols = [f"open3d {v:g}" for v in args.o3d_voxel]
    pose_col = args.second_opinion
    print(
        "\n| pose mix | pairs | every9d Acc@30 | "
        + "".join(f"{c} | " for c in o3d_cols)
        + "AUROC | conf right / wrong |"
        + (" AUROC, pose confidence |" if pose_col else "")
    )
    print("|---|---|---|" + "---|" * len(o3d_cols) + "---|---|" + ("---|" if pose_col else ""))
    for name, r in table.items():
        o3d = "".join(f"{pct(r[c])} | " for c in o3d_cols)
        print(
            f"| {name} | {r['pairs']} | {pct(r['every9d'])} | {o3d}{num(r['auroc'])} | "
            f"{num(r['conf_right'])} / {num(r['conf_wrong'])} |" + (f" {num(r['pose_auroc'])} |" if pose_col else "")
        )
    diagnosed = [p["diagnosis"] for p in pairs if p["diagnosis"]]
    if diagnosed:
        worse = sum(d["truth_total"] > d["chosen_total"] for d in diagnosed)
        print(
            f"wrong pairs whose truth, placed and refined, scores worse than the chosen placement: {worse} of "
            f"{len(diagnosed)} (the objective prefers the wrong pose; the rest are the search's misses)"
        )
    if args.second_opinion:
        print(
            "\nsecond opinion (TOP reversed, refined), by pose mix: wrong pairs it makes right, and right pairs whose second opinion is right too"
        )
        for m in (*MIXES, "all"):
            sel = [p for p in pairs if (m == "all" or p["mix"] == m) and p["second_opinion_err"] is not None]
            wrong = [p for p in sel if p["err"] > 30]
            rescued = sum(p["second_opinion_err"] <= 30 for p in wrong)
            also = sum(p["second_opinion_err"] <= 30 for p in sel if p["err"] <= 30)
            print(
                f"  {m}: {rescued} of {len(wrong)} wrong pairs right with it; {also} of {len(sel) - len(wrong)} right pairs "
                "have a right second opinion too (a symmetry)"
            )
    per_cat = {c: float(np.mean([p["err"] <= 30 for p in pairs if p["category"] == c])) for c in sorted(by_cat)}
    print("per category (every9d): " + ", ".join(f"{c} {100 * a:.0f}" for c, a in per_cat.items()))
    print(f"({time.perf_counter() - t0:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps({"table": table, "per_category": per_cat, "pairs": pairs}, indent=1))


if __name__ == "__main__":
    main()
