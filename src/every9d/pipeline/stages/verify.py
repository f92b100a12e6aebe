"""Stage 5: a person (or the simulation) accepts, skips (re-clustered next iteration) or filters (leaves
for good) every aligned video, in the order of the verification queue."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from every9d.errors import InputError
from every9d.loop import queue_key
from every9d.loop.policy import DECISIONS, DecisionKind
from every9d.pipeline.imports import IMPORT_BATCH, read_decisions
from every9d.pipeline.workspace import Workspace
from every9d.pipeline.workspace.stored import PoseRecord, QueueRow, SecondOpinion

# the reason an acceptance of the second opinion records (undo swaps the two placements back by it)
SECOND_OPINION_REASON = "second opinion"


def verification_queue(ws: Workspace, iteration: int | None = None) -> list[QueueRow]:
    """Videos of the iteration with an alignment attempt (done or failed) and no decision yet, in
    verification order (`loop.queue_key`): most confident first, flagged after, failed last."""
    iteration = iteration or ws.current_iteration()
    if iteration is None:
        return []
    rows = ws.queue_rows(iteration)
    rows.sort(key=lambda r: queue_key(r.ok, bool(r.flagged), r.confidence, r.video_id))
    return rows


def pending_verification(ws: Workspace, iteration: int | None = None) -> list[str]:
    """The video ids of `verification_queue`, in its order."""
    return [r.video_id for r in verification_queue(ws, iteration)]


@dataclass
class _Iteration:
    """What a decision is checked against: read once per import, not once per decision."""

    iteration: int | None
    assigned: set[str]
    align_status: dict[str, str]
    align_error: dict[str, str | None]
    has_pose: set[str]
    reasons: dict[str, str | None]

    @classmethod
    def read(cls, ws: Workspace) -> _Iteration:
        """Only the columns the checks need: no transform, score or artifact is parsed."""
        it = ws.current_iteration()
        if it is None:
            return cls(None, set(), {}, {}, set(), {})
        rows = ws.stage_statuses("align", it)
        return cls(
            it,
            set(ws.assignments(it)),
            {v: s for v, (s, _) in rows.items()},
            {v: e for v, (_, e) in rows.items()},
            ws.posed_videos(it),
            ws.alignment_reasons(it),
        )

    def problem(self, video_id: str, decision: DecisionKind) -> str | None:
        if video_id not in self.assigned:
            return f"'{video_id}' is not part of the current iteration ({self.iteration})"
        if video_id not in self.has_pose and self.align_status.get(video_id, "pending") == "pending":
            return f"'{video_id}' has no alignment yet"
        if decision == "accept" and video_id not in self.has_pose:
            why = self.reasons.get(video_id) or self.align_error.get(video_id) or "not ok"
            return f"'{video_id}' has no propagated pose to accept (alignment failed: {why})"
        return None


def decide(ws: Workspace, video_id: str, decision: DecisionKind, reason: str | None, who: str) -> str | None:
    """Record one verification decision (committed at once); returns None, or why it was not applicable."""
    if decision not in DECISIONS:
        raise InputError(f"decision for '{video_id}': expected one of {', '.join(DECISIONS)}, got {decision!r}")
    it = ws.current_iteration()
    if it is None or ws.reference_of(it, video_id) is None:
        return f"'{video_id}' is not part of the current iteration ({it})"
    row = ws.stage_row("align", video_id, it)
    pose = ws.pose(it, video_id)
    if pose is None and (row is None or row.status == "pending"):
        return f"'{video_id}' has no alignment yet"
    if decision == "accept" and pose is None:
        a = ws.alignment(it, video_id)
        why = (a.reason if a else None) or (row.error if row else None) or "not ok"
        return f"'{video_id}' has no propagated pose to accept (alignment failed: {why})"
    with ws.transaction():
        ws.write_decision(it, video_id, decision, reason, who)
    return None


def swap_second_opinion(ws: Workspace, iteration: int, video_id: str) -> None:
    """Make the second opinion the video's pose and the pose its second opinion (self-inverse: undo
    swaps them back). Raises InputError when the video has no pose or no second opinion."""
    pose, second = ws.pose(iteration, video_id), ws.second_opinion(iteration, video_id)
    if pose is None or second is None:
        raise InputError(f"'{video_id}' has no second opinion to take")
    with ws.transaction():
        ws.write_pose(PoseRecord(video_id, iteration, pose.kind, second.world_from_obj, second.extent, pose.n_frames))
        # the relation is symmetric (each is the other with TOP reversed), so the kind stays
        ws.write_second_opinion(SecondOpinion(video_id, iteration, second.kind, pose.world_from_obj, pose.extent, None))


def take_second_opinion(ws: Workspace, video_id: str, who: str) -> str | None:
    """Accept the video with its second opinion's pose (`swap_second_opinion`, then an acceptance with
    reason SECOND_OPINION_REASON, one transaction); returns None, or why it was not applicable."""
    it = ws.current_iteration()
    if it is None or ws.reference_of(it, video_id) is None:
        return f"'{video_id}' is not part of the current iteration ({it})"
    if ws.pose(it, video_id) is None or ws.second_opinion(it, video_id) is None:
        return f"'{video_id}' has no second opinion to take"
    with ws.transaction():
        swap_second_opinion(ws, it, video_id)
        ws.write_decision(it, video_id, "accept", SECOND_OPINION_REASON, who)
    return None


def undo_decision(ws: Workspace, iteration: int, video_id: str) -> None:
    """Delete the video's decision; an accepted second opinion gives the shown pose back first."""
    with ws.transaction():
        d = ws.decision(iteration, video_id)
        if d is not None and d.decision == "accept" and d.reason == SECOND_OPINION_REASON:
            swap_second_opinion(ws, iteration, video_id)
        ws.delete_decision(iteration, video_id)


def import_decisions(ws: Workspace, path: str | Path, who: str = "verifier") -> tuple[int, list[str]]:
    """Apply a decisions JSONL file {"video_id", "decision", "reason"?} (validated first), in
    transactions of at most IMPORT_BATCH decisions. Returns (number applied, notes about skipped lines)."""
    lines = read_decisions(path)
    state = _Iteration.read(ws)
    applied, notes = 0, []
    for start in range(0, len(lines), IMPORT_BATCH):
        with ws.transaction():
            for line in lines[start : start + IMPORT_BATCH]:
                problem = state.problem(line.video_id, line.decision)
                if problem:
                    notes.append(f"{line.where}: skipped: {problem}")
                    continue
                assert state.iteration is not None
                ws.write_decision(state.iteration, line.video_id, line.decision, line.reason, who)
                applied += 1
    return applied, notes
