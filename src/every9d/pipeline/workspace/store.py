"""The workspace's storage core: the connection, transactions, error mapping, meta and artifact paths.
Every table's queries live in one focused module (videos, iterations, annotations, alignments,
decisions, leases), each a `Store` subclass that `Workspace` combines."""

from __future__ import annotations

import hashlib
import json
import re
import sqlite3
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Self

import numpy as np

from every9d.errors import InputError
from every9d.geometry import Similarity
from every9d.pipeline.workspace.schema import MIGRATIONS, SCHEMA_VERSION

DB_NAME = "workspace.sqlite"


class WorkspaceError(InputError):
    """The workspace database cannot be read or written (corrupt, foreign, read-only, disk full)."""


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def safe_id(video_id: str) -> str:
    """A file-system-safe folder name for a video id (readable part + short hash: no collisions)."""
    readable = re.sub(r"[^A-Za-z0-9_-]+", "_", video_id).strip("_")[:80] or "video"
    return f"{readable}-{hashlib.sha1(video_id.encode()).hexdigest()[:8]}"


def extent_json(extent: Any) -> str:
    e = np.asarray(extent, dtype=np.float64).reshape(-1)
    if e.shape != (3,) or not np.all(np.isfinite(e)):
        raise InputError(f"extent: expected 3 finite numbers, got {e.tolist()}")
    return json.dumps(e.tolist())


def check_frames(T: Similarity, dst: str, src: str, what: str) -> None:
    if T.dst != dst or T.src != src:
        raise InputError(f"{what}: expected a transform {dst}_from_{src}, got {T.name}")


class Store:
    """The connection and its helpers; `Workspace` adds the tables' queries."""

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

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> Self:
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
            "at",
            "drawn_at",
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
