"""A held-out check in the CO3Dv2 layout, run through the CLI the way the real held-out set is.

`make` writes a world that nothing here was tuned on: its own seed, another image size and
frame count, and frames perturbed the way real captures are, into the CO3Dv2 layout, with its
ground truth in a separate folder (the dataset folder has none):

- per video: Gaussian blur (sigma 0-1.2 px), exposure gain 0.7-1.35 and gamma 0.8-1.25 with a
  5% per-frame flicker, JPEG quality 60-90;
- masks: dilated or eroded by up to 2 px per video, shifted by up to 2 px per frame, and a random
  hole in 10% of the frames (so the multi-view masking and the background fill see mask errors);
- depth is the renderer's (CO3Dv2 float16 PNGs, scale 1), masks as P(fg) * 255 PNGs.

    OUT/data/<category>/{frame,sequence}_annotations.jgz, <category>/<sequence>/{images,masks,depths}
    OUT/gt/gt.jsonl            evaluator ground truth of every frame
    OUT/gt/annotations.jsonl   {"video_id", "R", "t", "extent"} per video (its world = the data's)

`run` then does what the held-out check does, every step a CLI command:

    every9d init WS --data OUT/data --format co3d --config <the demo's pipeline config>
    every9d reconstruct WS; every9d cluster WS --k <categories> (or --grouping category)
    every9d references WS --json -> their ground truth -> every9d annotate WS --from-file
    every9d align WS; every9d queue WS --json -> accept every pose -> every9d verify --from-file
    every9d export WS --out EXP; every9d eval --gt OUT/gt/gt.jsonl --pred EXP/poses.jsonl

and prints Acc@30 (symmetry-aware, mean over categories) of the clustering and of grouping by
the true category. A third row runs two iterations at half the budget each (`cluster --budget
k/2`; the demo's simulated verifier, from OUT/gt, accepts poses within 30 deg and skips the rest;
`iterate --budget k - k/2`; then every pose of iteration 2 is accepted), so the later iteration's
CLI path (re-clustering, verified videos as references) runs on this world too.

    .venv/bin/python benchmarks/heldout.py make /tmp/e9d_heldout --seed 100 --size 144 --frames 20
    .venv/bin/python benchmarks/heldout.py run /tmp/e9d_heldout
"""

from __future__ import annotations

import argparse
import gzip
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def co3d_folder(category: str) -> str:
    from every9d.data.co3d import CO3D_TO_LVIS

    back = {v: k for k, v in CO3D_TO_LVIS.items()}
    return back.get(category, category.replace(" ", "_"))


PERTURBATIONS = ("blur", "exposure", "jpeg", "mask")


def perturb_params(rng: np.random.Generator, kinds=PERTURBATIONS) -> dict:
    """One video's perturbation; draws are made for every kind (so a subset changes nothing else)."""
    p = {
        "blur": float(rng.uniform(0.0, 1.2)),
        "gain": float(rng.uniform(0.7, 1.35)),
        "gamma": float(rng.uniform(0.8, 1.25)),
        "jpeg": int(rng.integers(60, 91)),
        "mask_grow": int(rng.integers(-2, 3)),
        "mask": "mask" in kinds,
    }
    if "blur" not in kinds:
        p["blur"] = 0.0
    if "exposure" not in kinds:
        p["gain"], p["gamma"] = 1.0, 1.0
    if "jpeg" not in kinds:
        p["jpeg"] = 92
    if "mask" not in kinds:
        p["mask_grow"] = 0
    return p


def perturb_image(img: np.ndarray, p: dict, rng: np.random.Generator) -> np.ndarray:
    from scipy.ndimage import gaussian_filter

    x = img.astype(np.float32) / 255.0
    if p["blur"] > 0.05:
        x = gaussian_filter(x, sigma=(p["blur"], p["blur"], 0))
    flicker = float(rng.uniform(0.95, 1.05))
    gain = p["gain"] * (flicker if p["gain"] != 1.0 else 1.0)
    x = np.clip(gain * np.power(np.clip(x, 0, 1), p["gamma"]), 0, 1)
    return (x * 255 + 0.5).astype(np.uint8)


def perturb_mask(mask: np.ndarray, p: dict, rng: np.random.Generator) -> np.ndarray:
    from scipy.ndimage import binary_dilation, binary_erosion, shift

    m = mask >= 0.5
    g = p["mask_grow"]
    if g > 0:
        m = binary_dilation(m, iterations=g)
    elif g < 0:
        m = binary_erosion(m, iterations=-g)
    dx, dy = rng.integers(-2, 3, size=2)
    hole = rng.uniform()
    if not p["mask"]:
        return m
    m = shift(m.astype(np.uint8), (int(dy), int(dx)), order=0, mode="constant") > 0
    if hole < 0.1 and m.any():
        ys, xs = np.nonzero(m)
        k = int(rng.integers(len(ys)))
        r = max(2, int(0.15 * np.sqrt(m.sum())))
        yy, xx = np.ogrid[: m.shape[0], : m.shape[1]]
        m &= (yy - ys[k]) ** 2 + (xx - xs[k]) ** 2 > r * r
    return m


def write_co3d(src: Path, data: Path, gt_dir: Path, rng: np.random.Generator, perturb) -> list[dict]:
    """The synthetic world at `src` in the CO3Dv2 layout under `data`, each video's frames perturbed
    (`perturb`: kinds of PERTURBATIONS), and its ground truth under `gt_dir` (gt.jsonl per frame,
    annotations.jsonl per video). Returns the per-video annotations (their "source" is the synthetic id)."""
    from PIL import Image

    from every9d.data.synthetic.layout import list_sequences, load_sequence
    from every9d.formats.pytorch3d import camera_to_pytorch3d

    frame_anns: dict[str, list] = {}
    seq_anns: dict[str, list] = {}
    gt_lines, ann_lines = [], []
    for vid in list_sequences(src):
        seq = load_sequence(src, vid)
        folder = co3d_folder(seq.category)
        name = f"synth_{vid.rsplit('_', 1)[1]}"
        rel = f"{folder}/{name}"
        for sub in ("images", "masks", "depths"):
            (data / rel / sub).mkdir(parents=True, exist_ok=True)
        p = perturb_params(rng, perturb)
        for i in range(len(seq)):
            fn = int(seq.frame_numbers[i]) + 1
            img = perturb_image(seq.image(i), p, rng)
            Image.fromarray(img).save(data / rel / "images" / f"frame{fn:06d}.jpg", quality=p["jpeg"])
            m = perturb_mask(seq.mask(i), p, rng)
            Image.fromarray((m * 255).astype(np.uint8)).save(data / rel / "masks" / f"frame{fn:06d}.png")
            d = np.nan_to_num(seq.depth(i)).astype(np.float16)
            Image.fromarray(d.view(np.uint16)).save(data / rel / "depths" / f"frame{fn:06d}.jpg.geometric.png")
            cam = seq.cameras[i]
            p3d = camera_to_pytorch3d(cam, "ndc_isotropic")
            H, W = img.shape[:2]
            frame_anns.setdefault(folder, []).append(
                {
                    "sequence_name": name,
                    "frame_number": fn,
                    "frame_timestamp": i / 10.0,
                    "image": {"path": f"{rel}/images/frame{fn:06d}.jpg", "size": [H, W]},
                    "depth": {
                        "path": f"{rel}/depths/frame{fn:06d}.jpg.geometric.png",
                        "scale_adjustment": 1.0,
                        "mask_path": None,
                    },
                    "mask": {"path": f"{rel}/masks/frame{fn:06d}.png", "mass": float(m.sum())},
                    "viewpoint": {
                        "R": p3d["R"].tolist(),
                        "T": p3d["T"].tolist(),
                        "focal_length": p3d["focal_length"].tolist(),
                        "principal_point": p3d["principal_point"].tolist(),
                        "intrinsics_format": "ndc_isotropic",
                    },
                    "meta": {},
                }
            )
            pose = seq.gt.pose_in(cam)
            gt_lines.append(
                json.dumps(
                    {
                        "image_id": f"{rel}/{fn}",
                        "category": seq.category,
                        "R": pose.R.tolist(),
                        "t": pose.t.tolist(),
                        "extent": pose.extent.tolist(),
                    }
                )
            )
        seq_anns.setdefault(folder, []).append(
            {
                "sequence_name": name,
                "category": folder,
                "video": {"path": f"{rel}/video.mp4", "length": len(seq) / 10.0},
                "point_cloud": None,
                "viewpoint_quality_score": 1.0,
            }
        )
        W_ = seq.gt.world_from_obj
        ann_lines.append(
            json.dumps(
                {
                    "video_id": rel,
                    "R": W_.R.tolist(),
                    "t": W_.t.tolist(),
                    "extent": np.asarray(seq.gt.extent).tolist(),
                    "category": seq.category,
                    "perturbation": p,
                    "source": vid,
                }
            )
        )
    for folder in frame_anns:
        with gzip.open(data / folder / "frame_annotations.jgz", "wb") as f:
            f.write(json.dumps(frame_anns[folder]).encode())
        with gzip.open(data / folder / "sequence_annotations.jgz", "wb") as f:
            f.write(json.dumps(seq_anns[folder]).encode())
    gt_dir.mkdir(parents=True, exist_ok=True)
    (gt_dir / "gt.jsonl").write_text("\n".join(gt_lines) + "\n")
    (gt_dir / "annotations.jsonl").write_text("\n".join(ann_lines) + "\n")
    return [json.loads(line) for line in ann_lines]


def make(args):
    from every9d.data.synthetic import CATEGORIES, SynthConfig, generate_world

    out = Path(args.out)
    data, gt_dir, src = out / "data", out / "gt", out / "source_world"
    for d in (data, gt_dir):
        if d.exists():
            shutil.rmtree(d)
    cats = [c for c in CATEGORIES if c in args.only] if args.only else CATEGORIES[: args.categories]
    if not (src / "world.json").exists():
        generate_world(
            src,
            SynthConfig(
                categories=cats,
                videos_per_category=args.videos,
                frames=args.frames,
                size=args.size,
                seed=args.seed,
                n_bad=0,
                workers=args.workers,
                progress=False,
                overwrite=True,
            ),
        )
    rng = np.random.default_rng([args.seed, 0x4E1D])
    anns = write_co3d(src, data, gt_dir, rng, args.perturb)
    if not args.keep_source:
        shutil.rmtree(src)
    print(
        f"held-out world: {len(anns)} videos of {len({a['category'] for a in anns})} categories in {data} "
        f"(ground truth in {gt_dir})"
    )


def every9d(*argv, capture: bool = False) -> str:
    cmd = [sys.executable, "-m", "every9d.cli.app", *map(str, argv)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    return r.stdout


def annotate_references(out: Path, ws: Path, name: str, gt: dict) -> None:
    """The references awaiting annotation get their ground truth (`annotate --from-file`, as a person's file)."""
    refs = json.loads(every9d("references", ws, "--json"))
    ann = out / "runs" / f"{name}-refs.jsonl"
    ann.write_text(
        "".join(json.dumps({k: gt[r["video_id"]][k] for k in ("video_id", "R", "t", "extent")}) + "\n" for r in refs)
    )
    every9d("annotate", ws, "--from-file", ann)


def verifier_decisions(ws_path: Path, queue: list[dict], gt_frames: dict, simulate: bool) -> list[dict]:
    """Decisions for the queue's ok alignments: accept all (`simulate` False: one-iteration rows, whose
    accuracy the evaluator measures), or what the demo's simulated verifier decides (accept within 30
    deg, symmetry-aware median over the video's frames, else skip), from the evaluator's per-frame ground
    truth, which stays outside the dataset."""
    from every9d.loop import simulated_verdict
    from every9d.pipeline.poses import frame_poses
    from every9d.pipeline.simulation import symmetry_group
    from every9d.pipeline.workspace import Workspace

    ws = Workspace.open(ws_path)
    it = ws.current_iteration()
    out = []
    for q in queue:
        if not q["ok"]:  # a failed alignment: skipped into the next iteration by the simulated verifier
            if simulate:
                out.append({"video_id": q["video_id"], "decision": "skip"})
            continue
        decision = "accept"
        if simulate:
            fp = frame_poses(ws, ws.pose(it, q["video_id"]))
            keys = [f"{q['video_id']}/{int(f)}" for f in fp.frame_numbers]
            R_gt = np.stack([np.asarray(gt_frames[k]["R"]) for k in keys])
            err = np.degrees(symmetry_group(gt_frames[keys[0]]["category"]).error(R_gt, fp.R))
            decision = simulated_verdict(None, float(np.median(err)))[0]
        out.append({"video_id": q["video_id"], "decision": decision})
    return out


def run_variant(
    out: Path, name: str, cluster_args: list[str], workers: int, config: Path, artifacts: Path, later: list[int] = ()
) -> dict:
    """One design row through the CLI; `later`: the budgets of further iterations (`iterate --budget`), each
    after the simulated verifier's decisions on the one before."""
    ws = out / "runs" / name
    if ws.exists():
        shutil.rmtree(ws)
    gt = {
        json.loads(l)["video_id"]: json.loads(l)
        for l in (out / "gt" / "annotations.jsonl").read_text().splitlines()
        if l
    }
    gt_frames = {
        json.loads(l)["image_id"]: json.loads(l) for l in (out / "gt" / "gt.jsonl").read_text().splitlines() if l
    }
    every9d("init", ws, "--data", out / "data", "--format", "co3d", "--config", config, "--artifacts", artifacts)
    every9d("reconstruct", ws, "--workers", workers)
    every9d("cluster", ws, *cluster_args)
    for i, budget in enumerate([None, *later]):
        if budget is not None:
            every9d("iterate", ws, "--budget", budget)
        annotate_references(out, ws, f"{name}-{i + 1}", gt)
        every9d("align", ws, "--workers", workers)
        queue = json.loads(every9d("queue", ws, "--json"))
        dec = out / "runs" / f"{name}-{i + 1}-decisions.jsonl"
        decisions = verifier_decisions(ws, queue, gt_frames, simulate=i < len(later))
        dec.write_text("".join(json.dumps(d) + "\n" for d in decisions))
        every9d("verify", ws, "--from-file", dec)
    every9d("export", ws, "--out", out / "runs" / f"{name}-export")
    # the poses cover the frames the reconstruction used (reconstruction.sample_frames): evaluate those,
    # as the demo does; a video without a pose counts wrong on all of them
    gt_used = out / "runs" / f"{name}-gt.jsonl"
    gt_used.write_text("".join(l + "\n" for l in reconstructed_gt(ws, out / "gt" / "gt.jsonl")))
    every9d(
        "eval",
        "--gt",
        gt_used,
        "--pred",
        out / "runs" / f"{name}-export" / "poses.jsonl",
        "--out",
        out / "runs" / f"{name}-eval.json",
    )
    return json.loads((out / "runs" / f"{name}-eval.json").read_text())


def reconstructed_gt(ws_path: Path, gt_path: Path) -> list[str]:
    """The ground-truth lines of the frames each video's reconstruction used."""
    from every9d.pipeline.poses import recon_cameras
    from every9d.pipeline.workspace import Workspace

    ws = Workspace.open(ws_path)
    used = set()
    for v in ws.done_videos("reconstruct"):
        used.update(f"{v}/{int(f)}" for f in recon_cameras(ws, v)[0])
    return [l for l in gt_path.read_text().splitlines() if l and json.loads(l)["image_id"] in used]


def run(args):
    from every9d.demo import DEMO_PIPELINE_CONFIG

    out = Path(args.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    config = out / "runs" / "pipeline_config.json"
    config.write_text(json.dumps(DEMO_PIPELINE_CONFIG, indent=1))
    k = len([d for d in (out / "data").iterdir() if d.is_dir()])
    artifacts = out / "runs" / "artifacts"
    half = max(1, k // 2)
    rows = {  # name -> (cluster arguments, budgets of later iterations)
        "gt_category_random": (["--grouping", "category", "--reference", "random"], []),
        "clustering_medoid": (["--k", str(k)], []),
        "clustering_medoid_2iter": (["--budget", str(half)], [k - half]),
    }
    if args.reconstruct_only:
        ws = out / "runs" / "reconstructed"
        every9d("init", ws, "--data", out / "data", "--format", "co3d", "--config", config, "--artifacts", artifacts)
        every9d("reconstruct", ws, "--workers", args.workers)
        print(f"reconstructed: {ws}")
        return
    report = {}
    for name, (cargs, later) in rows.items():
        r = run_variant(out, name, cargs, args.workers, config, artifacts, later)
        o = r.get("overall", r)
        report[name] = o
        print(
            f"{name:20s} Acc@30 sym {100 * o['acc30_sym']:.1f}%  Acc@30 {100 * o['acc30']:.1f}%  "
            f"({o['n_images']} frames, {o['n_missing']} without a pose)",
            flush=True,
        )
    (out / "runs" / "heldout_report.json").write_text(json.dumps(report, indent=1))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("make")
    m.add_argument("out")
    m.add_argument("--seed", type=int, default=100)
    m.add_argument("--categories", type=int, default=12)
    m.add_argument("--videos", type=int, default=8)
    m.add_argument("--frames", type=int, default=20)
    m.add_argument("--size", type=int, default=144)
    m.add_argument("--workers", type=int, default=2)
    m.add_argument("--keep-source", action="store_true", help="keep the synthetic source world (it holds ground truth)")
    m.add_argument(
        "--perturb",
        nargs="*",
        default=list(PERTURBATIONS),
        choices=PERTURBATIONS,
        help="perturbations to apply (default all; none: clean frames in the CO3D layout)",
    )
    m.add_argument("--only", nargs="*", default=[], help="these categories only (diagnosis)")
    r = sub.add_parser("run")
    r.add_argument("out")
    r.add_argument("--workers", type=int, default=2)
    r.add_argument("--reconstruct-only", action="store_true", help="init + reconstruct only (OUT/runs/reconstructed)")
    args = ap.parse_args()
    {"make": make, "run": run}[args.cmd](args)


if __name__ == "__main__":
    main()
