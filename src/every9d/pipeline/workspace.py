"""The pipeline workspace: one SQLite database (WAL mode) plus per-video artifact files.

Layout of a workspace directory WS:

    WS/workspace.sqlite        videos, per-stage status, iterations, clusters, annotations,
                               alignments, propagated-pose summaries, verification decisions
    WS/videos/<safe id>/       large arrays, one folder per video, written atomically and keyed by
                               the producing stage's config (see `every9d.cache`):
                               recon-<key>.npz, surface-<key>.npz, embedding-<key>.npy,
                               align-<key>.npz (ref_from_src + per-frame propagated poses)

The artifact root may be shared between workspaces (`artifacts=` at creation), so that variants of
an experiment on the same data reuse each other's reconstructions and features.

Only the driver process writes the database, one transaction per finished item, after the item's
artifacts are on disk: a process killed at any point leaves either the item fully recorded or not
at all, and a rerun picks up exactly the items that are not `done`.

Transforms are stored as 4x4 JSON matrices (`Similarity.matrix`), extents as JSON lists.
"""

from __future__ import annotations

import hashlib
import json
import re
import sqlite3
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from every9d.errors import InputError
from every9d.geometry import Similarity

DB_NAME = "workspace.sqlite"
STATUSES = ("pending", "done", "failed")
DECISIONS = ("accept", "skip", "filter")
PER_VIDEO_STAGES = ("reconstruct",)
ITERATION_STAGES = ("align",)

# Version 1: the first released layout. Kept verbatim so that the migration path is tested.
SCHEMA_V1 = """
CREATE TABLE schema_version (version INTEGER NOT NULL);
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE videos (
    video_id TEXT PRIMARY KEY, category TEXT NOT NULL, source TEXT NOT NULL, format TEXT NOT NULL,
    n_frames INTEGER, added_at TEXT NOT NULL);
CREATE TABLE stage_status (
    stage TEXT NOT NULL, iteration INTEGER NOT NULL, video_id TEXT NOT NULL REFERENCES videos(video_id),
    status TEXT NOT NULL CHECK (status IN ('pending', 'done', 'failed')), error TEXT,
    artifacts TEXT, updated_at TEXT NOT NULL, PRIMARY KEY (stage, iteration, video_id));
CREATE TABLE iterations (
    iteration INTEGER PRIMARY KEY, status TEXT NOT NULL CHECK (status IN ('open', 'closed')),
    k INTEGER, budget INTEGER, grouping TEXT, reference_method TEXT, seed INTEGER,
    started_at TEXT NOT NULL, closed_at TEXT);
CREATE TABLE clusters (
    iteration INTEGER NOT NULL REFERENCES iterations(iteration), cluster INTEGER NOT NULL,
    reference_video TEXT NOT NULL REFERENCES videos(video_id), size INTEGER NOT NULL,
    PRIMARY KEY (iteration, cluster));
CREATE TABLE assignments (
    iteration INTEGER NOT NULL, video_id TEXT NOT NULL REFERENCES videos(video_id),
    cluster INTEGER NOT NULL, similarity REAL, PRIMARY KEY (iteration, video_id));
CREATE TABLE reference_annotations (
    video_id TEXT PRIMARY KEY REFERENCES videos(video_id), iteration INTEGER NOT NULL,
    world_from_obj TEXT NOT NULL, extent TEXT NOT NULL, source TEXT NOT NULL, annotated_at TEXT NOT NULL);
CREATE TABLE alignments (
    iteration INTEGER NOT NULL, video_id TEXT NOT NULL REFERENCES videos(video_id),
    reference_video TEXT NOT NULL, ok INTEGER NOT NULL, reason TEXT, ref_from_src TEXT,
    scores TEXT, artifact TEXT, created_at TEXT NOT NULL, PRIMARY KEY (iteration, video_id));
CREATE TABLE decisions (
    iteration INTEGER NOT NULL, video_id TEXT NOT NULL REFERENCES videos(video_id),
    decision TEXT NOT NULL CHECK (decision IN ('accept', 'skip', 'filter')), reason TEXT,
    decided_at TEXT NOT NULL, PRIMARY KEY (iteration, video_id));
"""


def _exec_script(db: sqlite3.Connection, sql: str) -> None:
    """Run ';'-separated statements one by one (executescript would commit an open transaction)."""
    for stmt in sql.split(";"):
        if stmt.strip():
            db.execute(stmt)


def _migrate_1_to_2(db: sqlite3.Connection) -> None:
    # v2: alignment confidence as its own column (it was buried in `scores`), who decided, who annotated.
    db.execute("ALTER TABLE alignments ADD COLUMN confidence REAL")
    for (vid, it, scores) in db.execute("SELECT video_id, iteration, scores FROM alignments").fetchall():
        conf = (json.loads(scores) if scores else {}).get("confidence")
        if conf is not None:
            db.execute("UPDATE alignments SET confidence = ? WHERE video_id = ? AND iteration = ?", (conf, vid, it))
    db.execute("ALTER TABLE decisions ADD COLUMN who TEXT NOT NULL DEFAULT 'unknown'")
    db.execute("ALTER TABLE reference_annotations ADD COLUMN who TEXT NOT NULL DEFAULT 'unknown'")


def _migrate_2_to_3(db: sqlite3.Connection) -> None:
    # v3: propagated-pose summaries get their own table (export and status read them without the npz).
    _exec_script(
        db,
        """
        CREATE TABLE poses (
            iteration INTEGER NOT NULL, video_id TEXT NOT NULL REFERENCES videos(video_id),
            world_from_obj TEXT NOT NULL, extent TEXT NOT NULL, n_frames INTEGER NOT NULL,
            artifact TEXT NOT NULL, PRIMARY KEY (iteration, video_id));
        CREATE INDEX decisions_by_video ON decisions(video_id);
        CREATE INDEX assignments_by_cluster ON assignments(iteration, cluster);
        """
    )


MIGRATIONS = {1: _migrate_1_to_2, 2: _migrate_2_to_3}
SCHEMA_VERSION = 3


def now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def safe_id(video_id: str) -> str:
    """A file-system-safe folder name for a video id (readable part + short hash: no collisions)."""
    readable = re.sub(r"[^A-Za-z0-9_-]+", "_", video_id).strip("_")[:80] or "video"
    return f"{readable}-{hashlib.sha1(video_id.encode()).hexdigest()[:8]}"


def matrix_json(T: Similarity) -> str:
    return json.dumps(np.round(T.matrix, 12).tolist())


def similarity_from_json(text: str, dst: str = "", src: str = "") -> Similarity:
    return Similarity.from_matrix(np.asarray(json.loads(text), dtype=np.float64), dst=dst, src=src)


@dataclass(frozen=True)
class Video:
    video_id: str
    category: str
    source: str
    format: str
    n_frames: int | None


@dataclass(frozen=True)
class Cluster:
    iteration: int
    cluster: int
    reference_video: str
    size: int
    category: str = ""


@dataclass(frozen=True)
class Annotation:
    """A reference annotation: `world_from_obj` (rigid, in the reference's reconstruction world) and extent (3,)."""

    video_id: str
    iteration: int
    world_from_obj: Similarity
    extent: np.ndarray
    who: str
    source: str


class Workspace:
    """An open workspace; use `Workspace.create` or `Workspace.open`. Not shared between processes:
    workers compute, the driver that owns the Workspace records."""

    def __init__(self, path: Path, db: sqlite3.Connection):
        self.path = Path(path)
        self.db = db

    # ---- opening ---------------------------------------------------------------------------
    @staticmethod
    def _connect(db_path: Path) -> sqlite3.Connection:
        db = sqlite3.connect(str(db_path), timeout=30.0, isolation_level=None)  # explicit transactions
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: durable against process kills
        db.execute("PRAGMA foreign_keys=ON")
        return db

    @classmethod
    def create(
        cls,
        path: str | Path,
        data_root: str | Path,
        fmt: str,
        config: dict | None = None,
        artifacts: str | Path | None = None,
    ) -> "Workspace":
        """Create (or reopen, if it already exists with the same data and format) a workspace."""
        path = Path(path)
        db_path = path / DB_NAME
        data_root = Path(data_root).resolve()
        if db_path.exists():
            ws = cls.open(path)
            if ws.meta("data_root") != str(data_root) or ws.meta("format") != fmt:
                raise InputError(
                    f"{db_path}: workspace already exists for data {ws.meta('data_root')} "
                    f"(format {ws.meta('format')}), not {data_root} ({fmt})"
                )
            if config is not None and config != ws.config:
                raise InputError(f"{db_path}: workspace already exists with a different --config; use a new workspace")
            return ws
        path.mkdir(parents=True, exist_ok=True)
        db = cls._connect(db_path)
        ws = cls(path, db)
        with ws.transaction():
            _exec_script(db, SCHEMA_V1)
            db.execute("INSERT INTO schema_version VALUES (1)")
            ws._migrate()
            ws._set_meta("data_root", str(data_root))
            ws._set_meta("format", fmt)
            ws._set_meta("config", json.dumps(config or {}, sort_keys=True))
            ws._set_meta("artifacts", str(Path(artifacts).resolve()) if artifacts else "")
            ws._set_meta("created_at", now())
        return ws

    @classmethod
    def open(cls, path: str | Path) -> "Workspace":
        db_path = Path(path) / DB_NAME
        if not db_path.exists():
            raise InputError(f"{path}: not an every9d workspace (no {DB_NAME}); create one with `every9d init`")
        db = cls._connect(db_path)
        ws = cls(Path(path), db)
        try:
            version = ws.schema_version()
        except sqlite3.DatabaseError as exc:
            raise InputError(f"{db_path}: not a readable workspace database ({exc})") from exc
        if version > SCHEMA_VERSION:
            raise InputError(f"{db_path}: schema version {version} is newer than this every9d ({SCHEMA_VERSION}); upgrade every9d")
        if version < SCHEMA_VERSION:
            with ws.transaction():
                ws._migrate()
        return ws

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> "Workspace":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def schema_version(self) -> int:
        return int(self.db.execute("SELECT version FROM schema_version").fetchone()[0])

    def _migrate(self) -> None:
        v = self.schema_version()
        while v < SCHEMA_VERSION:
            MIGRATIONS[v](self.db)
            v += 1
            self.db.execute("UPDATE schema_version SET version = ?", (v,))

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """BEGIN IMMEDIATE ... COMMIT (ROLLBACK on error); nested uses join the outer transaction."""
        if self.db.in_transaction:
            yield self.db
            return
        self.db.execute("BEGIN IMMEDIATE")
        try:
            yield self.db
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        self.db.execute("COMMIT")

    # ---- meta / paths ------------------------------------------------------------------------
    def meta(self, key: str, default: str | None = None) -> str | None:
        row = self.db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return default if row is None else row[0]

    def _set_meta(self, key: str, value: str) -> None:
        self.db.execute("INSERT INTO meta(key, value) VALUES (?, ?) ON CONFLICT(key) DO UPDATE SET value = excluded.value", (key, value))

    @property
    def data_root(self) -> Path:
        return Path(self.meta("data_root"))

    @property
    def format(self) -> str:
        return self.meta("format")

    @property
    def config(self) -> dict:
        return json.loads(self.meta("config", "{}"))

    @property
    def artifact_root(self) -> Path:
        shared = self.meta("artifacts") or ""
        return Path(shared) if shared else self.path / "videos"

    def video_dir(self, video_id: str) -> Path:
        return self.artifact_root / safe_id(video_id)

    # ---- videos ------------------------------------------------------------------------------
    def add_video(self, video_id: str, category: str, source: str, n_frames: int | None) -> bool:
        """Register a video; returns False if it was already there (init is rerunnable)."""
        cur = self.db.execute(
            "INSERT OR IGNORE INTO videos(video_id, category, source, format, n_frames, added_at) VALUES (?, ?, ?, ?, ?, ?)",
            (video_id, category, source, self.format, n_frames, now()),
        )
        return cur.rowcount == 1

    def videos(self) -> list[Video]:
        rows = self.db.execute("SELECT video_id, category, source, format, n_frames FROM videos ORDER BY video_id")
        return [Video(*r) for r in rows]

    def video(self, video_id: str) -> Video:
        r = self.db.execute("SELECT video_id, category, source, format, n_frames FROM videos WHERE video_id = ?", (video_id,)).fetchone()
        if r is None:
            raise InputError(f"video '{video_id}' is not in workspace {self.path}")
        return Video(*r)

    def has_video(self, video_id: str) -> bool:
        return self.db.execute("SELECT 1 FROM videos WHERE video_id = ?", (video_id,)).fetchone() is not None

    # ---- stage status ------------------------------------------------------------------------
    def set_status(
        self, stage: str, iteration: int, video_id: str, status: str, error: str | None = None, artifacts: dict | None = None
    ) -> None:
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
        self.db.execute(
            "INSERT INTO stage_status(stage, iteration, video_id, status, error, artifacts, updated_at) VALUES (?, ?, ?, ?, ?, ?, ?) "
            "ON CONFLICT(stage, iteration, video_id) DO UPDATE SET status = excluded.status, error = excluded.error, "
            "artifacts = excluded.artifacts, updated_at = excluded.updated_at",
            (stage, iteration, video_id, status, error, json.dumps(artifacts) if artifacts is not None else None, now()),
        )

    def stage_rows(self, stage: str, iteration: int = 0) -> dict[str, tuple[str, str | None, dict | None]]:
        """video_id -> (status, error, artifacts) for one stage (and iteration)."""
        rows = self.db.execute(
            "SELECT video_id, status, error, artifacts FROM stage_status WHERE stage = ? AND iteration = ?", (stage, iteration)
        )
        return {v: (s, e, json.loads(a) if a else None) for v, s, e, a in rows}

    def done_videos(self, stage: str, iteration: int = 0) -> list[str]:
        rows = self.db.execute(
            "SELECT video_id FROM stage_status WHERE stage = ? AND iteration = ? AND status = 'done' ORDER BY video_id", (stage, iteration)
        )
        return [r[0] for r in rows]

    def artifacts(self, stage: str, video_id: str, iteration: int = 0) -> dict:
        row = self.db.execute(
            "SELECT status, artifacts FROM stage_status WHERE stage = ? AND iteration = ? AND video_id = ?", (stage, iteration, video_id)
        ).fetchone()
        if row is None or row[0] != "done":
            raise InputError(f"video '{video_id}': stage {stage} is not done in workspace {self.path}")
        return json.loads(row[1]) if row[1] else {}

    # ---- iterations and clusters -------------------------------------------------------------
    def current_iteration(self) -> int | None:
        row = self.db.execute("SELECT MAX(iteration) FROM iterations").fetchone()
        return None if row[0] is None else int(row[0])

    def iteration_info(self, iteration: int) -> dict:
        row = self.db.execute(
            "SELECT iteration, status, k, budget, grouping, reference_method, seed, started_at, closed_at FROM iterations WHERE iteration = ?",
            (iteration,),
        ).fetchone()
        if row is None:
            raise InputError(f"workspace {self.path} has no iteration {iteration}")
        keys = ("iteration", "status", "k", "budget", "grouping", "reference_method", "seed", "started_at", "closed_at")
        return dict(zip(keys, row))

    def iterations(self) -> list[int]:
        return [r[0] for r in self.db.execute("SELECT iteration FROM iterations ORDER BY iteration")]

    def open_iteration(self, iteration: int) -> None:
        self.db.execute("INSERT OR IGNORE INTO iterations(iteration, status, started_at) VALUES (?, 'open', ?)", (iteration, now()))

    def close_iteration(self, iteration: int) -> None:
        self.db.execute("UPDATE iterations SET status = 'closed', closed_at = ? WHERE iteration = ?", (now(), iteration))

    def write_clustering(
        self,
        iteration: int,
        video_ids: list[str],
        labels: np.ndarray,
        similarity: np.ndarray,
        references: dict[int, str],
        params: dict,
    ) -> None:
        """Record one iteration's clusters, assignments and references in a single transaction."""
        labels = np.asarray(labels)
        with self.transaction():
            self.open_iteration(iteration)
            self.db.execute(
                "UPDATE iterations SET k = ?, budget = ?, grouping = ?, reference_method = ?, seed = ? WHERE iteration = ?",
                (params.get("k"), params.get("budget"), params.get("grouping"), params.get("reference_method"), params.get("seed"), iteration),
            )
            self.db.execute("DELETE FROM assignments WHERE iteration = ?", (iteration,))
            self.db.execute("DELETE FROM clusters WHERE iteration = ?", (iteration,))
            self.db.executemany(
                "INSERT INTO assignments(iteration, video_id, cluster, similarity) VALUES (?, ?, ?, ?)",
                [(iteration, v, int(c), float(s)) for v, c, s in zip(video_ids, labels, similarity)],
            )
            sizes = np.bincount(labels.astype(int), minlength=max(references) + 1 if references else 0)
            self.db.executemany(
                "INSERT INTO clusters(iteration, cluster, reference_video, size) VALUES (?, ?, ?, ?)",
                [(iteration, int(c), ref, int(sizes[c])) for c, ref in sorted(references.items())],
            )

    def clusters(self, iteration: int) -> list[Cluster]:
        rows = self.db.execute(
            "SELECT c.iteration, c.cluster, c.reference_video, c.size, v.category FROM clusters c "
            "JOIN videos v ON v.video_id = c.reference_video WHERE c.iteration = ? ORDER BY c.cluster",
            (iteration,),
        )
        return [Cluster(*r) for r in rows]

    def assignments(self, iteration: int) -> dict[str, int]:
        rows = self.db.execute("SELECT video_id, cluster FROM assignments WHERE iteration = ? ORDER BY video_id", (iteration,))
        return {v: c for v, c in rows}

    def reference_of(self, iteration: int, video_id: str) -> str | None:
        row = self.db.execute(
            "SELECT c.reference_video FROM assignments a JOIN clusters c ON c.iteration = a.iteration AND c.cluster = a.cluster "
            "WHERE a.iteration = ? AND a.video_id = ?",
            (iteration, video_id),
        ).fetchone()
        return None if row is None else row[0]

    def references(self, iteration: int) -> set[str]:
        return {r[0] for r in self.db.execute("SELECT reference_video FROM clusters WHERE iteration = ?", (iteration,))}

    # ---- annotations -------------------------------------------------------------------------
    def annotation(self, video_id: str) -> Annotation | None:
        row = self.db.execute(
            "SELECT video_id, iteration, world_from_obj, extent, who, source FROM reference_annotations WHERE video_id = ?", (video_id,)
        ).fetchone()
        if row is None:
            return None
        vid, it, T, ext, who, source = row
        return Annotation(vid, it, similarity_from_json(T, dst="world", src="obj"), np.asarray(json.loads(ext)), who, source)

    def write_annotation(self, iteration: int, video_id: str, world_from_obj: Similarity, extent, who: str, source: str) -> None:
        self.db.execute(
            "INSERT INTO reference_annotations(video_id, iteration, world_from_obj, extent, source, annotated_at, who) "
            "VALUES (?, ?, ?, ?, ?, ?, ?) ON CONFLICT(video_id) DO UPDATE SET iteration = excluded.iteration, "
            "world_from_obj = excluded.world_from_obj, extent = excluded.extent, source = excluded.source, "
            "annotated_at = excluded.annotated_at, who = excluded.who",
            (video_id, iteration, matrix_json(world_from_obj), json.dumps(np.asarray(extent, float).tolist()), source, now(), who),
        )

    # ---- alignments and poses ----------------------------------------------------------------
    def write_alignment(
        self,
        iteration: int,
        video_id: str,
        reference: str,
        ok: bool,
        reason: str | None,
        ref_from_src: Similarity | None,
        scores: dict,
        confidence: float | None,
        artifact: str | None,
    ) -> None:
        self.db.execute(
            "INSERT INTO alignments(iteration, video_id, reference_video, ok, reason, ref_from_src, scores, artifact, created_at, confidence) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT(iteration, video_id) DO UPDATE SET reference_video = excluded.reference_video, "
            "ok = excluded.ok, reason = excluded.reason, ref_from_src = excluded.ref_from_src, scores = excluded.scores, "
            "artifact = excluded.artifact, created_at = excluded.created_at, confidence = excluded.confidence",
            (
                iteration, video_id, reference, int(bool(ok)), reason,
                None if ref_from_src is None else matrix_json(ref_from_src),
                json.dumps(scores, sort_keys=True), artifact, now(), confidence,
            ),
        )

    def alignment(self, iteration: int, video_id: str) -> dict | None:
        row = self.db.execute(
            "SELECT reference_video, ok, reason, ref_from_src, scores, confidence, artifact FROM alignments WHERE iteration = ? AND video_id = ?",
            (iteration, video_id),
        ).fetchone()
        if row is None:
            return None
        ref, ok, reason, T, scores, conf, artifact = row
        return {
            "reference": ref, "ok": bool(ok), "reason": reason,
            "ref_from_src": None if T is None else similarity_from_json(T, dst="ref_world", src="world"),
            "scores": json.loads(scores) if scores else {}, "confidence": conf, "artifact": artifact,
        }

    def write_pose(self, iteration: int, video_id: str, world_from_obj: Similarity, extent, n_frames: int, artifact: str) -> None:
        self.db.execute(
            "INSERT INTO poses(iteration, video_id, world_from_obj, extent, n_frames, artifact) VALUES (?, ?, ?, ?, ?, ?) "
            "ON CONFLICT(iteration, video_id) DO UPDATE SET world_from_obj = excluded.world_from_obj, extent = excluded.extent, "
            "n_frames = excluded.n_frames, artifact = excluded.artifact",
            (iteration, video_id, matrix_json(world_from_obj), json.dumps(np.asarray(extent, float).tolist()), int(n_frames), artifact),
        )

    def pose(self, iteration: int, video_id: str) -> dict | None:
        row = self.db.execute(
            "SELECT world_from_obj, extent, n_frames, artifact FROM poses WHERE iteration = ? AND video_id = ?", (iteration, video_id)
        ).fetchone()
        if row is None:
            return None
        T, ext, n, artifact = row
        return {"world_from_obj": similarity_from_json(T, dst="world", src="obj"), "extent": np.asarray(json.loads(ext)), "n_frames": n, "artifact": artifact}

    # ---- decisions ---------------------------------------------------------------------------
    def write_decision(self, iteration: int, video_id: str, decision: str, reason: str | None, who: str) -> None:
        if decision not in DECISIONS:
            raise InputError(f"decision for '{video_id}': expected one of {', '.join(DECISIONS)}, got {decision!r}")
        self.db.execute(
            "INSERT INTO decisions(iteration, video_id, decision, reason, decided_at, who) VALUES (?, ?, ?, ?, ?, ?) "
            "ON CONFLICT(iteration, video_id) DO UPDATE SET decision = excluded.decision, reason = excluded.reason, "
            "decided_at = excluded.decided_at, who = excluded.who",
            (iteration, video_id, decision, reason, now(), who),
        )

    def decisions(self, iteration: int) -> dict[str, tuple[str, str | None, str]]:
        rows = self.db.execute("SELECT video_id, decision, reason, who FROM decisions WHERE iteration = ?", (iteration,))
        return {v: (d, r, w) for v, d, r, w in rows}

    def final_decisions(self) -> dict[str, tuple[int, str]]:
        """video_id -> (iteration, decision) of each video's latest decision."""
        rows = self.db.execute(
            "SELECT video_id, iteration, decision FROM decisions d WHERE iteration = "
            "(SELECT MAX(iteration) FROM decisions d2 WHERE d2.video_id = d.video_id)"
        )
        return {v: (it, d) for v, it, d in rows}

    # ---- dumps for comparisons ---------------------------------------------------------------
    def dump(self, exclude_columns: Iterable[str] = ("added_at", "updated_at", "started_at", "closed_at", "annotated_at", "created_at", "decided_at")) -> dict[str, list[tuple]]:
        """All tables as sorted row lists, without time stamps (for comparing two runs)."""
        exclude = set(exclude_columns)
        out = {}
        tables = [r[0] for r in self.db.execute("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")]
        for t in tables:
            cols = [c[1] for c in self.db.execute(f"PRAGMA table_info({t})") if c[1] not in exclude]
            if t == "meta":
                rows = self.db.execute("SELECT key, value FROM meta WHERE key NOT IN ('created_at', 'data_root', 'artifacts')").fetchall()
            else:
                rows = self.db.execute(f"SELECT {', '.join(cols)} FROM {t}").fetchall()
            out[t] = sorted(rows, key=repr)
        return out
