"""Bookkeeping at the paper's scale: every loop command on a workspace of N videos, one JSON line each.

A tiny synthetic world (`--base-categories` x `--base-videos`, `--frames` frames of `--size` px) goes
through the real loop once (reconstruct, cluster, annotate, align); every ordered pair of its videos is
then aligned for real, so that any copy can be aligned to any reference. A workspace of N videos is
then built through the public `Workspace` API by replicating the base videos:

- the data root lists N videos, each a symlink to its base video's folder;
- each copy's reconstruction and surface are symlinks to its base video's files (artifacts shared);
  its embedding is its base video's plus a little noise (a file of its own), so that k-means with
  k = N/109 forms real clusters of ~109 videos instead of k copies of the same point;
- before `align` the alignment cache of every (copy, reference) pair is written from the base pair's
  real alignment (frames renamed), so the align driver runs on cache hits as on a rerun;
- annotations and decisions come as JSONL files, like a person's: the references get their base
  video's ground-truth annotation; a copy whose alignment is ok is accepted (25 % skipped and 3 %
  filtered by a hash of its id, so that a second iteration exists), a failed one is skipped.

Each command runs as `every9d ...` in a fresh subprocess (its wall time includes Python start-up and
imports, ~1-2 s) and prints {"command", "videos", "seconds", "peak_rss_mb"} (peak RSS of that process).
"export-feed" is the export's bookkeeping alone (`export.workspace.export_input` and every `ExportVideo`
it yields: poses, cameras, sequences, split catalog, sidecar decisions), without reading or writing pixels;
"export" is the whole `every9d export` (crops, shards, Parquet, sidecar).

    PYTHONPATH=src .venv/bin/python benchmarks/bench_scale.py --videos 1000
    nice -n 10 env PYTHONPATH=src .venv/bin/python benchmarks/bench_scale.py --videos 100000 --work /tmp/scale
    PYTHONPATH=src .venv/bin/python benchmarks/bench_scale.py --videos 10000 --commands status queue
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np

BASE_CONFIG = {
    "reconstruction": {"sample_frames": 4, "max_points": 1500},
    "surface": {"target_vertices": 100},
    "features": {"backend": "rgb", "embedding_frames": 3, "max_views": 3, "zbuffer_size": 48, "image_size": 32},
    "alignment": {"n_hypotheses": 16, "refine_steps": 2, "max_views": 2, "pca_dim": 8, "rescore_top": 4, "top_k": 1},
    # the cycle checks are alignments (per-video compute, like reconstruct), not bookkeeping: off here
    "consistency": {"n_partners": 0},
    # so is the reference choice (up to 64 alignments per cluster, README "At scale"): plain medoids here
    "references": {"candidates": 1},
}
COMMANDS = [
    "startup",
    "cluster",
    "references",
    "annotate",
    "align",
    "queue",
    "status",
    "verify",
    "resume-reconstruct",
    "resume-align",
    "iterate",
    "status-2",
    "export-feed",
    "export",
]
SKIP_SHARE, FILTER_SHARE = 0.25, 0.03


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---- the base: a tiny real world through the real loop ------------------------------------------
def build_base(base: Path, categories: int, videos: int, frames: int, size: int) -> dict:
    """Reconstruct, cluster, annotate and align a tiny world; align every ordered pair of its videos.
    Cached in `base/base.json` (rebuilt if the parameters change)."""
    params = {"categories": categories, "videos": videos, "frames": frames, "size": size, "config": BASE_CONFIG}
    index = base / "base.json"
    if index.is_file():
        doc = json.loads(index.read_text())
        if doc["params"] == params:
            return doc
    import shutil

    from every9d.data.synthetic import CATEGORIES, SynthConfig, generate_world
    from every9d.pipeline.artifacts import VideoArtifacts
    from every9d.pipeline.config import PipelineConfig
    from every9d.pipeline.poses import recon_cameras
    from every9d.pipeline.simulation import load_ground_truth_sequence, simulate_annotations, simulated_annotation
    from every9d.pipeline.stages import init_workspace, run_align, run_cluster, run_reconstruct
    from every9d.pipeline.tasks import AlignTask, align_video

    shutil.rmtree(base, ignore_errors=True)
    t0 = time.perf_counter()
    world = base / "world"
    cats = [c for c in CATEGORIES if c in ("mug", "chair", "car (automobile)", "shoe", "bowl", "book")][:categories]
    generate_world(
        world,
        SynthConfig(
            categories=tuple(cats),
            videos_per_category=videos,
            frames=frames,
            size=size,
            n_bad=0,
            clutter=False,
            shadows=False,
            progress=False,
        ),
    )
    ws, _, _ = init_workspace(base / "ws", world, "synth", BASE_CONFIG)
    rep = run_reconstruct(ws)
    if rep.failed:
        raise SystemExit(f"base world: {rep.summary()}")
    run_cluster(ws, budget=max(1, len(ws.videos()) // 3))
    simulate_annotations(ws)
    run_align(ws)  # the loop itself, once
    ac = PipelineConfig.from_dict(ws.config).alignment
    rows = ws.stage_rows("reconstruct")
    vids = sorted(rows)
    arts = {v: VideoArtifacts.from_dict(rows[v].artifacts, v) for v in vids}
    ann = {}
    for v in vids:
        seq = load_ground_truth_sequence(ws, v)
        numbers, cameras = recon_cameras(ws, v)
        T, extent = simulated_annotation(seq, numbers, cameras)
        ann[v] = {"T": T.to_dict(), "extent": extent.tolist(), "n_frames": len(numbers)}
    pairs = {}
    (base / "pairs").mkdir()
    from every9d.geometry import Similarity

    for src in vids:
        for ref in vids:
            path = base / "pairs" / f"{src}__{ref}.json"
            d_src, d_ref = ws.video_dir(src), ws.video_dir(ref)
            align_video(
                AlignTask(
                    src,
                    ref,
                    str(path),
                    str(d_src / arts[src].surface),
                    str(d_src / arts[src].recon),
                    str(d_ref / arts[ref].surface),
                    Similarity.from_dict(ann[ref]["T"]),
                    ac,
                )
            )
            pairs[f"{src}__{ref}"] = str(path)
    doc = {
        "params": params,
        "world": str(world),
        "ws": str(base / "ws"),
        "videos": {
            v: {
                "category": ws.video(v).category,
                "n_frames": ws.video(v).n_frames,
                "dir": str(ws.video_dir(v)),
                "artifacts": arts[v].to_dict(),
            }
            for v in vids
        },
        "annotations": ann,
        "pairs": pairs,
    }
    index.write_text(json.dumps(doc, indent=1))
    log(f"base: {len(vids)} videos, {len(pairs)} aligned pairs, built in {time.perf_counter() - t0:.0f} s")
    return doc


# ---- the replicated workspace -------------------------------------------------------------------
def copy_ids(base: dict, n: int) -> list[tuple[str, str]]:
    """(copy id, base id) for N copies, the base videos in turn."""
    vids = sorted(base["videos"])
    return [(f"{vids[i % len(vids)]}-{i:06d}", vids[i % len(vids)]) for i in range(n)]


def build_workspace(base: dict, root: Path, n: int, noise: float, batch: int = 5000) -> Path:
    """N copies of the base videos as a data root and a workspace (all through the public API)."""
    import shutil

    from every9d.features.embedding import load_embedding
    from every9d.pipeline.workspace import Workspace

    shutil.rmtree(root, ignore_errors=True)
    t0 = time.perf_counter()
    data = root / "data"
    data.mkdir(parents=True)
    world = json.loads((Path(base["world"]) / "world.json").read_text())
    copies = copy_ids(base, n)
    world["videos"] = [
        {"video_id": c, "category": base["videos"][b]["category"], "n_frames": base["videos"][b]["n_frames"]}
        for c, b in copies
    ]
    (data / "world.json").write_text(json.dumps(world))
    for c, b in copies:
        os.symlink(Path(base["world"]) / b, data / c)
    ws = Workspace.create(root / "ws", data, "synth", BASE_CONFIG)
    rng = np.random.default_rng(0)
    emb = {b: load_embedding(Path(v["dir"]) / v["artifacts"]["embedding"]) for b, v in base["videos"].items()}
    for start in range(0, n, batch):
        with ws.transaction():
            for c, b in copies[start : start + batch]:
                v = base["videos"][b]
                d = ws.video_dir(c)
                d.mkdir(parents=True)
                for kind in ("recon", "surface"):
                    os.symlink(Path(v["dir"]) / v["artifacts"][kind], d / v["artifacts"][kind])
                e = emb[b] + noise * np.linalg.norm(emb[b]) / np.sqrt(len(emb[b])) * rng.normal(size=emb[b].shape)
                np.save(d / v["artifacts"]["embedding"], e.astype(np.float32))
                ws.add_video(c, v["category"], str(data), v["n_frames"])
                ws.set_status("reconstruct", 0, c, "done", None, v["artifacts"])
    log(f"workspace of {n} videos built in {time.perf_counter() - t0:.0f} s")
    return root / "ws"


def write_annotations(base: dict, refs_json: str, path: Path) -> int:
    """The references' annotations as a person would give them: their base video's ground truth."""
    from every9d.geometry import Similarity

    refs = json.loads(refs_json)
    with open(path, "w") as f:
        for r in refs:
            a = base["annotations"][base_of(r["video_id"])]
            T = Similarity.from_dict(a["T"])
            f.write(
                json.dumps({"video_id": r["video_id"], "R": T.R.tolist(), "t": T.t.tolist(), "extent": a["extent"]})
                + "\n"
            )
    return len(refs)


def base_of(copy_id: str) -> str:
    return copy_id.rsplit("-", 1)[0]


def write_align_cache(base: dict, ws_path: Path) -> int:
    """Every pending (copy, reference) pair's alignment cache file, from the base pair's real alignment."""
    from every9d.geometry import world_frame
    from every9d.pipeline.artifacts import AlignResult
    from every9d.pipeline.config import PipelineConfig
    from every9d.pipeline.tasks import align_artifact
    from every9d.pipeline.workspace import Workspace

    ws = Workspace.open(ws_path)
    it = ws.current_iteration()
    ac = PipelineConfig.from_dict(ws.config).alignment
    refs = ws.references_by_video(it)
    anns = ws.annotations(it)
    pair = {k: AlignResult.load(p) for k, p in base["pairs"].items()}
    surface = {b: v["artifacts"]["surface"] for b, v in base["videos"].items()}
    n = 0
    for vid, ref in refs.items():
        if vid == ref or ref not in anns:
            continue
        ann = anns[ref]
        name = align_artifact(ac, surface[base_of(vid)], ref, surface[base_of(ref)], ann.world_from_obj, ann.extent)
        r = pair[f"{base_of(vid)}__{base_of(ref)}"]
        rename = lambda T, dst, src: None if T is None else T.renamed(dst=dst, src=src)  # noqa: E731
        AlignResult(
            vid,
            ref,
            r.ok,
            r.reason,
            r.confidence,
            r.scores,
            rename(r.ref_from_src, world_frame(ref), world_frame(vid)),
            rename(r.world_from_obj, world_frame(vid), "obj"),
            r.extent,
            r.n_frames,
        ).save(ws.video_dir(vid) / name)
        n += 1
    return n


def write_decisions(queue_json: str, path: Path) -> dict:
    """Decisions as a verifier would give them: ok alignments accepted (a hashed 25 % skipped, 3 % filtered)."""
    counts = {"accept": 0, "skip": 0, "filter": 0}
    with open(path, "w") as f:
        for r in json.loads(queue_json):
            h = (zlib.crc32(r["video_id"].encode()) % 1000) / 1000
            d = "skip" if not r["ok"] or h < SKIP_SHARE else "filter" if h < SKIP_SHARE + FILTER_SHARE else "accept"
            counts[d] += 1
            f.write(json.dumps({"video_id": r["video_id"], "decision": d, "reason": "bench"}) + "\n")
    return counts


# ---- timing one command in a fresh process -------------------------------------------------------
# The child writes its own VmHWM at exit: rusage's ru_maxrss of a child started by fork + exec also counts
# the parent's high-water mark (Linux keeps it across exec), which would hide the command's own peak.
PEAK = """
import atexit, os, sys
def _peak():
    with open('/proc/self/status') as f, open(os.environ['BENCH_SCALE_RSS'], 'w') as out:
        out.write(next(l.split()[1] for l in f if l.startswith('VmHWM:')))
atexit.register(_peak)
"""
CHILD = (
    PEAK
    + """
from every9d.cli.app import main
sys.argv[0] = 'every9d'
main()
"""
)
# The export's bookkeeping alone: what the workspace feeds it (accepted videos, their poses, cameras and
# sequences, the split's catalog, the sidecar's decisions), without decoding or writing any pixel.
FEED = (
    PEAK
    + """
from every9d.export.inputs import ExportVideo
from every9d.export.from_workspace import export_input
from every9d.pipeline.workspace import Workspace
inp = export_input(Workspace.open(sys.argv[1]))
n = sum(isinstance(v, ExportVideo) and len(v.cameras) > 0 for v in inp.videos)
print(n, len(inp.accepted), len(inp.decisions))
"""
)


def run_command(args: list[str], capture: bool = False, code: str = CHILD) -> tuple[float, float, str]:
    """(wall seconds, peak RSS MB, stdout) of `every9d ARGS` (or of python `code` ARGS) in a fresh process."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        rss_file = Path(tmp) / "rss"
        env = {**os.environ, "BENCH_SCALE_RSS": str(rss_file)}
        with open(Path(tmp) / "out", "w+") as out, open(Path(tmp) / "err", "w+") as err:
            t0 = time.perf_counter()
            rc = subprocess.run([sys.executable, "-c", code, *args], stdout=out, stderr=err, env=env).returncode
            seconds = time.perf_counter() - t0
            out.seek(0)
            err.seek(0)
            stdout, stderr = out.read() if capture else "", err.read()
        if rc != 0:
            raise SystemExit(f"every9d {' '.join(args)} failed ({rc}):\n{stderr[-3000:]}")
        return seconds, int(rss_file.read_text()) / 1024.0, stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--videos", type=int, default=1000, help="N: videos of the replicated workspace")
    ap.add_argument("--work", type=Path, default=Path("/tmp/every9d-bench-scale"), help="working folder (kept)")
    ap.add_argument("--base-categories", type=int, default=2)
    ap.add_argument("--base-videos", type=int, default=3, help="videos per category of the base world")
    ap.add_argument("--frames", type=int, default=4, help="frames per base video (export reads their pixels)")
    ap.add_argument("--size", type=int, default=48, help="frame size of the base world (pixels)")
    ap.add_argument("--noise", type=float, default=0.3, help="embedding noise of the copies (x the embedding's RMS)")
    ap.add_argument(
        "--per-cluster", type=int, default=109, help="k = N / this (the paper's 109K videos, 1000 clusters)"
    )
    ap.add_argument("--commands", nargs="*", default=None, help=f"time only these (default all): {' '.join(COMMANDS)}")
    ap.add_argument("--until", default=None, help="stop before this command (e.g. to profile it by hand)")
    args = ap.parse_args()

    wanted = args.commands or COMMANDS
    unknown = sorted(set(wanted) - set(COMMANDS))
    if unknown:
        raise SystemExit(f"--commands: unknown {unknown}; expected some of {COMMANDS}")
    base = build_base(args.work / "base", args.base_categories, args.base_videos, args.frames, args.size)
    root = args.work / f"n{args.videos}"
    ws = build_workspace(base, root, args.videos, args.noise)
    n = args.videos
    k = max(1, n // args.per_cluster)

    def timed(name: str, cli: list[str], capture: bool = False, code: str = CHILD) -> str:
        if name == args.until:
            log(f"stopped before {name}: every9d {' '.join(cli)}")
            raise SystemExit(0)
        seconds, rss, out = run_command(cli, capture, code)
        if name in wanted:
            line = {"command": name, "videos": n, "seconds": round(seconds, 3), "peak_rss_mb": round(rss, 1)}
            print(json.dumps(line), flush=True)
        return out

    # the loop, in order: each step needs the one before (steps not asked for still run, untimed);
    # "startup" (`every9d version`) is the fixed cost of a fresh process, the baseline of the growth exponents
    timed("startup", ["version"])
    timed("cluster", ["cluster", str(ws), "--k", str(k)])
    refs = timed("references", ["references", str(ws), "--json"], capture=True)
    write_annotations(base, refs, root / "annotations.jsonl")
    timed("annotate", ["annotate", str(ws), "--from-file", str(root / "annotations.jsonl")])
    log(f"alignment cache: {write_align_cache(base, ws)} pairs written")
    timed("align", ["align", str(ws), "--workers", "1"])
    queue = timed("queue", ["queue", str(ws), "--json"], capture=True)
    timed("status", ["status", str(ws)])
    counts = write_decisions(queue, root / "decisions.jsonl")
    log(f"decisions file: {counts}")
    timed("verify", ["verify", str(ws), "--from-file", str(root / "decisions.jsonl")])
    timed("resume-reconstruct", ["reconstruct", str(ws), "--workers", "1"])
    timed("resume-align", ["align", str(ws), "--workers", "1"])
    k2 = max(1, counts["skip"] // args.per_cluster)
    timed("iterate", ["iterate", str(ws), "--k", str(k2)])
    timed("status-2", ["status", str(ws)])
    if "export-feed" in wanted:
        log("export feed (videos, accepted, decided): " + timed("export-feed", [str(ws)], True, FEED).strip())
    if "export" in wanted:
        timed("export", ["export", str(ws), "--out", str(root / "export"), "--test-frames", "2"])


if __name__ == "__main__":
    main()
