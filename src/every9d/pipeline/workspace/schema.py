"""The workspace's SQLite schema: version 1 verbatim, and the migrations that bring any older file to
`SCHEMA_VERSION` (run in the transaction that opens it)."""

from __future__ import annotations

import json
import sqlite3

import numpy as np

from every9d.geometry import OBJ, Similarity, world_frame
from every9d.pipeline.workspace.stored import transform_json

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


def exec_script(db: sqlite3.Connection, sql: str) -> None:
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
    exec_script(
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
    exec_script(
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
    exec_script(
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
    exec_script(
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


def _migrate_7_to_8(db: sqlite3.Connection) -> None:
    # v8: the frame counts got names that say which frames they count (data.load_stride/load_frames,
    # reconstruction.sample_frames, features.projection_frames); the same rename of the stored overrides
    _migrate_6_to_7(db)


def _migrate_8_to_9(db: sqlite3.Connection) -> None:
    # v9: a second placement per aligned video that the verification page offers next to the shown one
    # (the pose with its TOP reversed); taking it swaps the two, so undo can swap them back
    exec_script(
        db,
        """
        CREATE TABLE IF NOT EXISTS second_opinions (
            iteration INTEGER NOT NULL, video_id TEXT NOT NULL REFERENCES videos(video_id),
            kind TEXT NOT NULL, world_from_obj TEXT NOT NULL, extent TEXT NOT NULL, total REAL,
            PRIMARY KEY (iteration, video_id));
        """,
    )


def _migrate_9_to_10(db: sqlite3.Connection) -> None:
    # v10: human effort. An append-only ledger of every human action (an undone decision's seconds were
    # spent all the same), how and how fast each decision was made, and the audited fast lane: each
    # iteration's audit population in a random order (its first `drawn` are the sample), and the
    # auto-acceptances with the bound that allowed them. What older files hold is carried into the
    # ledger as it is known (decisions without mode or seconds: mode 'unknown'). `batch` groups the actions of
    # one request (a grid page), so that a person's undo, read from the ledger, takes a page back whole.
    # (idempotent, like v9's: a file whose version was set back, as the migration tests do, migrates again)
    have = {r[1] for r in db.execute("PRAGMA table_info(decisions)")}
    for col, kind in (("mode", "TEXT"), ("seconds", "REAL")):
        if col not in have:
            db.execute(f"ALTER TABLE decisions ADD COLUMN {col} {kind}")
    if "effort" in {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}:
        return
    exec_script(
        db,
        """
        CREATE TABLE effort (
            id INTEGER PRIMARY KEY AUTOINCREMENT,
            action TEXT NOT NULL CHECK (action IN ('annotation', 'review', 'decision', 'undo')),
            mode TEXT NOT NULL CHECK (mode IN ('single', 'grid', 'review', 'audit', 'file', 'simulated', 'unknown')),
            who TEXT NOT NULL, iteration INTEGER, video_id TEXT, outcome TEXT, seconds REAL, at TEXT NOT NULL,
            batch TEXT);
        CREATE INDEX effort_by_who ON effort(who, iteration, action);
        CREATE INDEX effort_by_batch ON effort(batch);
        CREATE TABLE audits (
            iteration INTEGER PRIMARY KEY, seed INTEGER NOT NULL, population INTEGER NOT NULL,
            drawn INTEGER NOT NULL, drawn_at TEXT NOT NULL);
        CREATE TABLE audit_population (
            iteration INTEGER NOT NULL, video_id TEXT NOT NULL REFERENCES videos(video_id),
            rank INTEGER NOT NULL, confidence REAL NOT NULL, PRIMARY KEY (iteration, video_id));
        CREATE INDEX audit_population_by_rank ON audit_population(iteration, rank);
        CREATE TABLE auto_accepts (
            id INTEGER PRIMARY KEY AUTOINCREMENT, iteration INTEGER NOT NULL, threshold REAL NOT NULL,
            bound REAL NOT NULL, max_error REAL NOT NULL, audited INTEGER NOT NULL, errors INTEGER NOT NULL,
            accepted INTEGER NOT NULL, at TEXT NOT NULL)
        """,
    )
    sim = "CASE WHEN who = 'simulation' THEN 'simulated' ELSE '{}' END"
    db.execute(
        "INSERT INTO effort(action, mode, who, iteration, video_id, outcome, seconds, at) "
        f"SELECT 'annotation', {sim.format('unknown')}, who, iteration, video_id, source, seconds, annotated_at "
        "FROM reference_annotations ORDER BY annotated_at"
    )
    db.execute(
        "INSERT INTO effort(action, mode, who, iteration, video_id, outcome, seconds, at) "
        "SELECT 'review', 'review', who, iteration, video_id, verdict, seconds, reviewed_at FROM annotation_reviews "
        "ORDER BY reviewed_at"
    )
    # a decision made by a person: not the pipeline's own skips, not a reference's acceptance (its annotation)
    db.execute(
        "INSERT INTO effort(action, mode, who, iteration, video_id, outcome, seconds, at) "
        f"SELECT 'decision', {sim.format('unknown')}, who, iteration, video_id, decision, NULL, decided_at "
        "FROM decisions WHERE who != 'pipeline' AND COALESCE(reason, '') != 'reference (annotated)' ORDER BY decided_at"
    )
    db.execute(
        "UPDATE decisions SET mode = CASE WHEN who = 'pipeline' THEN 'pipeline' "
        "WHEN who = 'simulation' THEN 'simulated' ELSE 'unknown' END"
    )


MIGRATIONS = {
    1: _migrate_1_to_2,
    2: _migrate_2_to_3,
    3: _migrate_3_to_4,
    4: _migrate_4_to_5,
    5: _migrate_5_to_6,
    6: _migrate_6_to_7,
    7: _migrate_7_to_8,
    8: _migrate_8_to_9,
    9: _migrate_9_to_10,
}
SCHEMA_VERSION = 10
