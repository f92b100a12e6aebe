"""Reference annotations and the second person's reviews of them (storage only: the review rules
are `every9d.pipeline.stages.annotate.review_reference`)."""

from __future__ import annotations

import json

import numpy as np

from every9d.geometry import OBJ, Similarity, world_frame
from every9d.pipeline.workspace.store import Store, check_frames, extent_json, now
from every9d.pipeline.workspace.stored import (
    Annotation,
    Cluster,
    Review,
    ReviewVerdict,
    transform_from_json,
    transform_json,
)


class Annotations(Store):
    """Reference annotations and the reviews of them."""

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
        check_frames(world_from_obj, world_frame(video_id), OBJ, f"annotation of '{video_id}'")
        self._write(
            "INSERT INTO reference_annotations(video_id, iteration, world_from_obj, extent, source, annotated_at, who, seconds) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT(video_id) DO UPDATE SET iteration = excluded.iteration, "
            "world_from_obj = excluded.world_from_obj, extent = excluded.extent, source = excluded.source, "
            "annotated_at = excluded.annotated_at, who = excluded.who, seconds = excluded.seconds",
            (video_id, iteration, transform_json(world_from_obj), extent_json(extent), source, now(), who, seconds),
        )

    def delete_annotation(self, iteration: int, video_id: str) -> bool:
        """Delete the video's annotation of `iteration` (taken back); returns whether there was one.
        Whether it may be taken back is decided by `every9d.pipeline.stages.annotate.unannotate_reference`."""
        sql = "DELETE FROM reference_annotations WHERE iteration = ? AND video_id = ?"
        return self._write(sql, (iteration, video_id)).rowcount == 1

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
        self,
        original: Annotation,
        verdict: ReviewVerdict,
        world_from_obj: Similarity,
        extent,
        who: str,
        seconds: float | None = None,
    ) -> None:
        """Store a review of `original` (the annotation it reviewed, kept verbatim beside the reviewer's
        record). Whether a review may be written, and what a correction changes, is decided by
        `every9d.pipeline.stages.annotate.review_reference`."""
        check_frames(world_from_obj, world_frame(original.video_id), OBJ, f"review of '{original.video_id}'")
        self._write(
            f"INSERT INTO annotation_reviews({self._REVIEW_COLS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                original.video_id,
                original.iteration,
                verdict,
                transform_json(original.world_from_obj),
                extent_json(original.extent),
                original.who,
                original.source,
                original.seconds,
                original.annotated_at,
                transform_json(world_from_obj),
                extent_json(extent),
                who,
                seconds,
                now(),
            ),
        )

    def replace_reference_pose(self, iteration: int, video_id: str, world_from_obj: Similarity, extent) -> None:
        """Overwrite the reference pose that annotating `video_id` recorded in `iteration` (a correction)."""
        check_frames(world_from_obj, world_frame(video_id), OBJ, f"reference pose of '{video_id}'")
        self._write(
            "UPDATE poses SET world_from_obj = ?, extent = ? WHERE iteration = ? AND video_id = ? AND kind = 'reference'",
            (transform_json(world_from_obj), extent_json(extent), iteration, video_id),
        )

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
