"""The pipeline workspace: one SQLite database (WAL mode) plus per-video artifact files.

Layout of a workspace directory WS:

    WS/workspace.sqlite        videos, per-stage status, iterations, clusters, annotations,
                               alignments, propagated-pose summaries, verification decisions,
                               the browser tools' leases and the reviews of annotations
    WS/videos/<safe id>/       large arrays, one folder per video, written atomically and keyed by
                               the producing stage's config (see `every9d.cache`):
                               recon-<key>.npz, surface-<key>.npz, embedding-<key>.npy,
                               align-<key>.npz (ref_from_src + per-frame propagated poses)

The artifact root may be shared between workspaces (`artifacts=` at creation), so that variants of
an experiment on the same data reuse each other's reconstructions and features.

Only the driver process writes the database, one transaction per finished item, after the item's
artifacts are on disk: a process killed at any point leaves either the item fully recorded or not
at all, and a rerun picks up exactly the items that are not `done`.

`Workspace` is the only code that speaks SQL; it returns the typed records of
`every9d.pipeline.records`. Transforms are stored as JSON objects with their frames named
({"dst": "world:<video>", "src": "obj", "R", "t", "scale"}) and checked on write, extents as JSON
lists. Any SQLite error (a corrupt or foreign file, a read-only folder, a full disk) becomes one
`WorkspaceError` line naming the database file; a failed write rolls back and loses nothing committed.
"""

from __future__ import annotations

import hashlib
import json
import re
import sqlite3
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from every9d.errors import InputError
from every9d.geometry import OBJ, Similarity, world_frame
from every9d.pipeline.records import (
    DECISIONS,
    LEASE_TOOLS,
    POSE_KINDS,
    REVIEW_VERDICTS,
    STATUSES,
    AcceptedVideo,
    AlignmentRecord,
    Annotation,
    Cluster,
    Decision,
    IterationInfo,
    Lease,
    PoseRecord,
    QueueRow,
    Review,
    StageRow,
    Video,
    transform_from_json,
    transform_json,
)

DB_NAME = "workspace.sqlite"


class WorkspaceError(InputError):
    """The workspace database cannot be read or written (corrupt, foreign, read-only, disk full)."""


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
    for vid, it, scores in db.execute("SELECT video_id, iteration, scores FROM alignments").fetchall():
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
        """,
    )


def _migrate_3_to_4(db: sqlite3.Connection) -> None:
    # v4: transforms stored with their frames named; a pose says whether it is a reference annotation
    # (before: a fake identity alignment with reason "reference"); poses have no artifact file (per-frame
    # poses are the reconstruction's cameras composed with world_from_obj); annotations record seconds.
    def named(text: str, dst: str, src: str) -> str:
        T = Similarity.from_matrix(np.asarray(json.loads(text), dtype=np.float64), dst=dst, src=src)
        return transform_json(T)

    refs = {(it, v) for it, v in db.execute("SELECT iteration, video_id FROM alignments WHERE reason = 'reference'")}
    db.execute("DELETE FROM alignments WHERE reason = 'reference'")
    for it, v in refs:
        db.execute("DELETE FROM stage_status WHERE stage = 'align' AND iteration = ? AND video_id = ?", (it, v))
    for it, v, ref, T in db.execute(
        "SELECT iteration, video_id, reference_video, ref_from_src FROM alignments"
    ).fetchall():
        if T is not None:
            db.execute(
                "UPDATE alignments SET ref_from_src = ?, artifact = NULL WHERE iteration = ? AND video_id = ?",
                (named(T, world_frame(ref), world_frame(v)), it, v),
            )
    db.execute("ALTER TABLE reference_annotations ADD COLUMN seconds REAL")
    for v, T in db.execute("SELECT video_id, world_from_obj FROM reference_annotations").fetchall():
        db.execute(
            "UPDATE reference_annotations SET world_from_obj = ? WHERE video_id = ?", (named(T, world_frame(v), OBJ), v)
        )
    _exec_script(
        db,
        """
        CREATE TABLE poses_v4 (
            iteration INTEGER NOT NULL, video_id TEXT NOT NULL REFERENCES videos(video_id),
            kind TEXT NOT NULL CHECK (kind IN ('reference', 'aligned')),
            world_from_obj TEXT NOT NULL, extent TEXT NOT NULL, n_frames INTEGER NOT NULL,
            PRIMARY KEY (iteration, video_id))
        """,
    )
    for it, v, T, ext, n in db.execute(
        "SELECT iteration, video_id, world_from_obj, extent, n_frames FROM poses"
    ).fetchall():
        kind = "reference" if (it, v) in refs else "aligned"
        db.execute(
            "INSERT INTO poses_v4 VALUES (?, ?, ?, ?, ?, ?)", (it, v, kind, named(T, world_frame(v), OBJ), ext, n)
        )
    _exec_script(
        db,
        """
        DROP TABLE poses;
        ALTER TABLE poses_v4 RENAME TO poses;
        CREATE INDEX stage_status_by_stage ON stage_status(stage, iteration, status);
        CREATE INDEX decisions_by_iteration ON decisions(iteration, decision)
        """,
    )


def _migrate_4_to_5(db: sqlite3.Connection) -> None:
    # v5: what the browser tools need: leases of queue items (an item is shown to one page at a time
    # and comes back when that page's browser goes away), reviews of reference annotations (the
    # original and the reviewer's record, both kept), and the setting that alignment waits for a review.
    _exec_script(
        db,
        """
        CREATE TABLE leases (
            tool TEXT NOT NULL CHECK (tool IN ('annotate', 'review', 'verify')), iteration INTEGER NOT NULL,
            video_id TEXT NOT NULL REFERENCES videos(video_id), holder TEXT NOT NULL, who TEXT NOT NULL,
            expires_at REAL NOT NULL, PRIMARY KEY (tool, iteration, video_id));
        CREATE INDEX leases_by_holder ON leases(holder);
        CREATE TABLE annotation_reviews (
            video_id TEXT NOT NULL REFERENCES videos(video_id), iteration INTEGER NOT NULL,
            verdict TEXT NOT NULL CHECK (verdict IN ('confirm', 'correct')),
            original_world_from_obj TEXT NOT NULL, original_extent TEXT NOT NULL, original_who TEXT NOT NULL,
            original_source TEXT NOT NULL, original_seconds REAL, original_annotated_at TEXT NOT NULL,
            world_from_obj TEXT NOT NULL, extent TEXT NOT NULL, who TEXT NOT NULL, seconds REAL,
            reviewed_at TEXT NOT NULL, PRIMARY KEY (video_id, iteration));
        INSERT OR IGNORE INTO meta(key, value) VALUES ('review_required', '0')
        """,
    )


def _migrate_5_to_6(db: sqlite3.Connection) -> None:
    # v6: the cluster cycle checks of each alignment (NULL: not checked), read by the verification queue
    # without parsing any JSON.
    db.execute("ALTER TABLE alignments ADD COLUMN cycle_checks INTEGER")
    db.execute("ALTER TABLE alignments ADD COLUMN cycle_inconsistent INTEGER")
    db.execute("ALTER TABLE alignments ADD COLUMN cycle_flagged INTEGER")


def _migrate_6_to_7(db: sqlite3.Connection) -> None:
    # v7: the stored config overrides name renamed fields by their new names (`config.RENAMED`:
    # alignment.alpha is alignment.appearance_weight)
    from every9d.pipeline.config import migrate_overrides

    row = db.execute("SELECT value FROM meta WHERE key = 'config'").fetchone()
    if row and row[0]:
        migrated = json.dumps(migrate_overrides(json.loads(row[0])))
        db.execute("UPDATE meta SET value = ? WHERE key = 'config'", (migrated,))


MIGRATIONS = {
    1: _migrate_1_to_2,
    2: _migrate_2_to_3,
    3: _migrate_3_to_4,
    4: _migrate_4_to_5,
    5: _migrate_5_to_6,
    6: _migrate_6_to_7,
}
SCHEMA_VERSION = 7


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def safe_id(video_id: str) -> str:
    """A file-system-safe folder name for a video id (readable part + short hash: no collisions)."""
    readable = re.sub(r"[^A-Za-z0-9_-]+", "_", video_id).strip("_")[:80] or "video"
    return f"{readable}-{hashlib.sha1(video_id.encode()).hexdigest()[:8]}"


def _extent_json(extent: Any) -> str:
    e = np.asarray(extent, dtype=np.float64).reshape(-1)
    if e.shape != (3,) or not np.all(np.isfinite(e)):
        raise InputError(f"extent: expected 3 finite numbers, got {e.tolist()}")
    return json.dumps(e.tolist())


def _check_frames(T: Similarity, dst: str, src: str, what: str) -> None:
    if T.dst != dst or T.src != src:
        raise InputError(f"{what}: expected a transform {dst}_from_{src}, got {T.name}")


class Workspace:
    """An open workspace; use `Workspace.create` or `Workspace.open`. Not shared between processes:
    workers compute, the driver that owns the Workspace records."""

    def __init__(self, path: Path, db: sqlite3.Connection):
        self.path = Path(path)
        self.db = db
        self._artifact_root: Path | None = None  # set once at creation; read for every artifact path

    @property
    def db_path(self) -> Path:
        return self.path / DB_NAME

    # ---- opening ---------------------------------------------------------------------------
    @staticmethod
    def _connect(db_path: Path) -> sqlite3.Connection:
        try:
            db = sqlite3.connect(str(db_path), timeout=30.0, isolation_level=None)  # explicit transactions
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: durable against process kills
            db.execute("PRAGMA foreign_keys=ON")
        except sqlite3.Error as exc:
            raise WorkspaceError(f"{db_path}: cannot open the workspace database ({exc})") from exc
        return db

    @classmethod
    def create(
        cls,
        path: str | Path,
        data_root: str | Path,
        fmt: str,
        config: dict | None = None,
        artifacts: str | Path | None = None,
    ) -> Workspace:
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
        if path.exists() and not path.is_dir():
            raise InputError(f"{path}: exists and is not a directory (a workspace is a directory)")
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise WorkspaceError(f"{path}: cannot create the workspace directory ({exc.strerror or exc})") from exc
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
    def open(cls, path: str | Path) -> Workspace:
        path = Path(path)
        db_path = path / DB_NAME
        if not db_path.is_file():
            raise InputError(f"{path}: not an every9d workspace (no {DB_NAME}); create one with `every9d init`")
        db = cls._connect(db_path)
        ws = cls(path, db)
        try:
            tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            if "schema_version" not in tables or "meta" not in tables:
                raise WorkspaceError(
                    f"{db_path}: an SQLite file, but not an every9d workspace (no schema_version table)"
                )
            version = ws.schema_version()
        except sqlite3.DatabaseError as exc:
            db.close()
            raise WorkspaceError(f"{db_path}: not a readable workspace database ({exc})") from exc
        if version > SCHEMA_VERSION:
            raise WorkspaceError(
                f"{db_path}: schema version {version} is newer than this every9d ({SCHEMA_VERSION}); upgrade every9d"
            )
        if version < SCHEMA_VERSION:
            with ws.transaction():
                ws._migrate()
        return ws

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> Workspace:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def schema_version(self) -> int:
        return self._count("SELECT version FROM schema_version")

    def _migrate(self) -> None:
        v = self.schema_version()
        while v < SCHEMA_VERSION:
            MIGRATIONS[v](self.db)
            v += 1
            self.db.execute("UPDATE schema_version SET version = ?", (v,))

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """BEGIN IMMEDIATE ... COMMIT (ROLLBACK on error); nested uses join the outer transaction.
        An SQLite failure (disk full, read-only file, I/O error) rolls back and is a WorkspaceError."""
        if self.db.in_transaction:
            yield self.db
            return
        try:
            self.db.execute("BEGIN IMMEDIATE")
        except sqlite3.Error as exc:
            raise WorkspaceError(f"{self.db_path}: cannot write the workspace database ({exc})") from exc
        try:
            yield self.db
            self.db.execute("COMMIT")
        except BaseException as exc:
            if self.db.in_transaction:
                self.db.execute("ROLLBACK")
            if isinstance(exc, sqlite3.Error):
                raise WorkspaceError(f"{self.db_path}: write failed and was rolled back ({exc})") from exc
            raise

    def _rows(self, sql: str, params: tuple = ()) -> list[tuple]:
        try:
            return self.db.execute(sql, params).fetchall()
        except sqlite3.DatabaseError as exc:
            raise WorkspaceError(f"{self.db_path}: cannot read the workspace database ({exc})") from exc

    def _one(self, sql: str, params: tuple = ()) -> tuple | None:
        rows = self._rows(sql, params)
        return rows[0] if rows else None

    def _count(self, sql: str, params: tuple = ()) -> int:
        """The integer of a query that always returns one row (COUNT, the schema version)."""
        row = self._one(sql, params)
        if row is None:
            raise WorkspaceError(f"{self.db_path}: expected one row from: {sql}")
        return int(row[0])

    def _write(self, sql: str, params: tuple = ()) -> sqlite3.Cursor:
        """One statement inside `transaction()` (its errors become a WorkspaceError there)."""
        return self.db.execute(sql, params)

    # ---- meta / paths ------------------------------------------------------------------------
    def meta(self, key: str, default: str | None = None) -> str | None:
        row = self._one("SELECT value FROM meta WHERE key = ?", (key,))
        return default if row is None else row[0]

    def _set_meta(self, key: str, value: str) -> None:
        self._write(
            "INSERT INTO meta(key, value) VALUES (?, ?) ON CONFLICT(key) DO UPDATE SET value = excluded.value",
            (key, value),
        )

    @property
    def data_root(self) -> Path:
        return Path(self.meta("data_root") or "")

    @property
    def format(self) -> str:
        return self.meta("format") or ""

    @property
    def config(self) -> dict:
        """The config overrides given at `init` ({section: {field: value}})."""
        return json.loads(self.meta("config", "{}") or "{}")

    @property
    def artifact_root(self) -> Path:
        if self._artifact_root is None:
            shared = self.meta("artifacts") or ""
            self._artifact_root = Path(shared) if shared else self.path / "videos"
        return self._artifact_root

    def video_dir(self, video_id: str) -> Path:
        return self.artifact_root / safe_id(video_id)

    # ---- videos ------------------------------------------------------------------------------
    def add_video(self, video_id: str, category: str, source: str, n_frames: int | None) -> bool:
        """Register a video; returns False if it was already there (init is rerunnable)."""
        cur = self._write(
            "INSERT OR IGNORE INTO videos(video_id, category, source, format, n_frames, added_at) VALUES (?, ?, ?, ?, ?, ?)",
            (video_id, category, source, self.format, n_frames, now()),
        )
        return cur.rowcount == 1

    def videos(self) -> list[Video]:
        return [
            Video(*r)
            for r in self._rows("SELECT video_id, category, source, format, n_frames FROM videos ORDER BY video_id")
        ]

    def video_count(self) -> int:
        return self._count("SELECT COUNT(*) FROM videos")

    def video(self, video_id: str) -> Video:
        r = self._one("SELECT video_id, category, source, format, n_frames FROM videos WHERE video_id = ?", (video_id,))
        if r is None:
            raise InputError(f"video '{video_id}' is not in workspace {self.path}")
        return Video(*r)

    def has_video(self, video_id: str) -> bool:
        return self._one("SELECT 1 FROM videos WHERE video_id = ?", (video_id,)) is not None

    def categories(self) -> dict[str, str]:
        """video_id -> category of every video."""
        return dict(self._rows("SELECT video_id, category FROM videos"))

    # ---- stage status ------------------------------------------------------------------------
    def set_status(
        self,
        stage: str,
        iteration: int,
        video_id: str,
        status: str,
        error: str | None = None,
        artifacts: dict | None = None,
    ) -> None:
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
        self._write(
            "INSERT INTO stage_status(stage, iteration, video_id, status, error, artifacts, updated_at) VALUES (?, ?, ?, ?, ?, ?, ?) "
            "ON CONFLICT(stage, iteration, video_id) DO UPDATE SET status = excluded.status, error = excluded.error, "
            "artifacts = excluded.artifacts, updated_at = excluded.updated_at",
            (
                stage,
                iteration,
                video_id,
                status,
                error,
                json.dumps(artifacts) if artifacts is not None else None,
                now(),
            ),
        )

    def stage_rows(self, stage: str, iteration: int = 0) -> dict[str, StageRow]:
        """video_id -> StageRow for one stage (and iteration)."""
        rows = self._rows(
            "SELECT video_id, status, error, artifacts FROM stage_status WHERE stage = ? AND iteration = ?",
            (stage, iteration),
        )
        return {v: StageRow(v, s, e, json.loads(a) if a else {}) for v, s, e, a in rows}

    def stage_statuses(self, stage: str, iteration: int = 0) -> dict[str, tuple[str, str | None]]:
        """video_id -> (status, error) for one stage (and iteration), without parsing the artifacts."""
        rows = self._rows(
            "SELECT video_id, status, error FROM stage_status WHERE stage = ? AND iteration = ?", (stage, iteration)
        )
        return {v: (s, e) for v, s, e in rows}

    def stage_row(self, stage: str, video_id: str, iteration: int = 0) -> StageRow | None:
        r = self._one(
            "SELECT status, error, artifacts FROM stage_status WHERE stage = ? AND iteration = ? AND video_id = ?",
            (stage, iteration, video_id),
        )
        return None if r is None else StageRow(video_id, r[0], r[1], json.loads(r[2]) if r[2] else {})

    def stage_counts(self, stage: str, iteration: int = 0) -> dict[str, int]:
        """status -> number of videos, for one stage (and iteration)."""
        return dict(
            self._rows(
                "SELECT status, COUNT(*) FROM stage_status WHERE stage = ? AND iteration = ? GROUP BY status",
                (stage, iteration),
            )
        )

    def done_videos(self, stage: str, iteration: int = 0) -> list[str]:
        rows = self._rows(
            "SELECT video_id FROM stage_status WHERE stage = ? AND iteration = ? AND status = 'done' ORDER BY video_id",
            (stage, iteration),
        )
        return [r[0] for r in rows]

    def artifacts(self, stage: str, video_id: str, iteration: int = 0) -> dict:
        row = self.stage_row(stage, video_id, iteration)
        if row is None or not row.done:
            raise InputError(f"video '{video_id}': stage {stage} is not done in workspace {self.path}")
        return row.artifacts

    # ---- iterations and clusters -------------------------------------------------------------
    def current_iteration(self) -> int | None:
        row = self._one("SELECT MAX(iteration) FROM iterations")
        return None if row is None or row[0] is None else int(row[0])

    def iteration_info(self, iteration: int) -> IterationInfo:
        row = self._one(
            "SELECT iteration, status, k, budget, grouping, reference_method, seed, started_at, closed_at FROM iterations WHERE iteration = ?",
            (iteration,),
        )
        if row is None:
            raise InputError(f"workspace {self.path} has no iteration {iteration}")
        return IterationInfo(*row)

    def iterations(self) -> list[int]:
        return [r[0] for r in self._rows("SELECT iteration FROM iterations ORDER BY iteration")]

    def open_iteration(self, iteration: int) -> None:
        self._write(
            "INSERT OR IGNORE INTO iterations(iteration, status, started_at) VALUES (?, 'open', ?)", (iteration, now())
        )

    def close_iteration(self, iteration: int) -> None:
        self._write("UPDATE iterations SET status = 'closed', closed_at = ? WHERE iteration = ?", (now(), iteration))

    def iteration_started(self, iteration: int) -> bool:
        """Whether anything was annotated, aligned or decided in the iteration (it can no longer be reclustered)."""
        return any(
            self._one(f"SELECT 1 FROM {t} WHERE iteration = ? LIMIT 1", (iteration,)) is not None
            for t in ("reference_annotations", "alignments", "decisions")
        )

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
            self._write(
                "UPDATE iterations SET k = ?, budget = ?, grouping = ?, reference_method = ?, seed = ? WHERE iteration = ?",
                (
                    params.get("k"),
                    params.get("budget"),
                    params.get("grouping"),
                    params.get("reference_method"),
                    params.get("seed"),
                    iteration,
                ),
            )
            self._write("DELETE FROM assignments WHERE iteration = ?", (iteration,))
            self._write("DELETE FROM clusters WHERE iteration = ?", (iteration,))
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
        rows = self._rows(
            "SELECT c.iteration, c.cluster, c.reference_video, c.size, v.category FROM clusters c "
            "JOIN videos v ON v.video_id = c.reference_video WHERE c.iteration = ? ORDER BY c.cluster",
            (iteration,),
        )
        return [Cluster(*r) for r in rows]

    def assignments(self, iteration: int) -> dict[str, int]:
        """video_id -> cluster, in video-id order."""
        return dict(
            self._rows("SELECT video_id, cluster FROM assignments WHERE iteration = ? ORDER BY video_id", (iteration,))
        )

    def assignment_count(self, iteration: int) -> int:
        return self._count("SELECT COUNT(*) FROM assignments WHERE iteration = ?", (iteration,))

    def cluster_count(self, iteration: int) -> int:
        return self._count("SELECT COUNT(*) FROM clusters WHERE iteration = ?", (iteration,))

    def references_by_video(self, iteration: int) -> dict[str, str]:
        """video_id -> its cluster's reference video, for every video of the iteration (one query)."""
        return dict(
            self._rows(
                "SELECT a.video_id, c.reference_video FROM assignments a JOIN clusters c ON c.iteration = a.iteration AND c.cluster = a.cluster "
                "WHERE a.iteration = ?",
                (iteration,),
            )
        )

    def reference_of(self, iteration: int, video_id: str) -> str | None:
        row = self._one(
            "SELECT c.reference_video FROM assignments a JOIN clusters c ON c.iteration = a.iteration AND c.cluster = a.cluster "
            "WHERE a.iteration = ? AND a.video_id = ?",
            (iteration, video_id),
        )
        return None if row is None else row[0]

    def references(self, iteration: int) -> set[str]:
        return {r[0] for r in self._rows("SELECT reference_video FROM clusters WHERE iteration = ?", (iteration,))}

    # ---- annotations -------------------------------------------------------------------------
    _ANN_COLS = "video_id, iteration, world_from_obj, extent, who, source, seconds, annotated_at"

    @staticmethod
    def _annotation(row: tuple) -> Annotation:
        vid, it, T, ext, who, source, seconds, at = row
        return Annotation(
            vid, it, transform_from_json(T), np.asarray(json.loads(ext), dtype=np.float64), who, source, seconds, at
        )

    def annotation_count(self, iteration: int) -> int:
        return self._count("SELECT COUNT(*) FROM reference_annotations WHERE iteration = ?", (iteration,))

    def pending_reference_rows(self, iteration: int) -> list[Cluster]:
        """Clusters of the iteration whose reference has neither an annotation of that iteration nor a
        decision there, in cluster order (one query)."""
        rows = self._rows(
            "SELECT c.iteration, c.cluster, c.reference_video, c.size, v.category FROM clusters c "
            "JOIN videos v ON v.video_id = c.reference_video "
            "LEFT JOIN reference_annotations r ON r.video_id = c.reference_video AND r.iteration = c.iteration "
            "LEFT JOIN decisions d ON d.iteration = c.iteration AND d.video_id = c.reference_video "
            "WHERE c.iteration = ? AND r.video_id IS NULL AND d.video_id IS NULL ORDER BY c.cluster",
            (iteration,),
        )
        return [Cluster(*r) for r in rows]

    def annotation(self, video_id: str) -> Annotation | None:
        row = self._one(f"SELECT {self._ANN_COLS} FROM reference_annotations WHERE video_id = ?", (video_id,))
        return None if row is None else self._annotation(row)

    def annotations(self, iteration: int | None = None) -> dict[str, Annotation]:
        """video_id -> its annotation (of one iteration, or all)."""
        where, params = ("WHERE iteration = ?", (iteration,)) if iteration is not None else ("", ())
        return {
            r[0]: self._annotation(r)
            for r in self._rows(f"SELECT {self._ANN_COLS} FROM reference_annotations {where}", params)
        }

    def write_annotation(
        self,
        iteration: int,
        video_id: str,
        world_from_obj: Similarity,
        extent,
        who: str,
        source: str,
        seconds: float | None = None,
    ) -> None:
        _check_frames(world_from_obj, world_frame(video_id), OBJ, f"annotation of '{video_id}'")
        self._write(
            "INSERT INTO reference_annotations(video_id, iteration, world_from_obj, extent, source, annotated_at, who, seconds) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT(video_id) DO UPDATE SET iteration = excluded.iteration, "
            "world_from_obj = excluded.world_from_obj, extent = excluded.extent, source = excluded.source, "
            "annotated_at = excluded.annotated_at, who = excluded.who, seconds = excluded.seconds",
            (video_id, iteration, transform_json(world_from_obj), _extent_json(extent), source, now(), who, seconds),
        )

    # ---- alignments and poses ----------------------------------------------------------------
    _ALIGN_COLS = "video_id, iteration, reference_video, ok, reason, ref_from_src, scores, confidence"

    @staticmethod
    def _alignment(row: tuple) -> AlignmentRecord:
        vid, it, ref, ok, reason, T, scores, conf = row
        return AlignmentRecord(
            vid,
            it,
            ref,
            bool(ok),
            reason,
            None if T is None else transform_from_json(T),
            json.loads(scores) if scores else {},
            conf,
        )

    def write_alignment(self, rec: AlignmentRecord) -> None:
        if rec.ref_from_src is not None:
            _check_frames(
                rec.ref_from_src,
                world_frame(rec.reference),
                world_frame(rec.video_id),
                f"alignment of '{rec.video_id}'",
            )
        if rec.ok != (rec.ref_from_src is not None):
            raise InputError(f"alignment of '{rec.video_id}': ok={rec.ok} but ref_from_src is {rec.ref_from_src}")
        self._write(
            "INSERT INTO alignments(iteration, video_id, reference_video, ok, reason, ref_from_src, scores, artifact, created_at, confidence) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, NULL, ?, ?) ON CONFLICT(iteration, video_id) DO UPDATE SET reference_video = excluded.reference_video, "
            "ok = excluded.ok, reason = excluded.reason, ref_from_src = excluded.ref_from_src, scores = excluded.scores, "
            "created_at = excluded.created_at, confidence = excluded.confidence, "
            "cycle_checks = NULL, cycle_inconsistent = NULL, cycle_flagged = NULL",  # a new alignment is unchecked
            (
                rec.iteration,
                rec.video_id,
                rec.reference,
                int(rec.ok),
                rec.reason or None,
                None if rec.ref_from_src is None else transform_json(rec.ref_from_src),
                json.dumps(rec.scores, sort_keys=True),
                now(),
                rec.confidence,
            ),
        )

    def write_cycle_checks(self, iteration: int, members: Iterable[tuple[str, int, int, bool]]) -> None:
        """The cluster cycle checks of aligned videos: (video_id, checks, inconsistent, flagged) each."""
        for vid, n, bad, flagged in members:
            self._write(
                "UPDATE alignments SET cycle_checks = ?, cycle_inconsistent = ?, cycle_flagged = ? "
                "WHERE iteration = ? AND video_id = ?",
                (int(n), int(bad), int(bool(flagged)), iteration, vid),
            )

    def cycle_checked(self, iteration: int) -> dict[str, bool]:
        """video_id -> flagged, for the iteration's alignments whose cycle checks are recorded."""
        return {
            v: bool(f)
            for v, f in self._rows(
                "SELECT video_id, cycle_flagged FROM alignments WHERE iteration = ? AND cycle_checks IS NOT NULL",
                (iteration,),
            )
        }

    def alignment_reasons(self, iteration: int) -> dict[str, str | None]:
        """video_id -> why its alignment failed (None when ok), without parsing transforms or scores."""
        return dict(self._rows("SELECT video_id, reason FROM alignments WHERE iteration = ?", (iteration,)))

    def alignment_counts(self) -> dict[str, int]:
        """video_id -> the number of iterations it was aligned in (to as many references)."""
        return dict(self._rows("SELECT video_id, COUNT(*) FROM alignments GROUP BY video_id"))

    def alignment(self, iteration: int, video_id: str) -> AlignmentRecord | None:
        row = self._one(
            f"SELECT {self._ALIGN_COLS} FROM alignments WHERE iteration = ? AND video_id = ?", (iteration, video_id)
        )
        return None if row is None else self._alignment(row)

    def alignments(self, iteration: int) -> dict[str, AlignmentRecord]:
        return {
            r[0]: self._alignment(r)
            for r in self._rows(f"SELECT {self._ALIGN_COLS} FROM alignments WHERE iteration = ?", (iteration,))
        }

    _POSE_COLS = "video_id, iteration, kind, world_from_obj, extent, n_frames"

    @staticmethod
    def _pose(row: tuple) -> PoseRecord:
        vid, it, kind, T, ext, n = row
        return PoseRecord(vid, it, kind, transform_from_json(T), np.asarray(json.loads(ext), dtype=np.float64), n)

    def write_pose(self, rec: PoseRecord) -> None:
        _check_frames(rec.world_from_obj, world_frame(rec.video_id), OBJ, f"pose of '{rec.video_id}'")
        if rec.kind not in POSE_KINDS:
            raise InputError(f"pose of '{rec.video_id}': kind must be one of {POSE_KINDS}, got {rec.kind!r}")
        if abs(rec.world_from_obj.scale - 1.0) > 1e-9:
            raise InputError(
                f"pose of '{rec.video_id}': world_from_obj must be rigid, got scale {rec.world_from_obj.scale}"
            )
        self._write(
            "INSERT INTO poses(iteration, video_id, kind, world_from_obj, extent, n_frames) VALUES (?, ?, ?, ?, ?, ?) "
            "ON CONFLICT(iteration, video_id) DO UPDATE SET kind = excluded.kind, world_from_obj = excluded.world_from_obj, "
            "extent = excluded.extent, n_frames = excluded.n_frames",
            (
                rec.iteration,
                rec.video_id,
                rec.kind,
                transform_json(rec.world_from_obj),
                _extent_json(rec.extent),
                int(rec.n_frames),
            ),
        )

    def pose(self, iteration: int, video_id: str) -> PoseRecord | None:
        row = self._one(
            f"SELECT {self._POSE_COLS} FROM poses WHERE iteration = ? AND video_id = ?", (iteration, video_id)
        )
        return None if row is None else self._pose(row)

    def posed_videos(self, iteration: int) -> set[str]:
        """The videos that have a pose in the iteration (without parsing it)."""
        return {r[0] for r in self._rows("SELECT video_id FROM poses WHERE iteration = ?", (iteration,))}

    def poses(self, iteration: int | None = None) -> dict[tuple[int, str], PoseRecord]:
        """(iteration, video_id) -> pose, for one iteration or all."""
        where, params = ("WHERE iteration = ?", (iteration,)) if iteration is not None else ("", ())
        return {(r[1], r[0]): self._pose(r) for r in self._rows(f"SELECT {self._POSE_COLS} FROM poses {where}", params)}

    # ---- decisions ---------------------------------------------------------------------------
    def write_decision(self, iteration: int, video_id: str, decision: str, reason: str | None, who: str) -> None:
        if decision not in DECISIONS:
            raise InputError(f"decision for '{video_id}': expected one of {', '.join(DECISIONS)}, got {decision!r}")
        self._write(
            "INSERT INTO decisions(iteration, video_id, decision, reason, decided_at, who) VALUES (?, ?, ?, ?, ?, ?) "
            "ON CONFLICT(iteration, video_id) DO UPDATE SET decision = excluded.decision, reason = excluded.reason, "
            "decided_at = excluded.decided_at, who = excluded.who",
            (iteration, video_id, decision, reason, now(), who),
        )

    def delete_decision(self, iteration: int, video_id: str) -> bool:
        """Take a decision back (undo); returns whether there was one."""
        return (
            self._write("DELETE FROM decisions WHERE iteration = ? AND video_id = ?", (iteration, video_id)).rowcount
            == 1
        )

    def decision(self, iteration: int, video_id: str) -> Decision | None:
        row = self._one(
            "SELECT video_id, iteration, decision, reason, who, decided_at FROM decisions WHERE iteration = ? AND video_id = ?",
            (iteration, video_id),
        )
        return None if row is None else Decision(*row)

    def decisions(self, iteration: int) -> dict[str, Decision]:
        rows = self._rows(
            "SELECT video_id, iteration, decision, reason, who, decided_at FROM decisions WHERE iteration = ?",
            (iteration,),
        )
        return {r[0]: Decision(*r) for r in rows}

    # the latest decision of each video (decisions_by_video makes it an index lookup per row)
    _LATEST = "d.iteration = (SELECT MAX(iteration) FROM decisions d2 WHERE d2.video_id = d.video_id)"

    def final_decisions(self) -> dict[str, Decision]:
        """video_id -> each video's latest decision (over all iterations)."""
        rows = self._rows(
            f"SELECT video_id, iteration, decision, reason, who, decided_at FROM decisions d WHERE {self._LATEST}"
        )
        return {r[0]: Decision(*r) for r in rows}

    def decision_counts(self, iteration: int, assigned_only: bool = False) -> dict[str, int]:
        """decision -> number of videos decided in the iteration (`assigned_only`: of its assigned videos)."""
        join = "JOIN assignments a ON a.iteration = d.iteration AND a.video_id = d.video_id " if assigned_only else ""
        sql = f"SELECT d.decision, COUNT(*) FROM decisions d {join}WHERE d.iteration = ? GROUP BY d.decision"
        return dict(self._rows(sql, (iteration,)))

    def final_decision_counts(self, among_iteration: int) -> dict[str, int]:
        """decision -> number of videos whose latest decision it is, among the videos assigned in `among_iteration`."""
        return dict(
            self._rows(
                "SELECT d.decision, COUNT(*) FROM assignments a JOIN decisions d ON d.video_id = a.video_id "
                f"WHERE a.iteration = ? AND {self._LATEST} GROUP BY d.decision",
                (among_iteration,),
            )
        )

    def final_decisions_except(self, decision: str) -> list[tuple[str, str, Decision]]:
        """(video_id, category, latest decision) of the videos whose latest decision is not `decision`,
        in video-id order."""
        rows = self._rows(
            "SELECT d.video_id, d.iteration, d.decision, d.reason, d.who, d.decided_at, v.category FROM decisions d "
            f"JOIN videos v ON v.video_id = d.video_id WHERE d.decision != ? AND {self._LATEST} ORDER BY d.video_id",
            (decision,),
        )
        return [(r[0], r[6], Decision(*r[:6])) for r in rows]

    def accepted_categories(self) -> list[tuple[str, str]]:
        """(video_id, category) of every video whose latest decision is accept, in video-id order."""
        return self._rows(
            "SELECT d.video_id, v.category FROM decisions d JOIN videos v ON v.video_id = d.video_id "
            f"WHERE d.decision = 'accept' AND {self._LATEST} ORDER BY d.video_id"
        )

    def accepted_without_pose(self) -> tuple[str, int] | None:
        """(video_id, iteration) of an accepted video that has no pose in its accepting iteration, or None."""
        return self._one(
            f"SELECT d.video_id, d.iteration FROM decisions d WHERE d.decision = 'accept' AND {self._LATEST} "
            "AND NOT EXISTS (SELECT 1 FROM poses p WHERE p.iteration = d.iteration AND p.video_id = d.video_id) "
            "ORDER BY d.video_id LIMIT 1"
        )

    def accepted_videos(self, batch: int = 2000) -> Iterator[AcceptedVideo]:
        """Every video whose latest decision is accept, in video-id order, with its pose, alignment and
        reconstruct artifacts: pages of `batch` videos, one indexed query each, so that memory stays
        bounded whatever the number of videos (and no cursor stays open between pages)."""
        sql = (
            "SELECT d.video_id, d.iteration, d.decision, d.reason, d.who, d.decided_at, v.category, "
            "p.kind, p.world_from_obj, p.extent, p.n_frames, a.reference_video, a.confidence, s.artifacts "
            "FROM decisions d JOIN videos v ON v.video_id = d.video_id "
            "LEFT JOIN poses p ON p.iteration = d.iteration AND p.video_id = d.video_id "
            "LEFT JOIN alignments a ON a.iteration = d.iteration AND a.video_id = d.video_id "
            "LEFT JOIN stage_status s ON s.stage = 'reconstruct' AND s.iteration = 0 AND s.video_id = d.video_id "
            f"WHERE d.decision = 'accept' AND {self._LATEST} AND d.video_id > ? ORDER BY d.video_id LIMIT ?"
        )
        after = ""
        while True:
            rows = self._rows(sql, (after, batch))
            for vid, it, dec, reason, who, at, cat, kind, T, ext, n, ref, conf, art in rows:
                pose = None if kind is None else self._pose((vid, it, kind, T, ext, n))
                yield AcceptedVideo(
                    vid, cat, Decision(vid, it, dec, reason, who, at), pose, ref, conf, json.loads(art) if art else {}
                )
            if len(rows) < batch:
                return
            after = rows[-1][0]

    def queue_rows(self, iteration: int) -> list[QueueRow]:
        """Videos of the iteration with an alignment attempt (done or failed) and no decision, with only the
        columns the verification queue needs (no transform is parsed)."""
        rows = self._rows(
            "SELECT s.video_id, a.reference_video, COALESCE(a.ok, 0) AND p.video_id IS NOT NULL, a.confidence, "
            "COALESCE(a.reason, s.error), a.cycle_flagged, json_extract(a.scores, '$.cycle_vote.via') FROM stage_status s "
            "JOIN assignments asg ON asg.iteration = s.iteration AND asg.video_id = s.video_id "
            "LEFT JOIN alignments a ON a.iteration = s.iteration AND a.video_id = s.video_id "
            "LEFT JOIN poses p ON p.iteration = s.iteration AND p.video_id = s.video_id "
            "LEFT JOIN decisions d ON d.iteration = s.iteration AND d.video_id = s.video_id "
            "WHERE s.stage = 'align' AND s.iteration = ? AND s.status IN ('done', 'failed') AND d.video_id IS NULL",
            (iteration,),
        )
        return [
            QueueRow(v, ref, bool(ok), conf, reason, None if flag is None else bool(flag), via)
            for v, ref, ok, conf, reason, flag, via in rows
        ]

    # ---- leases (the browser tools: one page per item) ---------------------------------------
    # what makes an item of a tool's queue done (it is then neither leased nor kept leased)
    _LEASE_DONE = {
        "verify": "SELECT 1 FROM decisions WHERE iteration = ?1 AND video_id = ?2",
        "annotate": "SELECT 1 FROM reference_annotations WHERE iteration = ?1 AND video_id = ?2 "
        "UNION ALL SELECT 1 FROM decisions WHERE iteration = ?1 AND video_id = ?2",
        "review": "SELECT 1 FROM annotation_reviews WHERE iteration = ?1 AND video_id = ?2",
    }

    @staticmethod
    def _check_tool(tool: str) -> None:
        if tool not in LEASE_TOOLS:
            raise InputError(f"lease: tool must be one of {', '.join(LEASE_TOOLS)}, got {tool!r}")

    def _lease_done(self, tool: str, iteration: int, video_id: str) -> bool:
        return self._one(self._LEASE_DONE[tool], (iteration, video_id)) is not None

    def acquire_leases(
        self,
        tool: str,
        iteration: int,
        candidates: Iterable[str],
        holder: str,
        who: str,
        want: int,
        ttl_s: float,
        at: float | None = None,
    ) -> list[str]:
        """Lease items of a tool's queue to one page, in one transaction: expired leases end, the page's
        own leases are renewed (those whose item is done meanwhile end), and free items that are not done
        are added from `candidates` (in its order) until the page holds `want`. Returns the page's leased
        video ids in the order of `candidates` (an own lease on an item no longer a candidate ends)."""
        self._check_tool(tool)
        t = time.time() if at is None else float(at)
        order = {v: i for i, v in enumerate(candidates)}
        with self.transaction():
            self._write("DELETE FROM leases WHERE expires_at <= ?", (t,))
            held = [
                r[0]
                for r in self._rows(
                    "SELECT video_id FROM leases WHERE tool = ? AND iteration = ? AND holder = ?",
                    (tool, iteration, holder),
                )
            ]
            keep = [v for v in held if v in order and not self._lease_done(tool, iteration, v)]
            for v in set(held) - set(keep):
                self._write(
                    "DELETE FROM leases WHERE tool = ? AND iteration = ? AND video_id = ?", (tool, iteration, v)
                )
            self._write(
                "UPDATE leases SET expires_at = ?, who = ? WHERE tool = ? AND iteration = ? AND holder = ?",
                (t + ttl_s, who, tool, iteration, holder),
            )
            taken = {
                r[0]
                for r in self._rows("SELECT video_id FROM leases WHERE tool = ? AND iteration = ?", (tool, iteration))
            }
            for v in order:
                if len(keep) >= want:
                    break
                if v in taken or self._lease_done(tool, iteration, v):
                    continue
                self._write(
                    "INSERT INTO leases(tool, iteration, video_id, holder, who, expires_at) VALUES (?, ?, ?, ?, ?, ?)",
                    (tool, iteration, v, holder, who, t + ttl_s),
                )
                keep.append(v)
        return sorted(keep, key=order.__getitem__)

    def take_lease(
        self, tool: str, iteration: int, video_id: str, holder: str, who: str, ttl_s: float, at: float | None = None
    ) -> Lease | None:
        """Lease one given item to a page if nobody else holds it (the page's own lease is renewed);
        returns the lease, or the other page's lease that prevents it (check `.holder`)."""
        self._check_tool(tool)
        t = time.time() if at is None else float(at)
        with self.transaction():
            self._write("DELETE FROM leases WHERE expires_at <= ?", (t,))
            other = self.lease_of(tool, iteration, video_id, at=t)
            if other is not None and other.holder != holder:
                return other
            self._write(
                "INSERT INTO leases(tool, iteration, video_id, holder, who, expires_at) VALUES (?, ?, ?, ?, ?, ?) "
                "ON CONFLICT(tool, iteration, video_id) DO UPDATE SET expires_at = excluded.expires_at, who = excluded.who",
                (tool, iteration, video_id, holder, who, t + ttl_s),
            )
        return Lease(tool, iteration, video_id, holder, who, t + ttl_s)  # type: ignore[arg-type]

    def renew_leases(self, holder: str, ttl_s: float, at: float | None = None) -> int:
        """Extend every lease of a page (its heartbeat); returns how many it holds."""
        t = time.time() if at is None else float(at)
        with self.transaction():
            return self._write(
                "UPDATE leases SET expires_at = ? WHERE holder = ? AND expires_at > ?", (t + ttl_s, holder, t)
            ).rowcount

    def release_leases(self, holder: str, tool: str | None = None, video_id: str | None = None) -> int:
        """End a page's leases (all, one tool's, or one item's); returns how many ended."""
        sql, params = "DELETE FROM leases WHERE holder = ?", [holder]
        if tool is not None:
            sql, params = sql + " AND tool = ?", params + [tool]
        if video_id is not None:
            sql, params = sql + " AND video_id = ?", params + [video_id]
        with self.transaction():
            return self._write(sql, tuple(params)).rowcount

    def lease_of(self, tool: str, iteration: int, video_id: str, at: float | None = None) -> Lease | None:
        """The active lease of an item, or None."""
        t = time.time() if at is None else float(at)
        r = self._one(
            "SELECT tool, iteration, video_id, holder, who, expires_at FROM leases "
            "WHERE tool = ? AND iteration = ? AND video_id = ? AND expires_at > ?",
            (tool, iteration, video_id, t),
        )
        return None if r is None else Lease(*r)

    def leases(self, tool: str | None = None, at: float | None = None) -> list[Lease]:
        """Active leases (of one tool, or all), by tool, iteration and video id."""
        t = time.time() if at is None else float(at)
        where, params = ("AND tool = ?", (t, tool)) if tool is not None else ("", (t,))
        rows = self._rows(
            f"SELECT tool, iteration, video_id, holder, who, expires_at FROM leases WHERE expires_at > ? {where} "
            "ORDER BY tool, iteration, video_id",
            params,
        )
        return [Lease(*r) for r in rows]

    # ---- reviews of reference annotations ----------------------------------------------------
    def review_required(self) -> bool:
        """Whether alignment waits until a second person reviewed each reference annotation."""
        return self.meta("review_required", "0") == "1"

    def set_review_required(self, required: bool) -> None:
        with self.transaction():
            self._set_meta("review_required", "1" if required else "0")

    _REVIEW_COLS = (
        "video_id, iteration, verdict, original_world_from_obj, original_extent, original_who, original_source, "
        "original_seconds, original_annotated_at, world_from_obj, extent, who, seconds, reviewed_at"
    )

    @staticmethod
    def _review(row: tuple) -> Review:
        vid, it, verdict, oT, oe, owho, osrc, osec, oat, T, e, who, sec, at = row
        original = Annotation(
            vid, it, transform_from_json(oT), np.asarray(json.loads(oe), dtype=np.float64), owho, osrc, osec, oat
        )
        return Review(
            vid,
            it,
            verdict,
            original,
            transform_from_json(T),
            np.asarray(json.loads(e), dtype=np.float64),
            who,
            sec,
            at,
        )

    def write_review(
        self, video_id: str, verdict: str, world_from_obj: Similarity, extent, who: str, seconds: float | None = None
    ) -> Review:
        """Record a review of a video's current annotation in one transaction, keeping the original. A
        "correct" verdict also replaces the annotation and the reference pose with the reviewer's record
        (refused once a video was aligned to the old one: its propagated poses would disagree)."""
        if verdict not in REVIEW_VERDICTS:
            raise InputError(
                f"review of '{video_id}': verdict must be one of {', '.join(REVIEW_VERDICTS)}, got {verdict!r}"
            )
        _check_frames(world_from_obj, world_frame(video_id), OBJ, f"review of '{video_id}'")
        if abs(world_from_obj.scale - 1.0) > 1e-9:
            raise InputError(f"review of '{video_id}': world_from_obj must be rigid, got scale {world_from_obj.scale}")
        extent_json = _extent_json(extent)
        with self.transaction():
            row = self._one(
                "SELECT world_from_obj, extent, who, source, seconds, annotated_at, iteration "
                "FROM reference_annotations WHERE video_id = ?",
                (video_id,),
            )
            if row is None:
                raise InputError(f"review of '{video_id}': it has no annotation to review")
            oT, oe, owho, osrc, osec, oat, it = row
            if verdict == "confirm":
                O = transform_from_json(oT)
                same = (
                    np.allclose(O.R, world_from_obj.R, atol=1e-9)
                    and np.allclose(O.t, world_from_obj.t, atol=1e-9)
                    and np.allclose(json.loads(oe), json.loads(extent_json), atol=1e-9)
                )
                if not same:
                    raise InputError(
                        f"review of '{video_id}': a confirmation must repeat the annotation; a changed one is a correction"
                    )
            if (
                self._one("SELECT 1 FROM annotation_reviews WHERE video_id = ? AND iteration = ?", (video_id, it))
                is not None
            ):
                raise InputError(f"review of '{video_id}': its annotation of iteration {it} is already reviewed")
            if verdict == "correct":
                used = self._count(
                    "SELECT COUNT(*) FROM alignments WHERE iteration = ? AND reference_video = ?", (it, video_id)
                )
                if used:
                    raise InputError(
                        f"review of '{video_id}': {used} videos were already aligned to its annotation; "
                        "a correction must come before `every9d align`"
                    )
                self.write_annotation(
                    it, video_id, world_from_obj, extent, who, f"review correction of {owho}", seconds
                )
                self._write(
                    "UPDATE poses SET world_from_obj = ?, extent = ? WHERE iteration = ? AND video_id = ? AND kind = 'reference'",
                    (transform_json(world_from_obj), extent_json, it, video_id),
                )
            self._write(
                f"INSERT INTO annotation_reviews({self._REVIEW_COLS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    video_id,
                    it,
                    verdict,
                    oT,
                    oe,
                    owho,
                    osrc,
                    osec,
                    oat,
                    transform_json(world_from_obj),
                    extent_json,
                    who,
                    seconds,
                    now(),
                ),
            )
        rev = self.review(video_id, it)
        assert rev is not None
        return rev

    def review(self, video_id: str, iteration: int) -> Review | None:
        row = self._one(
            f"SELECT {self._REVIEW_COLS} FROM annotation_reviews WHERE video_id = ? AND iteration = ?",
            (video_id, iteration),
        )
        return None if row is None else self._review(row)

    def reviews(self, iteration: int) -> dict[str, Review]:
        return {
            r[0]: self._review(r)
            for r in self._rows(f"SELECT {self._REVIEW_COLS} FROM annotation_reviews WHERE iteration = ?", (iteration,))
        }

    def unreviewed_annotations(self, iteration: int) -> list[str]:
        """Video ids of the iteration's annotations that no review covers yet, sorted."""
        rows = self._rows(
            "SELECT a.video_id FROM reference_annotations a LEFT JOIN annotation_reviews r "
            "ON r.video_id = a.video_id AND r.iteration = a.iteration WHERE a.iteration = ? AND r.video_id IS NULL "
            "ORDER BY a.video_id",
            (iteration,),
        )
        return [r[0] for r in rows]

    # ---- dumps for comparisons ---------------------------------------------------------------
    def dump(
        self,
        exclude_columns: Iterable[str] = (
            "added_at",
            "updated_at",
            "started_at",
            "closed_at",
            "annotated_at",
            "created_at",
            "decided_at",
            "reviewed_at",
            "original_annotated_at",
            "expires_at",
        ),
    ) -> dict[str, list[tuple]]:
        """All tables as sorted row lists, without time stamps (for comparing two runs)."""
        exclude = set(exclude_columns)
        out = {}
        tables = [r[0] for r in self._rows("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")]
        for t in tables:
            cols = [c[1] for c in self._rows(f"PRAGMA table_info({t})") if c[1] not in exclude]
            if t == "meta":
                rows = self._rows(
                    "SELECT key, value FROM meta WHERE key NOT IN ('created_at', 'data_root', 'artifacts')"
                )
            else:
                rows = self._rows(f"SELECT {', '.join(cols)} FROM {t}")
            out[t] = sorted(rows, key=repr)
        return out
