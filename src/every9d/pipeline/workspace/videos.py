"""Videos and their per-stage status (pending / done / failed, with the artifacts of a done stage)."""

from __future__ import annotations

import json

from every9d.errors import InputError
from every9d.pipeline.workspace.store import Store, now
from every9d.pipeline.workspace.stored import STATUSES, StageRow, Status, Video


class Videos(Store):
    """Videos and their per-stage status (pending / done / failed, with the artifacts of a done stage)."""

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
        status: Status,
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
