"""Alignments of videos to their references, their cluster cycle checks, and the propagated poses."""

from __future__ import annotations

import json
from collections.abc import Iterable

import numpy as np

from every9d.errors import InputError
from every9d.geometry import OBJ, world_frame
from every9d.pipeline.workspace.store import Store, check_frames, extent_json, now
from every9d.pipeline.workspace.stored import (
    POSE_KINDS,
    AlignmentRecord,
    PoseRecord,
    SecondOpinion,
    transform_from_json,
    transform_json,
)


def pose_from_row(row: tuple) -> PoseRecord:
    """A `PoseRecord` from the columns `video_id, iteration, kind, world_from_obj, extent, n_frames`."""
    vid, it, kind, T, ext, n = row
    return PoseRecord(vid, it, kind, transform_from_json(T), np.asarray(json.loads(ext), dtype=np.float64), n)


class Alignments(Store):
    """Alignments of videos to their references, their cluster cycle checks, and the propagated poses."""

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
            check_frames(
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

    def aligned_to_count(self, iteration: int, reference: str) -> int:
        """How many videos have an alignment to `reference` in the iteration (ok or not)."""
        return self._count(
            "SELECT COUNT(*) FROM alignments WHERE iteration = ? AND reference_video = ?", (iteration, reference)
        )

    def decided_aligned_to(self, iteration: int, reference: str) -> int:
        """How many videos aligned to `reference` in the iteration already have a decision there."""
        return self._count(
            "SELECT COUNT(*) FROM alignments a JOIN decisions d ON d.iteration = a.iteration AND d.video_id = a.video_id "
            "WHERE a.iteration = ? AND a.reference_video = ?",
            (iteration, reference),
        )

    def mark_alignments_stale(self, iteration: int, reference: str) -> list[str]:
        """Forget the iteration's alignments to `reference` (their rows, propagated poses, second opinions),
        and set their align stage back to pending, so that `every9d align` redoes them (a corrected
        annotation: its artifacts are keyed by the annotation, so nothing stale is reloaded). Returns
        the video ids, sorted."""
        vids = [
            r[0]
            for r in self._rows(
                "SELECT video_id FROM alignments WHERE iteration = ? AND reference_video = ? ORDER BY video_id",
                (iteration, reference),
            )
        ]
        for v in vids:
            for sql in (
                "DELETE FROM alignments WHERE iteration = ? AND video_id = ?",
                "DELETE FROM poses WHERE iteration = ? AND video_id = ? AND kind = 'aligned'",
                "DELETE FROM second_opinions WHERE iteration = ? AND video_id = ?",
                "UPDATE stage_status SET status = 'pending', error = NULL, artifacts = NULL "
                "WHERE stage = 'align' AND iteration = ? AND video_id = ?",
            ):
                self._write(sql, (iteration, v))
        return vids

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

    def write_pose(self, rec: PoseRecord) -> None:
        check_frames(rec.world_from_obj, world_frame(rec.video_id), OBJ, f"pose of '{rec.video_id}'")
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
                extent_json(rec.extent),
                int(rec.n_frames),
            ),
        )

    def pose(self, iteration: int, video_id: str) -> PoseRecord | None:
        row = self._one(
            f"SELECT {self._POSE_COLS} FROM poses WHERE iteration = ? AND video_id = ?", (iteration, video_id)
        )
        return None if row is None else pose_from_row(row)

    def delete_pose(self, iteration: int, video_id: str, kind: str) -> bool:
        """Delete the video's pose of `iteration` if it is of `kind`; returns whether there was one."""
        sql = "DELETE FROM poses WHERE iteration = ? AND video_id = ? AND kind = ?"
        return self._write(sql, (iteration, video_id, kind)).rowcount == 1

    def write_second_opinion(self, rec: SecondOpinion) -> None:
        check_frames(rec.world_from_obj, world_frame(rec.video_id), OBJ, f"second opinion of '{rec.video_id}'")
        if abs(rec.world_from_obj.scale - 1.0) > 1e-9:
            raise InputError(f"second opinion of '{rec.video_id}': world_from_obj must be rigid")
        self._write(
            "INSERT INTO second_opinions(iteration, video_id, kind, world_from_obj, extent, total) "
            "VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT(iteration, video_id) DO UPDATE SET kind = excluded.kind, "
            "world_from_obj = excluded.world_from_obj, extent = excluded.extent, total = excluded.total",
            (
                rec.iteration,
                rec.video_id,
                rec.kind,
                transform_json(rec.world_from_obj),
                extent_json(rec.extent),
                None if rec.total is None else float(rec.total),
            ),
        )

    def second_opinion(self, iteration: int, video_id: str) -> SecondOpinion | None:
        row = self._one(
            "SELECT video_id, iteration, kind, world_from_obj, extent, total FROM second_opinions "
            "WHERE iteration = ? AND video_id = ?",
            (iteration, video_id),
        )
        if row is None:
            return None
        vid, it, kind, T, ext, total = row
        return SecondOpinion(vid, it, kind, transform_from_json(T), np.asarray(json.loads(ext), np.float64), total)

    def second_opinion_videos(self, iteration: int) -> set[str]:
        """The videos of the iteration that have a second opinion (without parsing it)."""
        return {r[0] for r in self._rows("SELECT video_id FROM second_opinions WHERE iteration = ?", (iteration,))}

    def delete_second_opinion(self, iteration: int, video_id: str) -> None:
        self._write("DELETE FROM second_opinions WHERE iteration = ? AND video_id = ?", (iteration, video_id))

    def posed_videos(self, iteration: int) -> set[str]:
        """The videos that have a pose in the iteration (without parsing it)."""
        return {r[0] for r in self._rows("SELECT video_id FROM poses WHERE iteration = ?", (iteration,))}

    def poses(self, iteration: int | None = None) -> dict[tuple[int, str], PoseRecord]:
        """(iteration, video_id) -> pose, for one iteration or all."""
        where, params = ("WHERE iteration = ?", (iteration,)) if iteration is not None else ("", ())
        return {
            (r[1], r[0]): pose_from_row(r) for r in self._rows(f"SELECT {self._POSE_COLS} FROM poses {where}", params)
        }
