"""Iterations, their clusters, the assignment of videos to clusters and the references."""

from __future__ import annotations

import numpy as np

from every9d.errors import InputError
from every9d.pipeline.workspace.store import Store, now
from every9d.pipeline.workspace.stored import Cluster, IterationInfo


class Iterations(Store):
    """Iterations, their clusters, the assignment of videos to clusters and the references."""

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
