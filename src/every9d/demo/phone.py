"""`every9d demo --phone`: a folder of phone-style clips through the whole loop offline (issue 31), beside the
same videos with the dataset's cameras, masks and depth.

1. a synthetic world (no deliberately bad videos: both rows see the same objects);
2. its videos written as plain H.264 mp4 clips in category folders, OUT/clips/<category>/<video>.mp4: no
   cameras, masks, depth or sidecars, as a phone leaves them. Their ground truth is kept outside the clips,
   in OUT/gt/frames.jsonl as the evaluator's per-frame records (cam_from_obj): the only truth that means
   something whatever gauge structure from motion picks;
3. "phone clips": what a user runs on own clips (`every9d init WS --data OUT/clips --format video
   --recon-backend colmap --register-every 1`): SfM cameras, masks of what the cameras orbit (no model),
   every frame registered; then one iteration with a reference per category, the simulated annotator and
   verifier reading the truth file;
4. "dataset": the same videos in the synthetic format (the renderer's cameras, masks and depth), the same loop;
5. the two rows side by side (`format_rows`), and OUT/phone_report.json.

Accuracy is the symmetry-aware Acc@30 of every posed frame of the reconstructed videos (a reconstructed video
left without a pose counts wrong on its frames); a video whose reconstruction failed is listed and counted
as failed. The demo resumes: a rerun on the same folder reuses the world, the clips and the workspaces.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

PHONE_CATEGORIES = ("mug", "bowl", "shoe", "book", "bottle", "apple")
PHONE_ROW, DATASET_ROW = "phone clips (SfM, no masks, no depth)", "dataset (cameras, masks, depth)"

# What a user sets for own clips (docs/datasets.md, "A folder of phone videos"); everything else is the
# default, and masks come from the orbit because the clips have none. One COLMAP thread per pool worker:
# with more, bundle adjustment's order changes the cloud from run to run, and with it the loop's figures.
PHONE_PIPELINE_CONFIG = {"reconstruction": {"backend": "colmap", "colmap": {"register_every": 1, "num_threads": 1}}}


@dataclass(frozen=True)
class PhoneDemoConfig:
    """The phone demo's world and loop. categories: synthetic categories (their folder names are the
    names with "_" for spaces); budget: references annotated (default: one per category)."""

    categories: tuple[str, ...] = PHONE_CATEGORIES
    videos_per_category: int = 3
    frames: int = 48
    size: int = 192
    fps: int = 30
    seed: int = 0
    workers: int = 2
    budget: int | None = None


@dataclass(frozen=True)
class PhoneRow:
    """One row of the comparison: one workspace's loop over the videos."""

    name: str
    videos: int
    failed: dict[str, str]
    acc30_sym: float
    acc30: float
    frames_posed_per_video: float
    frames_per_video: int
    accept: int
    skip: int
    filter: int
    seconds: float


def clip_folder(category: str) -> str:
    """The folder a clip of `category` goes in, as a person would name it (matched back by the loader)."""
    return category.replace(" ", "_")


def write_clips(world: Path, clips: Path, gt_path: Path, fps: int, log: Callable[[str], None]) -> list[str]:
    """The world's videos as plain mp4 clips in category folders, and their per-frame truth outside them.
    Returns the clips' video ids (`<category folder>/<world video id>`). Reuses clips already written."""
    from every9d.data.loaders import list_sequences, load_sequence
    from every9d.data.video import write_clip

    records, ids = [], []
    t = time.perf_counter()
    written = 0
    for vid in list_sequences(world, "synth"):
        seq = load_sequence(world, "synth", vid)
        clip_id = f"{clip_folder(seq.category)}/{vid}"
        path = clips / f"{clip_id}.mp4"
        if not path.is_file():
            write_clip(path, (seq.image(i) for i in range(len(seq))), fps=fps)
            written += 1
        ids.append(clip_id)
        for i, f in enumerate(seq.frame_numbers):
            pose = seq.gt_pose(i)  # cam_from_obj: what a capture rig or a per-frame annotation would give
            records.append({"image_id": f"{clip_id}/{int(f)}", "category": seq.category, **pose.to_dict()})
    gt_path.parent.mkdir(parents=True, exist_ok=True)
    gt_path.write_text("".join(json.dumps(r) + "\n" for r in records))
    if written:
        log(f"clips: {written} plain mp4 clips written to {clips} ({time.perf_counter() - t:.0f} s)")
    return ids


def loop_row(
    name: str,
    ws_path: Path,
    data: Path,
    fmt: str,
    config: dict,
    budget: int,
    frames: int,
    seed: int = 0,
    workers: int = 2,
    truth=None,
    progress: bool = False,
) -> PhoneRow:
    """One row: init (or reopen) the workspace, reconstruct, one simulated iteration with `budget` references,
    and the accuracy of every posed frame of the reconstructed videos (`truth`: kept outside the data)."""
    from every9d.demo import accuracy_over
    from every9d.pipeline.executors import make_executor
    from every9d.pipeline.iterate import run_simulated_loop
    from every9d.pipeline.poses import recon_cameras
    from every9d.pipeline.stages import init_workspace, run_reconstruct

    t = time.perf_counter()
    ws, _, _ = init_workspace(ws_path, data, fmt, config)
    executor = make_executor("local", workers)
    try:
        run_reconstruct(ws, executor, progress=progress)
        failed = {v: r.error or "" for v, r in ws.stage_rows("reconstruct").items() if r.status == "failed"}
        run_simulated_loop(ws, [budget], executor, seed=seed, progress=progress, truth=truth)
        videos = [v.video_id for v in ws.videos()]
        done = [v for v in videos if v not in failed]
        overall = accuracy_over(ws, done, truth)[0] if done else {"acc30_sym": 0.0, "acc30": 0.0}
        posed = sum(len(recon_cameras(ws, v)[0]) for v in done) / len(done) if done else 0.0
        counts = ws.decision_counts(1)
    finally:
        executor.close()
        ws.close()
    return PhoneRow(
        name=name,
        videos=len(videos),
        failed=failed,
        acc30_sym=float(overall["acc30_sym"]),
        acc30=float(overall["acc30"]),
        frames_posed_per_video=float(posed),
        frames_per_video=frames,
        accept=int(counts.get("accept", 0)),
        skip=int(counts.get("skip", 0)),
        filter=int(counts.get("filter", 0)),
        seconds=time.perf_counter() - t,
    )


def format_rows(rows: list[PhoneRow]) -> str:
    lines = [
        "| row | videos | failed | frames posed per video | Acc@30 sym | Acc@30 | accept / skip / filter | seconds |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.name} | {r.videos} | {len(r.failed)} | {r.frames_posed_per_video:.1f} of {r.frames_per_video} | "
            f"{100 * r.acc30_sym:.1f}% | {100 * r.acc30:.1f}% | {r.accept} / {r.skip} / {r.filter} | {r.seconds:.0f} |"
        )
    return "\n".join(lines)


def run_phone_demo(
    out: str | Path, cfg: PhoneDemoConfig | None = None, log: Callable[[str], None] = print, progress: bool = False
) -> dict:
    """Run the phone demo into `out`, print its table through `log`; returns the report (also written to
    OUT/phone_report.json)."""
    from every9d.data.synthetic import SynthConfig, generate_world
    from every9d.demo import same_world
    from every9d.pipeline.simulation import load_truth_file

    cfg = cfg or PhoneDemoConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    world = out / "world"
    sc = SynthConfig(
        categories=tuple(cfg.categories),
        videos_per_category=cfg.videos_per_category,
        frames=cfg.frames,
        size=cfg.size,
        n_bad=0,
        seed=cfg.seed,
        workers=cfg.workers,
        overwrite=True,
        progress=progress,
    )
    if same_world(world, sc):
        log(f"world: reusing {world}")
    else:
        t = time.perf_counter()
        ids = generate_world(world, sc)
        log(f"world: {len(ids)} videos of {len(cfg.categories)} categories generated ({time.perf_counter() - t:.0f} s)")
        for stale in (out / "clips", out / "ws-phone", out / "ws-dataset"):
            if stale.exists():
                shutil.rmtree(stale)
    gt_path = out / "gt" / "frames.jsonl"
    clip_ids = write_clips(world, out / "clips", gt_path, cfg.fps, log)
    log(
        f"clips: {len(clip_ids)} plain mp4 files in {out / 'clips'}/<category>/ (no cameras, masks or depth); "
        f"their truth outside them: {gt_path}"
    )
    truth = load_truth_file(gt_path)
    budget = cfg.budget or len(cfg.categories)
    common = dict(budget=budget, frames=cfg.frames, seed=cfg.seed, workers=cfg.workers, progress=progress)
    log("phone clips: structure from motion, masks of what the cameras orbit, every frame registered ...")
    rows = [loop_row(PHONE_ROW, out / "ws-phone", out / "clips", "video", PHONE_PIPELINE_CONFIG, truth=truth, **common)]
    log("dataset: the same videos with the renderer's cameras, masks and depth ...")
    rows.append(loop_row(DATASET_ROW, out / "ws-dataset", world, "synth", {}, **common))
    log("\nthe same videos, one iteration, a reference per category (simulated annotator and verifier):")
    log(format_rows(rows))
    for r in rows:
        for vid, err in list(r.failed.items())[:5]:
            log(f"  {r.name}: failed {vid}: {err}")
    gap = 100 * (rows[1].acc30_sym - rows[0].acc30_sym)
    log(
        f"the clips are {gap:.1f} points below the dataset's cameras and masks ({time.perf_counter() - t0:.0f} s in all)"
    )
    report = {"config": asdict(cfg), "rows": [asdict(r) for r in rows], "gap_points": gap}
    (out / "phone_report.json").write_text(json.dumps(report, indent=1))
    return report
