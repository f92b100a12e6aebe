"""The other frames of a video registered to its SfM model (issue 31, deliverable 3): how many get a camera,
how right those cameras are, and what it costs.

Each video is reconstructed with the colmap backend on a sample of its frames (`--sample`), and the
other frames are registered to that model (`--register-every`: `ColmapConfig.register_every`, 1 = all). The dataset's cameras
are the truth: the reconstruction's world is mapped onto the dataset's by the similarity of the mapped
frames' camera centres (Umeyama), and every camera, mapped or registered, is compared with its frame's
true camera (rotation error in degrees; centre error as a share of the orbit's mean radius). Printed per
world: frames mapped and registered, the share of the other frames that got a camera, the errors of the
two kinds of camera side by side, and the seconds of SfM on the sample against those of the
registration, per frame.

    .venv/bin/python benchmarks/bench_register_frames.py --out /tmp/e9d/register              # both worlds
    .venv/bin/python benchmarks/bench_register_frames.py --out /tmp/e9d/register --worlds synthetic --videos 2
    .venv/bin/python benchmarks/bench_register_frames.py --out /tmp/e9d/register --loop   # the loop and export

With `--loop`: a synthetic world of 3 categories x 3 videos goes through the whole simulated loop (one
iteration, one reference per category) with the colmap backend, once without registration and once with
it, and both workspaces are exported: the frames with a pose per accepted video, the exported samples,
and the loop's symmetry-aware Acc@30 over every frame with a pose.

Worlds: "synthetic" (every9d's procedural world, `--frames` per video, one video per category of
`--categories`), "heldout-dev" (the real-mesh renders of ../shared/heldout-dev, 24 frames a video, of
which SfM maps `--heldout-sample`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from every9d.data.loaders import list_sequences, load_sequence
from every9d.geometry import umeyama
from every9d.geometry.rotations import geodesic_angle
from every9d.reconstruction import ColmapConfig, ReconstructionConfig, ReconstructionFailed, reconstruct

CATEGORIES = ("mug", "bowl", "book", "laptop computer", "shoe", "bottle")


def camera_errors(seq, rec) -> tuple[np.ndarray, np.ndarray, float]:
    """(rotation errors (deg) of the mapped cameras, of the registered ones, their centre errors as rows
    [mapped..., registered...] / radius) after the mapped cameras' similarity to the truth."""
    pos = {int(f): i for i, f in enumerate(seq.frame_numbers)}
    truth_c = np.stack([seq.cameras[pos[int(f)]].center for f in rec.frame_numbers])
    R, t, s = umeyama(np.stack([c.center for c in rec.cameras]), truth_c)
    radius = float(np.linalg.norm(truth_c - truth_c.mean(0), axis=1).mean())

    def errs(frames, cams):
        rot, cen = [], []
        for f, c in zip(frames, cams):
            g = seq.cameras[pos[int(f)]]
            rot.append(np.degrees(geodesic_angle(c.R @ R.T, g.R)))
            cen.append(np.linalg.norm(s * R @ c.center + t - g.center) / radius)
        return np.array(rot), np.array(cen)

    return errs(rec.frame_numbers, rec.cameras), errs(rec.extra_frame_numbers, rec.extra_cameras), radius


def world(name: str, out: Path, args) -> tuple[Path, str, list[str]]:
    if name == "synthetic":
        from every9d.data.synthetic import SynthConfig, generate_world

        root = out / "synthetic"
        if not (root / "world.json").exists():
            cats = CATEGORIES[: args.categories]
            generate_world(
                root, SynthConfig(categories=cats, videos_per_category=1, frames=args.frames, n_bad=0, progress=True)
            )
        return root, "synth", list_sequences(root, "synth")[: args.videos]
    root = args.heldout_dev / "co3d"
    ids = list_sequences(root, "co3d")
    by_cat: dict[str, list[str]] = {}
    for v in ids:
        by_cat.setdefault(v.split("/")[0], []).append(v)
    per = max(1, args.videos // max(1, len(by_cat)))
    return root, "co3d", [v for c in sorted(by_cat) for v in by_cat[c][:per]][: args.videos]


def run_world(name: str, args) -> dict:
    root, fmt, ids = world(name, args.out, args)
    rows, failed = [], []
    for vid in tqdm(ids, desc=f"{name}: colmap + registration", unit="video"):
        seq = load_sequence(root, fmt, vid)
        cfg = ReconstructionConfig(
            backend="colmap",
            sample_frames=args.sample,
            colmap=ColmapConfig(num_threads=args.threads, register_every=args.register_every),
        )
        try:
            rec = reconstruct(seq, cfg)
        except ReconstructionFailed as exc:
            failed.append(f"{vid}: {exc}")
            continue
        (mr, mc), (xr, xc), _ = camera_errors(seq, rec)
        other = rec.stats["other_frames"]
        rows.append(
            {
                "video": vid,
                "frames": len(seq),
                "sampled": rec.stats["sampled_frames"],
                "mapped": len(rec.frame_numbers),
                "tried": other["tried"],
                "registered": other["registered"],
                "mapped_rot": mr.tolist(),
                "mapped_centre": mc.tolist(),
                "registered_rot": xr.tolist(),
                "registered_centre": xc.tolist(),
                "seconds_backend": rec.stats["seconds"]["backend"],
                "seconds_registration": other["seconds"],
            }
        )
    return {"world": name, "rows": rows, "failed": failed}


def summary(res: dict) -> str:
    rows = res["rows"]
    if not rows:
        return f"{res['world']}: no video reconstructed ({len(res['failed'])} failed)"
    tried = sum(r["tried"] for r in rows)
    reg = sum(r["registered"] for r in rows)
    mr = np.concatenate([r["mapped_rot"] for r in rows])
    mc = np.concatenate([r["mapped_centre"] for r in rows])
    xr = np.concatenate([r["registered_rot"] for r in rows]) if reg else np.zeros(0)
    xc = np.concatenate([r["registered_centre"] for r in rows]) if reg else np.zeros(0)
    wrong = int(((xr > 5.0) | (xc > 0.05)).sum()) if reg else 0
    sfm = sum(r["seconds_backend"] - r["seconds_registration"] for r in rows)
    regs = sum(r["seconds_registration"] for r in rows)
    mapped = sum(r["mapped"] for r in rows)
    frames = sum(r["frames"] for r in rows)

    def q(a):
        return "-" if len(a) == 0 else f"{np.median(a):.3f} / {np.percentile(a, 95):.3f} / {a.max():.3f}"

    lines = [
        f"\n{res['world']}: {len(rows)} videos ({len(res['failed'])} failed), {frames} frames; "
        f"{mapped} mapped in the sample, {reg} of {tried} others registered ({reg / max(1, tried):.1%}); "
        f"frames with a camera {(mapped + reg) / frames:.1%}",
        "| cameras | n | rotation error deg (median / p95 / max) | centre error / radius (median / p95 / max) |",
        "|---|---|---|---|",
        f"| mapped (SfM on the sample) | {len(mr)} | {q(mr)} | {q(mc)} |",
        f"| registered afterwards | {len(xr)} | {q(xr)} | {q(xc)} |",
        f"wrong registered cameras (> 5 deg or > 5 % of the radius): {wrong}",
        f"seconds: SfM on the sample {sfm / max(1, mapped):.3f} per mapped frame ({sfm:.1f} s), "
        f"registration {regs / max(1, tried):.3f} per other frame ({regs:.1f} s)",
    ]
    lines += [f"failed: {f}" for f in res["failed"]]
    return "\n".join(lines)


def run_loop(args) -> None:
    """The simulated loop and the export with the colmap backend, registration off against on."""
    from every9d.data.synthetic import SynthConfig, generate_world
    from every9d.demo import accuracy_report
    from every9d.export.from_workspace import export_workspace
    from every9d.export.inputs import ExportOptions
    from every9d.pipeline.executors import make_executor
    from every9d.pipeline.iterate import run_simulated_loop
    from every9d.pipeline.poses import recon_cameras
    from every9d.pipeline.stages import init_workspace, run_reconstruct

    root = args.out / "loop_world"
    cats = ("mug", "bowl", "shoe")
    if not (root / "world.json").exists():
        generate_world(
            root, SynthConfig(categories=cats, videos_per_category=3, frames=args.frames, n_bad=0, progress=True)
        )
    ex = make_executor("local", 1)
    print(
        "\n| registration | videos reconstructed | frames with a pose per video | accepted | exported frames (train samples + test frames) | Acc@30 sym over those frames |"
    )
    print("|---|---|---|---|---|---|")
    for every in (0, args.register_every):
        config = {
            "reconstruction": {
                "backend": "colmap",
                "sample_frames": args.sample,
                "colmap": {"register_every": every, "num_threads": args.threads},
            }
        }
        ws, _, _ = init_workspace(args.out / f"loop_ws_{every}", root, "synth", config)
        run_reconstruct(ws, ex, progress=True)
        run_simulated_loop(ws, [len(cats)], ex, seed=0)
        done = [v.video_id for v in ws.videos() if ws.stage_rows("reconstruct")[v.video_id].status == "done"]
        posed = [len(recon_cameras(ws, v)[0]) for v in done]
        report, _ = accuracy_report(ws, done)
        out = export_workspace(
            ws,
            args.out / f"loop_export_{every}",
            ExportOptions(min_videos=2, test_videos=1, test_frames=3, shard_size=256, progress=False),
        )
        print(
            f"| register_every={every} | {len(done)} of {len(ws.videos())} | {np.mean(posed):.1f} of {args.frames} | "
            f"{out.n_videos} | {out.n_frames} ({out.n_train_samples} + {out.n_test_samples}) | {100 * report.overall['acc30_sym']:.1f}% |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("/tmp/e9d/register"))
    ap.add_argument("--worlds", nargs="+", default=["synthetic", "heldout-dev"], choices=["synthetic", "heldout-dev"])
    ap.add_argument("--heldout-dev", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "heldout-dev")
    ap.add_argument("--videos", type=int, default=6, help="videos per world")
    ap.add_argument("--categories", type=int, default=6, help="synthetic categories (one video each)")
    ap.add_argument("--frames", type=int, default=96, help="frames per synthetic video")
    ap.add_argument("--sample", type=int, default=32, help="frames SfM maps (ReconstructionConfig.sample_frames)")
    ap.add_argument("--heldout-sample", type=int, default=16, help="frames SfM maps on heldout-dev (of 24)")
    ap.add_argument("--register-every", type=int, default=1, help="ColmapConfig.register_every (1 = all)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--loop", action="store_true", help="the simulated loop and the export, registration off and on")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.loop:
        run_loop(args)
        return
    results = []
    for name in args.worlds:
        if name == "heldout-dev":  # 24 frames a video: SfM maps `--heldout-sample` of them
            results.append(run_world(name, argparse.Namespace(**{**vars(args), "sample": args.heldout_sample})))
        else:
            results.append(run_world(name, args))
        print(summary(results[-1]))
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    print(f"\nper-video rows: {args.out / 'results.json'}")


if __name__ == "__main__":
    main()
