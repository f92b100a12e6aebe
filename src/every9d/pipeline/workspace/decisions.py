"""Verification decisions, each video's latest one, the accepted videos and the verification queue."""

from __future__ import annotations

import json
from collections.abc import Iterator

from every9d.errors import InputError
from every9d.loop.policy import DECISIONS, DecisionKind
from every9d.pipeline.workspace.alignments import pose_from_row
from every9d.pipeline.workspace.store import Store, now
from every9d.pipeline.workspace.stored import DECISION_MODES, AcceptedVideo, Decision, DecisionMode, QueueRow

_COLS = "video_id, iteration, decision, reason, who, decided_at, mode, seconds"  # a Decision's fields, in order
_D_COLS = ", ".join(f"d.{c.strip()}" for c in _COLS.split(","))


class Decisions(Store):
    """Verification decisions, each video's latest one, the accepted videos and the verification queue."""

    def write_decision(
        self,
        iteration: int,
        video_id: str,
        decision: DecisionKind,
        reason: str | None,
        who: str,
        *,
        mode: DecisionMode,
        seconds: float | None = None,
    ) -> None:
        """Store the video's decision (replacing one of the same iteration). The human-effort ledger is
        written by the stage that records a person's action (`every9d.pipeline.stages`), not here."""
        if decision not in DECISIONS:
            raise InputError(f"decision for '{video_id}': expected one of {', '.join(DECISIONS)}, got {decision!r}")
        if mode not in DECISION_MODES:
            raise InputError(
                f"decision for '{video_id}': mode must be one of {', '.join(DECISION_MODES)}, got {mode!r}"
            )
        self._write(
            "INSERT INTO decisions(iteration, video_id, decision, reason, decided_at, who, mode, seconds) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT(iteration, video_id) DO UPDATE SET decision = excluded.decision, "
            "reason = excluded.reason, decided_at = excluded.decided_at, who = excluded.who, mode = excluded.mode, "
            "seconds = excluded.seconds",
            (iteration, video_id, decision, reason, now(), who, mode, seconds),
        )

    def delete_decision(self, iteration: int, video_id: str) -> bool:
        """Take a decision back (undo); returns whether there was one."""
        return (
            self._write("DELETE FROM decisions WHERE iteration = ? AND video_id = ?", (iteration, video_id)).rowcount
            == 1
        )

    def decision(self, iteration: int, video_id: str) -> Decision | None:
        row = self._one(
            f"SELECT {_COLS} FROM decisions WHERE iteration = ? AND video_id = ?",
            (iteration, video_id),
        )
        return None if row is None else Decision(*row)

    def decisions(self, iteration: int) -> dict[str, Decision]:
        rows = self._rows(
            f"SELECT {_COLS} FROM decisions WHERE iteration = ?",
            (iteration,),
        )
        return {r[0]: Decision(*r) for r in rows}

    # the latest decision of each video (decisions_by_video makes it an index lookup per row)
    _LATEST = "d.iteration = (SELECT MAX(iteration) FROM decisions d2 WHERE d2.video_id = d.video_id)"

    def final_decisions(self) -> dict[str, Decision]:
        """video_id -> each video's latest decision (over all iterations)."""
        rows = self._rows(f"SELECT {_COLS} FROM decisions d WHERE {self._LATEST}")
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

    def final_decision_counts_all(self) -> dict[str, int]:
        """decision -> number of videos whose latest decision it is (over the whole workspace)."""
        return dict(
            self._rows(f"SELECT d.decision, COUNT(*) FROM decisions d WHERE {self._LATEST} GROUP BY d.decision")
        )

    def auto_accepted_count(self) -> int:
        """Videos whose latest decision is an acceptance by the audited fast lane."""
        return self._count(
            f"SELECT COUNT(*) FROM decisions d WHERE d.mode = 'auto' AND d.decision = 'accept' AND {self._LATEST}"
        )

    def final_decisions_except(self, decision: DecisionKind) -> list[tuple[str, str, Decision]]:
        """(video_id, category, latest decision) of the videos whose latest decision is not `decision`,
        in video-id order."""
        rows = self._rows(
            f"SELECT {_D_COLS}, v.category FROM decisions d "
            f"JOIN videos v ON v.video_id = d.video_id WHERE d.decision != ? AND {self._LATEST} ORDER BY d.video_id",
            (decision,),
        )
        return [(r[0], r[-1], Decision(*r[:-1])) for r in rows]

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
            f"SELECT {_D_COLS}, v.category, "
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
            for vid, it, dec, reason, who, at, mode, sec, cat, kind, T, ext, n, ref, conf, art in rows:
                pose = None if kind is None else pose_from_row((vid, it, kind, T, ext, n))
                decision = Decision(vid, it, dec, reason, who, at, mode, sec)
                yield AcceptedVideo(vid, cat, decision, pose, ref, conf, json.loads(art) if art else {})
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
