"""The pipeline workspace: one SQLite database (WAL mode) plus per-video artifact files.

Layout of a workspace directory WS:

    WS/workspace.sqlite        videos, per-stage status, iterations, clusters, annotations,
                               alignments, propagated-pose summaries, verification decisions,
                               the browser tools' leases, the reviews of annotations, the
                               human-effort ledger and the audits of the fast lane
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
`every9d.pipeline.workspace.stored`. Transforms are stored as JSON objects with their frames named
({"dst": "world:<video>", "src": "obj", "R", "t", "scale"}) and checked on write, extents as JSON
lists. Any SQLite error (a corrupt or foreign file, a read-only folder, a full disk) becomes one
`WorkspaceError` line naming the database file; a failed write rolls back and loses nothing committed.

The package holds storage only, one module per group of tables (`store`: connection and meta,
`schema`: the schema and its migrations, `videos`, `iterations`, `annotations`, `alignments`,
`decisions`, `leases`, `ledger`: the human-effort ledger and the audits); the loop's rules are in `every9d.loop` and the stages.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

from every9d.errors import InputError
from every9d.pipeline.workspace.alignments import Alignments
from every9d.pipeline.workspace.annotations import Annotations
from every9d.pipeline.workspace.decisions import Decisions
from every9d.pipeline.workspace.iterations import Iterations
from every9d.pipeline.workspace.leases import Leases
from every9d.pipeline.workspace.ledger import Ledger
from every9d.pipeline.workspace.schema import MIGRATIONS, SCHEMA_V1, SCHEMA_VERSION, exec_script
from every9d.pipeline.workspace.store import DB_NAME, WorkspaceError, now, safe_id
from every9d.pipeline.workspace.videos import Videos

__all__ = ["DB_NAME", "MIGRATIONS", "SCHEMA_V1", "SCHEMA_VERSION", "Workspace", "WorkspaceError", "safe_id"]


class Workspace(Videos, Iterations, Annotations, Alignments, Decisions, Leases, Ledger):
    """An open workspace; use `Workspace.create` or `Workspace.open`. Not shared between processes:
    workers compute, the driver that owns the Workspace records."""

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
            exec_script(db, SCHEMA_V1)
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
