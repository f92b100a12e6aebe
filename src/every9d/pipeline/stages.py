"""The five stages of the canonicalization loop, as functions on a `Workspace`.

    reconstruct  per video: cameras + masked cloud, coarse surface with multi-view features, embedding
    cluster      per iteration: spherical k-means of the embeddings (or ground-truth categories),
                 one reference per cluster (medoid or random)
    annotate     a person (or the simulation) gives each reference's 9D pose; the reference is
                 accepted with it
    align        per video: ref_from_src to its cluster's annotated reference, pose propagated
    verify       per video: accept / skip (re-clustered next iteration) / filter (leaves for good)

Work items run on an executor (`every9d.pipeline.executors`); the driver records each item in the
workspace as its result arrives, one transaction per item, after the item's artifacts are written
atomically. Every stage only picks items that are not done yet, so rerunning after a crash
neither loses nor duplicates anything. One video's failure marks that item failed with its error
message and the stage goes on.

Test hook: `EVERY9D_CRASH_AFTER="<stage>:<n>[:before-commit|after-commit]"` SIGKILLs the driver
when the n-th result of that stage is (about to be) recorded.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from every9d.cache import atomic_write, cached, config_key
from every9d.errors import InputError
from every9d.geometry import Similarity, check_rotation
from every9d.pipeline.executors import Outcome, SerialExecutor
from every9d.pipeline.workspace import DECISIONS, Workspace

# config section -> (module, class); the workspace's --config JSON overrides fields per section
CONFIG_SECTIONS = {
    "reconstruction": ("every9d.reconstruction.config", "ReconstructionConfig"),
    "surface": ("every9d.reconstruction.surface", "SurfaceConfig"),
    "features": ("every9d.features.config", "FeatureConfig"),
    "alignment": ("every9d.alignment.config", "AlignConfig"),
    "kmeans": ("every9d.clustering.kmeans", "KMeansConfig"),
}
ARTIFACT_VERSION = "1"
GROUPINGS = ("kmeans", "category")


# ---------------------------------------------------------------------------------------------
# configuration


def build_config(cls, overrides: dict, where: str):
    """An instance of dataclass `cls` with `overrides` (nested dicts build nested dataclasses);
    an unknown field is an error naming `where`."""
    if not isinstance(overrides, dict):
        raise InputError(f"{where}: expected a JSON object of {cls.__name__} fields, got {type(overrides).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise InputError(f"{where}: unknown {cls.__name__} field(s) {', '.join(unknown)}; known: {', '.join(fields)}")
    kwargs = {}
    for name, value in overrides.items():
        f = fields[name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            value = build_config(type(default), value, f"{where}.{name}")
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise InputError(f"{where}: {exc}") from exc


def stage_configs(config: dict | None) -> dict[str, Any]:
    """section name -> config dataclass for every section of CONFIG_SECTIONS."""
    config = config or {}
    unknown = sorted(set(config) - set(CONFIG_SECTIONS))
    if unknown:
        raise InputError(f"--config: unknown section(s) {', '.join(unknown)}; expected {', '.join(CONFIG_SECTIONS)}")
    out = {}
    for section, (module, name) in CONFIG_SECTIONS.items():
        cls = getattr(importlib.import_module(module), name)
        out[section] = build_config(cls, config.get(section, {}), f"--config {section}")
    return out


def load_config_file(path: str | Path | None) -> dict:
    if path is None:
        return {}
    p = Path(path)
    try:
        config = json.loads(p.read_text())
    except OSError as exc:
        raise InputError(f"--config {p}: cannot read ({exc})") from exc
    except json.JSONDecodeError as exc:
        raise InputError(f"--config {p}: line {exc.lineno}: not valid JSON ({exc.msg})") from exc
    stage_configs(config)  # validate now, not in the middle of a stage
    return config


def parse_overrides(settings: list[str], base: dict | None = None) -> dict:
    """Merge `SECTION.FIELD[.SUBFIELD]=VALUE` settings into a config dict (values parsed as JSON
    where they parse, e.g. `32`, `true`, `null`, `{"path": "/models/dinov3"}`, else strings)."""
    config = json.loads(json.dumps(base or {}))
    for item in settings:
        key, sep, raw = item.partition("=")
        parts = key.strip().split(".")
        if not sep or len(parts) < 2 or not all(parts):
            raise InputError(f"--set {item!r}: expected SECTION.FIELD=VALUE, e.g. reconstruction.backend=colmap")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = config
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise InputError(f"--set {item!r}: {part} is not a section")
        node[parts[-1]] = value
    stage_configs(config)  # validate now, not in the middle of a stage
    return config


def artifact_name(stage: str, config: Any, ext: str) -> str:
    """The file name `every9d.cache.cached` uses for (stage, config)."""
    return f"{stage}-{config_key(config, ARTIFACT_VERSION)}.{ext}"


# ---------------------------------------------------------------------------------------------
# driving a stage


@dataclass
class StageReport:
    """What one stage run did: items recorded done / failed, items it had nothing to do for."""

    stage: str
    iteration: int = 0
    done: int = 0
    failed: int = 0
    already: int = 0
    failures: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        it = f" (iteration {self.iteration})" if self.iteration else ""
        s = f"{self.stage}{it}: {self.done} done, {self.failed} failed, {self.already} already done"
        lines = [s] + [f"  failed {vid}: {err}" for vid, err in self.failures[:20]]
        if len(self.failures) > 20:
            lines.append(f"  ... and {len(self.failures) - 20} more failures (see `every9d status`)")
        return "\n".join(lines + [f"  {n}" for n in self.notes])


def _crash_hook(stage: str, n: int, point: str) -> None:
    spec = os.environ.get("EVERY9D_CRASH_AFTER")
    if not spec:
        return
    parts = spec.split(":")
    want_point = parts[2] if len(parts) > 2 else "after-commit"
    if parts[0] == stage and int(parts[1]) == n and want_point == point:
        os.kill(os.getpid(), signal.SIGKILL)


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="video", disable=None if enabled else True, dynamic_ncols=True)


def _drive(ws: Workspace, stage: str, fn: Callable, tasks: list[dict], record: Callable[[Outcome], None],
           executor, progress: bool, report: StageReport) -> None:
    bar = _progress(len(tasks), stage, progress)
    try:
        for n, out in enumerate((executor or SerialExecutor()).run(fn, tasks), 1):
            _crash_hook(stage, n, "before-commit")
            with ws.transaction():
                record(out)
            _crash_hook(stage, n, "after-commit")
            if out.ok:
                report.done += 1
            else:
                report.failed += 1
                report.failures.append((out.task["video_id"], out.error))
            bar.update()
    finally:
        bar.close()


# ---------------------------------------------------------------------------------------------
# init and reconstruct

_EXTRACTORS: dict[str, Any] = {}


def _extractor(fc):
    """One feature extractor per process and config (loading a network per video is slow)."""
    key = config_key(fc)
    if key not in _EXTRACTORS:
        from every9d.features.backends import get_extractor

        _EXTRACTORS.clear()
        _EXTRACTORS[key] = get_extractor(fc.backend, **fc.extractor_options())
    return _EXTRACTORS[key]


def init_workspace(path, data_root, fmt: str, config: dict | None = None, artifacts=None, progress: bool = False) -> tuple[Workspace, int, list[str]]:
    """Create/reopen a workspace and register the dataset's videos (rerunnable: adds new ones only).

    Returns (workspace, number of newly added videos, load failures as messages); a video that
    cannot be loaded is registered with its reconstruct stage failed (the loader's message).
    """
    from every9d.data.loaders import format_module, iter_sequences
    from every9d.data.sequence import LoadFailure

    format_module(fmt)  # unknown format: error before creating anything
    data_root = Path(data_root)
    if not data_root.exists():
        raise InputError(f"--data {data_root}: no such directory")
    if config:
        stage_configs(config)
    ws = Workspace.create(path, data_root, fmt, config=config, artifacts=artifacts)
    known = {v.video_id for v in ws.videos()}
    added, failures = 0, []
    bar = _progress(0, "init", progress)
    for item in iter_sequences(data_root, fmt):
        if isinstance(item, LoadFailure):
            if item.video_id == "*":
                raise InputError(str(item))
            failures.append(str(item))
            if item.video_id not in known:
                with ws.transaction():
                    ws.add_video(item.video_id, "", item.path, None)
                    ws.set_status("reconstruct", 0, item.video_id, "failed", f"cannot load: {item.message}")
                added += 1
        elif item.video_id not in known:
            with ws.transaction():
                ws.add_video(item.video_id, item.category, str(item.meta.get("source", data_root)), len(item))
            added += 1
        bar.update()
    bar.close()
    return ws, added, failures


def sequence_fingerprint(seq) -> str:
    """A digest of what identifies a video's content cheaply: id, frame numbers, first and last
    frame and cameras. Part of every artifact key, so regenerated data never reuses stale artifacts."""
    import hashlib

    h = hashlib.sha1(seq.video_id.encode())
    h.update(np.asarray(seq.frame_numbers, np.int64).tobytes())
    for i in {0, len(seq) - 1}:
        h.update(np.ascontiguousarray(seq.image(i)).tobytes())
        if seq.cameras is not None:
            h.update(np.round(seq.cameras[i].cam_from_world.matrix, 9).tobytes())
    return h.hexdigest()[:16]


def reconstruct_task(task: dict) -> dict:
    """Worker: reconstruct one video, build its featured surface and its embedding (all cached)."""
    from every9d.data.loaders import load_sequence
    from every9d.features.embedding import video_embedding
    from every9d.features.projection import project_features
    from every9d.features.surface import FeaturedSurface
    from every9d.reconstruction.run import reconstruct
    from every9d.reconstruction.surface import build_surface
    from every9d.reconstruction.types import ObjectReconstruction

    cfg = task["configs"]
    rc, sc, fc = cfg["reconstruction"], cfg["surface"], cfg["features"]
    vdir = Path(task["video_dir"])
    seq = load_sequence(task["data_root"], task["format"], task["video_id"])
    data = sequence_fingerprint(seq)
    recon_cfg = {"reconstruction": rc, "data": data}
    recon, hit_r = cached(vdir, "recon", recon_cfg, lambda: reconstruct(seq, rc), lambda r, p: r.save(p), ObjectReconstruction.load, version=ARTIFACT_VERSION)
    surface_cfg = {"reconstruction": rc, "surface": sc, "features": fc, "data": data}

    def featurize():
        mesh = build_surface(recon.object_points, sc)
        return project_features(seq, recon, mesh, fc, extractor=_extractor(fc))

    surface, hit_s = cached(vdir, "surface", surface_cfg, featurize, lambda s, p: s.save(p), FeaturedSurface.load, version=ARTIFACT_VERSION)
    emb_cfg = {"features": fc, "data": data}
    emb, hit_e = cached(
        vdir, "embedding", emb_cfg, lambda: np.asarray(video_embedding(seq, fc, extractor=_extractor(fc)), np.float32),
        lambda e, p: np.save(p, e), np.load, ext="npy", version=ARTIFACT_VERSION,
    )
    if not np.all(np.isfinite(emb)) or not np.linalg.norm(emb) > 0:
        raise InputError(f"sequence {seq.video_id}: its video embedding is zero or not finite")
    return {
        "recon": artifact_name("recon", recon_cfg, "npz"),
        "surface": artifact_name("surface", surface_cfg, "npz"),
        "embedding": artifact_name("embedding", emb_cfg, "npy"),
        "category": seq.category,
        "n_frames": len(seq),
        "registered": len(recon.frame_numbers),
        "vertices": surface.n_vertices,
        "cached": {"recon": hit_r, "surface": hit_s, "embedding": hit_e},
    }


def run_reconstruct(ws: Workspace, executor=None, video_ids: Iterable[str] | None = None, retry_failed: bool = False,
                    progress: bool = False) -> StageReport:
    """Stage 1 for every registered video that is not done yet (failed ones only with retry_failed)."""
    configs = stage_configs(ws.config)
    rows = ws.stage_rows("reconstruct")
    wanted = [v.video_id for v in ws.videos()] if video_ids is None else list(video_ids)
    report = StageReport("reconstruct")
    tasks = []
    for vid in wanted:
        status = rows.get(vid, ("pending",))[0]
        if status == "done" or (status == "failed" and not retry_failed):
            report.already += status == "done"
            continue
        tasks.append({"video_id": vid, "data_root": str(ws.data_root), "format": ws.format,
                      "video_dir": str(ws.video_dir(vid)), "configs": configs})
    n_failed_before = sum(1 for s in rows.values() if s[0] == "failed")
    if n_failed_before and not retry_failed:
        report.notes.append(f"{n_failed_before} videos failed earlier and were left alone (--retry-failed reruns them)")

    def record(out: Outcome) -> None:
        vid = out.task["video_id"]
        if out.ok:
            ws.set_status("reconstruct", 0, vid, "done", None, {k: out.value[k] for k in ("recon", "surface", "embedding")})
        else:
            ws.set_status("reconstruct", 0, vid, "failed", out.error)

    _drive(ws, "reconstruct", reconstruct_task, tasks, record, executor, progress, report)
    return report


# ---------------------------------------------------------------------------------------------
# cluster


def iteration_pool(ws: Workspace, iteration: int) -> list[str]:
    """Videos to cluster in `iteration`: all reconstructed ones in the first, the skipped ones after."""
    if iteration == 1:
        return ws.done_videos("reconstruct")
    prev = ws.decisions(iteration - 1)
    return sorted(v for v in ws.assignments(iteration - 1) if prev.get(v, ("",))[0] == "skip")


def load_embeddings(ws: Workspace, video_ids: list[str]) -> np.ndarray:
    """(N, D) float32 embeddings of reconstructed videos, in the given order."""
    out = []
    for vid in video_ids:
        path = ws.video_dir(vid) / ws.artifacts("reconstruct", vid)["embedding"]
        try:
            out.append(np.load(path).astype(np.float32).reshape(-1))
        except OSError as exc:
            raise InputError(f"video '{vid}': embedding {path} is missing or unreadable ({exc}); rerun `every9d reconstruct`") from exc
    dims = {len(e) for e in out}
    if len(dims) > 1:
        raise InputError(f"embeddings have different dimensions {sorted(dims)}; were they made with different feature configs?")
    return np.stack(out)


def _iteration_started(ws: Workspace, iteration: int) -> bool:
    q = "SELECT COUNT(*) FROM {} WHERE iteration = ?"
    return any(ws.db.execute(q.format(t), (iteration,)).fetchone()[0] for t in ("reference_annotations", "alignments", "decisions"))


def run_cluster(ws: Workspace, k: int | None = None, budget: int | None = None, grouping: str = "kmeans",
                reference: str = "medoid", seed: int = 0, redo: bool = False) -> StageReport:
    """Cluster the current iteration's pool and choose references (one transaction).

    `k` clusters directly, or `budget` references (k = min(budget, pool size)); grouping "category"
    groups by the videos' categories instead (the ground-truth baseline) and ignores k/budget.
    """
    from every9d.clustering import KMeansConfig, group_labels, k_for_budget, select_references, spherical_kmeans

    if grouping not in GROUPINGS:
        raise InputError(f"--grouping: expected one of {', '.join(GROUPINGS)}, got {grouping!r}")
    iteration = ws.current_iteration() or 1
    report = StageReport("cluster", iteration)
    if ws.current_iteration() and ws.iteration_info(iteration)["status"] == "closed":
        raise InputError(f"iteration {iteration} is closed and nothing was left to iterate on")
    if ws.clusters(iteration):
        if not redo:
            report.already = len(ws.assignments(iteration))
            report.notes.append(f"iteration {iteration} is already clustered ({len(ws.clusters(iteration))} clusters); --redo reclusters it")
            return report
        if _iteration_started(ws, iteration):
            raise InputError(f"iteration {iteration} already has annotations, alignments or decisions; it cannot be reclustered")
    pool = iteration_pool(ws, iteration)
    if not pool:
        raise InputError(f"iteration {iteration}: no videos to cluster (run `every9d reconstruct` first, or nothing was skipped)")
    if grouping == "kmeans":
        if (k is None) == (budget is None):
            raise InputError("cluster: give exactly one of --k N or --budget N")
        k = int(k) if k is not None else k_for_budget(int(budget), len(pool))
        if not 1 <= k <= len(pool):
            raise InputError(f"--k {k}: expected 1..{len(pool)} (the iteration has {len(pool)} videos)")
    E = load_embeddings(ws, pool)
    if grouping == "category":
        cats = [ws.video(v).category for v in pool]
        labels = group_labels(cats)
        E_n = E / np.linalg.norm(E, axis=1, keepdims=True)
        cent = np.stack([E_n[labels == c].sum(0) for c in range(labels.max() + 1)])
        sim = np.sum(E_n * (cent / np.linalg.norm(cent, axis=1, keepdims=True))[labels], axis=1)
    else:
        kc = stage_configs(ws.config)["kmeans"]
        res = spherical_kmeans(E, k, dataclasses.replace(kc, seed=kc.seed + seed))
        labels, sim = res.labels, res.similarity
    refs = select_references(E, labels, reference, seed=seed)
    ws.write_clustering(
        iteration, pool, labels, sim, {c: pool[i] for c, i in refs.items()},
        {"k": int(labels.max() + 1), "budget": budget, "grouping": grouping, "reference_method": reference, "seed": seed},
    )
    report.done = len(pool)
    report.notes.append(f"{len(refs)} clusters over {len(pool)} videos; {len(refs)} references to annotate")
    return report


# ---------------------------------------------------------------------------------------------
# annotate


def pending_references(ws: Workspace, iteration: int | None = None) -> list[dict]:
    """References of the iteration that have neither an annotation nor a decision:
    [{"video_id", "cluster", "category"}] (what `every9d references --json` prints)."""
    iteration = iteration or ws.current_iteration()
    if iteration is None:
        return []
    decided = ws.decisions(iteration)
    out = []
    for c in ws.clusters(iteration):
        ann = ws.annotation(c.reference_video)
        # an annotation from an earlier iteration (a reference skipped by its verifier) does not count
        if (ann is None or ann.iteration != iteration) and c.reference_video not in decided:
            out.append({"video_id": c.reference_video, "cluster": c.cluster, "category": c.category})
    return out


def _load_recon(ws: Workspace, video_id: str):
    from every9d.reconstruction.types import ObjectReconstruction

    return ObjectReconstruction.load(ws.video_dir(video_id) / ws.artifacts("reconstruct", video_id)["recon"])


def save_poses(path: Path, frame_numbers, world_from_obj: Similarity, extent, cameras, extra: dict | None = None) -> None:
    """Per-frame 9D poses of one video: cam_from_obj = cam_from_world @ world_from_obj, atomically."""
    from every9d.geometry import Pose9D

    poses = [Pose9D.from_transforms(c.cam_from_world, world_from_obj, extent) for c in cameras]
    arrays = {
        "frame_numbers": np.asarray(frame_numbers, np.int64),
        "R": np.stack([p.R for p in poses]) if poses else np.zeros((0, 3, 3)),
        "t": np.stack([p.t for p in poses]) if poses else np.zeros((0, 3)),
        "extent": np.asarray(extent, np.float64),
        "world_from_obj": world_from_obj.matrix,
    }
    for k, v in (extra or {}).items():
        arrays[k] = v
    atomic_write(path, lambda tmp: np.savez(tmp, **arrays))


def load_poses(path: Path) -> dict:
    """frame_numbers (F,), R (F, 3, 3) cam_from_obj, t (F, 3), extent (3,), world_from_obj (4, 4), ..."""
    try:
        with np.load(path, allow_pickle=False) as d:
            return {k: d[k] for k in d.files}
    except OSError as exc:
        raise InputError(f"{path}: pose file missing or unreadable ({exc})") from exc


def annotate_reference(ws: Workspace, video_id: str, world_from_obj: Similarity, extent, who: str, source: str) -> None:
    """Record a reference's annotation; the reference is accepted with it (its poses = the annotation
    in each of its frames). World frame: the reference's reconstruction."""
    iteration = ws.current_iteration()
    if iteration is None or video_id not in ws.references(iteration):
        raise InputError(f"video '{video_id}' is not a reference of the current iteration ({iteration})")
    if ws.decisions(iteration).get(video_id, ("",))[0] in ("filter", "skip"):
        raise InputError(f"reference '{video_id}' was already {ws.decisions(iteration)[video_id][0]}ed in iteration {iteration}")
    world_from_obj = world_from_obj.renamed(dst="world", src="obj")
    if abs(world_from_obj.scale - 1) > 1e-6:
        raise InputError(f"annotation of '{video_id}': world_from_obj must be rigid (scale 1), got scale {world_from_obj.scale:.4g}")
    extent = np.asarray(extent, dtype=np.float64).reshape(-1)
    if extent.shape != (3,) or not np.all(np.isfinite(extent)) or np.any(extent <= 0):
        raise InputError(f"annotation of '{video_id}': extent must be 3 positive numbers, got {extent.tolist()}")
    recon = _load_recon(ws, video_id)
    name = artifact_name("poses-reference", {"T": world_from_obj.matrix.round(12).tolist(), "extent": extent.round(12).tolist()}, "npz")
    save_poses(ws.video_dir(video_id) / name, recon.frame_numbers, world_from_obj, extent, recon.cameras)
    with ws.transaction():
        ws.write_annotation(iteration, video_id, world_from_obj, extent, who, source)
        ws.write_alignment(iteration, video_id, video_id, True, "reference", Similarity(), {}, 1.0, name)
        ws.write_pose(iteration, video_id, world_from_obj, extent, len(recon.frame_numbers), name)
        ws.set_status("align", iteration, video_id, "done", None, {"poses": name})
        ws.write_decision(iteration, video_id, "accept", "reference (annotated)", who)


def _jsonl(path: Path) -> list[tuple[int, dict]]:
    """(line number, object) for every non-empty line; a malformed line is an error naming file:line."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc})") from exc
    out = []
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}:{i}: not valid JSON ({exc.msg})") from exc
        if not isinstance(obj, dict):
            raise InputError(f"{path}:{i}: expected a JSON object, got {type(obj).__name__}")
        out.append((i, obj))
    return out


def parse_annotation(obj: dict, where: str) -> tuple[str, Similarity, np.ndarray]:
    """{"video_id", "R" (3x3 world_from_obj, columns LEFT/BACK/TOP), "t" (3), "extent" (3)}."""
    for key in ("video_id", "R", "t", "extent"):
        if key not in obj:
            raise InputError(f"{where}: missing key {key!r} (expected video_id, R, t, extent)")
    if not isinstance(obj["video_id"], str) or not obj["video_id"]:
        raise InputError(f"{where}: video_id must be a non-empty string, got {obj['video_id']!r}")
    R = check_rotation(_array(obj["R"], (3, 3), f"{where}: R"), what=f"{where}: R")
    t = _array(obj["t"], (3,), f"{where}: t")
    extent = _array(obj["extent"], (3,), f"{where}: extent")
    if np.any(extent <= 0):
        raise InputError(f"{where}: extent must be positive, got {extent.tolist()}")
    return obj["video_id"], Similarity(R, t, 1.0, dst="world", src="obj"), extent


def _array(value, shape, what: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected numbers of shape {shape}, got {value!r}") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise InputError(f"{what}: expected finite numbers of shape {shape}, got shape {a.shape}")
    return a


def import_annotations(ws: Workspace, path: str | Path, who: str = "annotator") -> tuple[int, list[str]]:
    """Apply an annotations JSONL file (every line is validated before anything is written).
    Returns (number applied, notes about lines that were skipped)."""
    path = Path(path)
    parsed = [(i, *parse_annotation(obj, f"{path}:{i}")) for i, obj in _jsonl(path)]
    pending = {r["video_id"] for r in pending_references(ws)}
    applied, notes = 0, []
    for i, vid, T, extent in parsed:
        if vid not in pending:
            why = "already annotated" if ws.annotation(vid) is not None else "not a reference awaiting annotation"
            notes.append(f"{path}:{i}: skipped '{vid}' ({why})")
            continue
        annotate_reference(ws, vid, T, extent, who, f"file:{path.name}")
        pending.discard(vid)
        applied += 1
    return applied, notes


# ---------------------------------------------------------------------------------------------
# align


def align_task(task: dict) -> dict:
    """Worker: align src to ref, propagate the reference annotation, save per-frame poses (cached)."""
    from every9d.alignment.align import align
    from every9d.alignment.propagate import propagate
    from every9d.features.surface import FeaturedSurface
    from every9d.reconstruction.types import ObjectReconstruction

    vdir = Path(task["video_dir"])
    path = vdir / task["artifact"]
    if not path.exists():
        src = FeaturedSurface.load(task["src_surface"])
        ref = FeaturedSurface.load(task["ref_surface"])
        a = align(src, ref, task["config"])
        extra = {"ok": np.array(bool(a.ok)), "reason": np.array(a.reason or ""), "confidence": np.array(float(a.confidence)),
                 "scores": np.array(json.dumps(_scores(a))),
                 "ref_from_src": a.ref_from_src.matrix if a.ref_from_src is not None else np.zeros((0, 4, 4))}
        if a.ok:
            recon = ObjectReconstruction.load(task["src_recon"])
            ref_T = Similarity.from_matrix(np.asarray(task["ref_world_from_obj"]), dst="world", src="obj")
            prop = propagate(src, recon.cameras, a, ref_T)
            save_poses(path, recon.frame_numbers, prop.world_from_obj, prop.extent, recon.cameras, extra)
        else:
            atomic_write(path, lambda tmp: np.savez(tmp, **extra))
    d = load_poses(path)
    out = {"ok": bool(d["ok"]), "reason": str(d["reason"]), "confidence": float(d["confidence"]),
           "scores": json.loads(str(d["scores"])), "artifact": task["artifact"]}
    if out["ok"]:
        out.update(ref_from_src=d["ref_from_src"].tolist(), world_from_obj=d["world_from_obj"].tolist(),
                   extent=d["extent"].tolist(), n_frames=len(d["frame_numbers"]))
    return out


def _scores(a) -> dict:
    keys = ("total", "geo", "app", "inlier_fraction", "cycle_fraction", "mean_cycle_weight", "margin", "n_hypotheses")
    out = {}
    for k in keys:
        v = getattr(a, k, None)
        if v is not None and np.isfinite(v):
            out[k] = float(v)
    return out


def run_align(ws: Workspace, executor=None, progress: bool = False, retry_failed: bool = False) -> StageReport:
    """Stage 4 for every video of the current iteration whose reference is annotated."""
    iteration = ws.current_iteration()
    if iteration is None or not ws.clusters(iteration):
        raise InputError("align: nothing is clustered yet (run `every9d cluster`)")
    report = StageReport("align", iteration)
    ac = stage_configs(ws.config)["alignment"]
    rows = ws.stage_rows("align", iteration)
    decided = ws.decisions(iteration)
    refs = ws.references(iteration)
    waiting, tasks = 0, []
    orphans = []
    for vid in ws.assignments(iteration):
        if vid in refs or vid in decided:
            continue
        status = rows.get(vid, ("pending",))[0]
        if status == "done" or (status == "failed" and not retry_failed):
            report.already += status == "done"
            continue
        ref = ws.reference_of(iteration, vid)
        ann = ws.annotation(ref)
        if ann is None or ann.iteration != iteration:
            if decided.get(ref, ("",))[0] in ("filter", "skip"):
                orphans.append((vid, ref, decided[ref][0]))
            else:
                waiting += 1
            continue
        src_art, ref_art = ws.artifacts("reconstruct", vid), ws.artifacts("reconstruct", ref)
        key = {"alignment": ac, "src": src_art["surface"], "ref": ref, "ref_surface": ref_art["surface"],
               "annotation": ann.world_from_obj.matrix.round(12).tolist(), "extent": np.round(ann.extent, 12).tolist()}
        tasks.append({
            "video_id": vid, "reference": ref, "video_dir": str(ws.video_dir(vid)), "artifact": artifact_name("align", key, "npz"),
            "src_surface": str(ws.video_dir(vid) / src_art["surface"]), "ref_surface": str(ws.video_dir(ref) / ref_art["surface"]),
            "src_recon": str(ws.video_dir(vid) / src_art["recon"]), "ref_world_from_obj": ann.world_from_obj.matrix.tolist(),
            "config": ac,
        })
    if orphans:
        with ws.transaction():
            for vid, ref, what in orphans:
                ws.write_decision(iteration, vid, "skip", f"reference {ref} was {what}ed", "pipeline")
        report.notes.append(f"{len(orphans)} videos skipped: their reference was filtered or skipped")
    if waiting:
        report.notes.append(f"{waiting} videos wait for their reference's annotation (`every9d references`)")

    def record(out: Outcome) -> None:
        t, vid = out.task, out.task["video_id"]
        if not out.ok:
            ws.set_status("align", iteration, vid, "failed", out.error)
            return
        v = out.value
        T = Similarity.from_matrix(np.asarray(v["ref_from_src"])) if v["ok"] else None
        ws.write_alignment(iteration, vid, t["reference"], v["ok"], v["reason"] or None, T, v["scores"], v["confidence"], v["artifact"])
        if v["ok"]:
            ws.write_pose(iteration, vid, Similarity.from_matrix(np.asarray(v["world_from_obj"])), v["extent"], v["n_frames"], v["artifact"])
        ws.set_status("align", iteration, vid, "done", None, {"poses": v["artifact"]})

    _drive(ws, "align", align_task, tasks, record, executor, progress, report)
    return report


# ---------------------------------------------------------------------------------------------
# verify


def pending_verification(ws: Workspace, iteration: int | None = None) -> list[str]:
    """Videos of the iteration with an alignment attempt (done or failed) and no decision yet, in
    verification order: most confident alignment first (a verifier accepts long runs of those at a
    glance), failed alignments last; ties by video id."""
    return [row["video_id"] for row in verification_queue(ws, iteration)]


def verification_queue(ws: Workspace, iteration: int | None = None) -> list[dict]:
    """`pending_verification` with each video's alignment: {"video_id", "reference", "ok",
    "confidence", "reason"}."""
    iteration = iteration or ws.current_iteration()
    if iteration is None:
        return []
    decided = ws.decisions(iteration)
    rows = ws.stage_rows("align", iteration)
    queue = []
    for v in ws.assignments(iteration):
        if v in decided or rows.get(v, ("pending",))[0] not in ("done", "failed"):
            continue
        a = ws.alignment(iteration, v) or {}
        ok = bool(a.get("ok", False)) and ws.pose(iteration, v) is not None
        conf = a.get("confidence")
        queue.append({"video_id": v, "reference": a.get("reference"), "ok": ok,
                      "confidence": None if conf is None else float(conf), "reason": a.get("reason")})
    queue.sort(key=lambda r: (not r["ok"], -(r["confidence"] if r["confidence"] is not None else -1.0), r["video_id"]))
    return queue


def decide(ws: Workspace, video_id: str, decision: str, reason: str | None, who: str) -> str | None:
    """Record a verification decision; returns None, or why the decision was not applicable."""
    if decision not in DECISIONS:
        raise InputError(f"decision for '{video_id}': expected one of {', '.join(DECISIONS)}, got {decision!r}")
    iteration = ws.current_iteration()
    if iteration is None or video_id not in ws.assignments(iteration):
        return f"'{video_id}' is not part of the current iteration ({iteration})"
    status = ws.stage_rows("align", iteration).get(video_id, ("pending",))[0]
    if status == "pending":
        return f"'{video_id}' has no alignment yet"
    if decision == "accept" and ws.pose(iteration, video_id) is None:
        return f"'{video_id}' has no propagated pose to accept (alignment failed: {_align_problem(ws, iteration, video_id)})"
    with ws.transaction():
        ws.write_decision(iteration, video_id, decision, reason, who)
    return None


def _align_problem(ws: Workspace, iteration: int, video_id: str) -> str:
    a = ws.alignment(iteration, video_id)
    if a is not None:
        return a["reason"] or "not ok"
    return ws.stage_rows("align", iteration).get(video_id, ("", "unknown"))[1] or "unknown"


def import_decisions(ws: Workspace, path: str | Path, who: str = "verifier") -> tuple[int, list[str]]:
    """Apply a decisions JSONL file {"video_id", "decision", "reason"?} (validated first).
    Returns (number applied, notes about lines skipped, e.g. videos without an alignment yet)."""
    path = Path(path)
    parsed = []
    for i, obj in _jsonl(path):
        where = f"{path}:{i}"
        for key in ("video_id", "decision"):
            if key not in obj:
                raise InputError(f"{where}: missing key {key!r} (expected video_id, decision, reason?)")
        if obj["decision"] not in DECISIONS:
            raise InputError(f"{where}: decision must be one of {', '.join(DECISIONS)}, got {obj['decision']!r}")
        reason = obj.get("reason")
        if reason is not None and not isinstance(reason, str):
            raise InputError(f"{where}: reason must be a string, got {reason!r}")
        parsed.append((i, str(obj["video_id"]), obj["decision"], reason))
    applied, notes = 0, []
    for i, vid, decision, reason in parsed:
        problem = decide(ws, vid, decision, reason, who)
        if problem:
            notes.append(f"{path}:{i}: skipped: {problem}")
        else:
            applied += 1
    return applied, notes
