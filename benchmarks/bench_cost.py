"""CPU seconds per video of one iteration, old code against new, in the same run on the same videos.

The old code is a git revision (`--baseline`, default the commit before the cost work) checked out in a
temporary worktree; the new code is this checkout. Each runs in its own subprocess with `PYTHONPATH` set
to its `src` (the same virtual environment, the same worker script) and torch limited to `--threads`
threads, as a pool worker runs (two single-thread workers on a 2-core machine). The two alternate
`--repeats` times and each stage's median is reported, so a change in the machine's load hits both.

Stages per video, all at the pipeline's default config (`PipelineConfig()`), each the function the
pipeline calls:
  reconstruct   `reconstruction.reconstruct` with the dataset's cameras (frames, masks, cloud, filter)
  surface       `build_surface` (alpha shape + decimation)
  features      `featurize_video` on that surface (projection + video embedding)
  align         `align_many` of every member of a category to its first video (one reference tried)
  checks        `check_cluster` (the cycle checks and their vote, `consistency.n_partners` each)
The last table checks that the new code computes what the old did: identical surfaces, the largest
feature and embedding differences, alignments' rotation differences, and the cycle checks' verdicts.

    .venv/bin/python benchmarks/bench_cost.py                       # 2 categories x 6 videos, 2 repeats
    .venv/bin/python benchmarks/bench_cost.py --baseline HEAD~3 --repeats 3 --json cost.json

`--export WS` times `every9d export WS` instead (a workspace of `bench_scale.py`, say), old and new code
alternating, wall seconds and the CPU seconds of the command and its worker processes, and checks that the
two exports hold the same files: identical tables and JSON lines, and the same samples in the same shards
(their tar headers may differ).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("reconstruct", "surface", "features", "align", "checks")
# The last commit before issue 32's changes: the figures of docs/scale.md came from this code.
DEFAULT_BASELINE = "180d44d"
CATEGORIES = ("mug", "shoe", "bottle", "chair")


def worker(world: str, out: str, threads: int) -> dict:
    """Runs inside one version's code: every stage on every video, CPU and wall seconds per stage."""
    import torch

    torch.set_num_threads(threads)
    from every9d.alignment import align_many
    from every9d.alignment.consistency import check_cluster
    from every9d.data.loaders import list_sequences, load_sequence
    from every9d.features import featurize_video, get_extractor
    from every9d.pipeline.config import PipelineConfig
    from every9d.reconstruction import build_surface, reconstruct

    cfg = PipelineConfig()
    root = Path(world)
    get_extractor(cfg.features.backend, **cfg.features.extractor_options())  # loaded once, not timed
    cpu = {s: 0.0 for s in STAGES}
    wall = {s: 0.0 for s in STAGES}

    def timed(stage, fn):
        c, w = time.process_time(), time.perf_counter()
        r = fn()
        cpu[stage] += time.process_time() - c
        wall[stage] += time.perf_counter() - w
        return r

    ids = list_sequences(root, "synth")
    surfaces, saved = {}, {}
    for vid in ids:
        seq = load_sequence(root, "synth", vid)
        recon = timed("reconstruct", lambda: reconstruct(seq, cfg.reconstruction))
        mesh = timed("surface", lambda: build_surface(recon.object_points, cfg.surface))
        vf = timed("features", lambda: featurize_video(seq, recon, cfg.features, surface=cfg.surface, mesh=mesh))
        surfaces[vid] = vf.surface
        saved[f"{vid}/mesh_v"], saved[f"{vid}/mesh_f"] = mesh.vertices, mesh.faces
        saved[f"{vid}/features"], saved[f"{vid}/embedding"] = vf.surface.features, vf.embedding
    by_cat: dict[str, list[str]] = {}
    for vid in ids:
        by_cat.setdefault(vid.rsplit("_", 1)[0], []).append(vid)
    verdicts = {}
    for members in by_cat.values():
        ref, others = members[0], members[1:]
        res = timed("align", lambda: align_many([surfaces[v] for v in others], surfaces[ref], cfg.alignment))
        ok = {v: a for v, a in zip(others, res) if a.ok}
        for v, a in ok.items():
            saved[f"{v}/R"] = a.ref_from_src.R
        cons = timed(
            "checks",
            lambda: check_cluster(
                ref,
                {v: surfaces[v] for v in ok},
                {v: a.ref_from_src for v, a in ok.items()},
                {v: a.confidence for v, a in ok.items()},
                cfg.consistency,
                cfg.alignment,
                reference_surface=surfaces[ref],
            ),
        )
        verdicts.update({m.video_id: [m.n_checks, m.n_inconsistent, bool(m.flagged), m.via] for m in cons.members})
    np.savez(out, **saved)
    n = len(ids)
    return {
        "cpu": {s: v / n for s, v in cpu.items()},
        "wall": {s: v / n for s, v in wall.items()},
        "verdicts": verdicts,
    }


def compare(old: Path, new: Path, old_v: dict, new_v: dict) -> list[str]:
    """What the new code computes differently (one line each)."""
    a, b = np.load(old), np.load(new)
    vids = sorted({k.split("/")[0] for k in a.files})
    same_mesh = sum(
        a[f"{v}/mesh_v"].shape == b[f"{v}/mesh_v"].shape
        and np.array_equal(a[f"{v}/mesh_v"], b[f"{v}/mesh_v"])
        and np.array_equal(a[f"{v}/mesh_f"], b[f"{v}/mesh_f"])
        for v in vids
    )
    lines = [f"surfaces identical: {same_mesh} of {len(vids)}"]
    feat = [
        float(np.abs(a[f"{v}/features"] - b[f"{v}/features"]).max())
        for v in vids
        if a[f"{v}/features"].shape == b[f"{v}/features"].shape
    ]
    lines.append(
        f"features: largest difference {max(feat, default=float('nan')):.2e} (unit vectors; "
        f"{len(vids) - len(feat)} of different shape)"
    )
    cos = [float(np.dot(a[f"{v}/embedding"], b[f"{v}/embedding"])) for v in vids]
    lines.append(f"embeddings: lowest cosine old-new {min(cos):.6f}")
    rot = []
    for v in vids:
        if f"{v}/R" in a.files and f"{v}/R" in b.files:
            c = (np.trace(a[f"{v}/R"].T @ b[f"{v}/R"]) - 1) / 2
            rot.append(float(np.degrees(np.arccos(np.clip(c, -1, 1)))))
    lines.append(
        f"alignments: rotation old-new median {np.median(rot):.3f} deg, largest {max(rot):.3f} deg, "
        f"{sum(r > 5 for r in rot)} of {len(rot)} above 5 deg"
    )
    same_v = sum(old_v.get(k) == new_v.get(k) for k in old_v)
    lines.append(f"cycle checks: the same verdicts for {same_v} of {len(old_v)} members")
    return lines


def export_runs(ws: Path, versions: dict[str, Path], repeats: int, out_root: Path) -> None:
    """`every9d export WS` with each version's code, alternating; then what differs between the outputs."""
    import resource

    times: dict[str, list[tuple[float, float]]] = {n: [] for n in versions}
    for r in range(repeats):
        for name, src in versions.items():
            out = out_root / f"export-{name}"
            cmd = [sys.executable, "-m", "every9d.cli.app", "export", str(ws), "--out", str(out), "--test-frames", "2"]
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t = time.perf_counter()
            res = subprocess.run(cmd, env={**os.environ, "PYTHONPATH": str(src)}, capture_output=True, text=True)
            wall = time.perf_counter() - t
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            if res.returncode != 0:
                sys.exit(f"bench_cost: the {name} export failed:\n{res.stderr[-3000:]}")
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            times[name].append((wall, cpu))
            print(f"  repeat {r + 1}/{repeats}, {name}: {wall:.1f} s wall, {cpu:.1f} CPU-s", flush=True)
    med = {n: (float(np.median([w for w, _ in v])), float(np.median([c for _, c in v]))) for n, v in times.items()}
    print(f"\nevery9d export {ws} (median of {repeats})")
    print(f"{'':8s}{'wall s':>10s}{'CPU s':>10s}")
    for n, (w, c) in med.items():
        print(f"{n:8s}{w:10.1f}{c:10.1f}")
    print(f"old/new  {med['old'][0] / med['new'][0]:9.2f}x{med['old'][1] / med['new'][1]:9.2f}x")

    from every9d.export.shards import iter_raw_samples

    a, b = out_root / "export-old", out_root / "export-new"
    for rel in ("poses.jsonl", "videos.jsonl", "gt/train.jsonl", "gt/test.jsonl", "split.json", "frames.parquet"):
        same = (a / rel).read_bytes() == (b / rel).read_bytes()
        print(f"  {rel}: {'identical' if same else 'DIFFERENT'}")

    def samples(path: Path) -> list[dict]:  # without the reader's own entries (__url__, the local path)
        return [
            {k: v for k, v in r.items() if k == "__key__" or not k.startswith("__")} for r in iter_raw_samples(path)
        ]

    shards_a = sorted(p.name for p in (a / "shards").glob("*.tar"))
    same_samples = shards_a == sorted(p.name for p in (b / "shards").glob("*.tar")) and all(
        samples(a / "shards" / n) == samples(b / "shards" / n) for n in shards_a
    )
    print(f"  shards: {len(shards_a)} files, {'the same samples' if same_samples else 'DIFFERENT samples'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, help="git revision of the old code")
    ap.add_argument("--categories", type=int, default=2, help=f"of {', '.join(CATEGORIES)}")
    ap.add_argument("--videos", type=int, default=6, help="videos per category (the checks need >= 6)")
    ap.add_argument("--size", type=int, default=192, help="frame size of the synthetic videos")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process (a pool worker's)")
    ap.add_argument("--work", type=Path, default=None, help="keep the world and outputs here")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--export", type=Path, default=None, metavar="WS", help="time `every9d export WS` instead")
    ap.add_argument("--worker", nargs=2, metavar=("WORLD", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker[0], args.worker[1], args.threads)))
        return

    from every9d.data.synthetic import SynthConfig, generate_world

    tmp = tempfile.TemporaryDirectory()
    work = args.work or Path(tmp.name)
    world = work / "world"
    if not (world / "world.json").exists() and args.export is None:
        cats = CATEGORIES[: args.categories]
        generate_world(
            world,
            SynthConfig(
                categories=cats, videos_per_category=args.videos, frames=32, size=args.size, n_bad=0, progress=False
            ),
        )
    old_tree = Path(tmp.name) / "baseline"
    subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(old_tree), args.baseline], check=True
    )
    rev = subprocess.run(
        ["git", "-C", str(old_tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    versions = {"old": old_tree / "src", "new": ROOT / "src"}
    env0 = {k: str(args.threads) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    print(f"load average before the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"old = {args.baseline} ({rev}), new = this checkout; {args.threads} thread(s) per process")
    runs: dict[str, list[dict]] = {"old": [], "new": []}
    if args.export is not None:
        try:
            export_runs(args.export, versions, args.repeats, work)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old_tree)], check=False)
        return
    try:
        for r in range(args.repeats):
            for name, src in versions.items():
                t = time.perf_counter()
                cmd = [sys.executable, __file__, "--threads", str(args.threads), "--worker", str(world)]
                cmd.append(str(work / f"{name}-{r}.npz"))
                env = {**os.environ, **env0, "PYTHONPATH": str(src)}
                out = subprocess.run(cmd, env=env, capture_output=True, text=True)
                if out.returncode != 0:
                    sys.exit(f"bench_cost: the {name} code failed:\n{out.stderr[-3000:]}")
                runs[name].append(json.loads(out.stdout.strip().splitlines()[-1]))
                print(f"  repeat {r + 1}/{args.repeats}, {name}: {time.perf_counter() - t:.0f} s", flush=True)
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old_tree)], check=False)

    med = {n: {s: float(np.median([x["cpu"][s] for x in runs[n]])) for s in STAGES} for n in runs}
    n_videos = args.categories * args.videos
    print(f"\nCPU seconds per video (median of {args.repeats}; {n_videos} videos, 32 frames at {args.size} px)")
    print(f"{'stage':14s}{'old':>9s}{'new':>9s}{'old/new':>9s}")
    for s in STAGES:
        print(f"{s:14s}{med['old'][s]:9.3f}{med['new'][s]:9.3f}{med['old'][s] / max(med['new'][s], 1e-9):9.2f}")
    tot = {n: sum(med[n].values()) for n in med}
    print(f"{'total':14s}{tot['old']:9.3f}{tot['new']:9.3f}{tot['old'] / tot['new']:9.2f}")
    hours = {n: tot[n] * 109_000 / 2 / 3600 for n in tot}
    print(f"109K videos on one 2-core machine (CPU-s / 2 cores): old {hours['old']:.0f} h, new {hours['new']:.0f} h")
    print("\nwhat the new code computes differently (repeat 1):")
    lines = compare(work / "old-0.npz", work / "new-0.npz", runs["old"][0]["verdicts"], runs["new"][0]["verdicts"])
    for line in lines:
        print("  " + line)
    if args.json:
        args.json.write_text(json.dumps({"baseline": rev, "median_cpu": med, "runs": runs, "checks": lines}, indent=1))
    tmp.cleanup()


if __name__ == "__main__":
    main()
