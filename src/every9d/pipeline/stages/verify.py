"""Stage 5: a person (or the simulation) accepts, skips (re-clustered next iteration) or filters (leaves
for good) every aligned video, in the order of the verification queue."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from every9d.errors import InputError
from every9d.loop import queue_key
from every9d.loop.policy import DECISIONS, SECOND_OPINION_REASON, DecisionKind
from every9d.pipeline.imports import IMPORT_BATCH, read_decisions
from every9d.pipeline.workspace import Workspace
from every9d.pipeline.workspace.stored import EffortMode, PoseRecord, QueueRow, SecondOpinion


def verification_queue(ws: Workspace, iteration: int | None = None) -> list[QueueRow]:
    """Videos of the iteration with an alignment attempt (done or failed) and no decision yet, in
    verification order: the audit sample's items first (`every9d audit`, in draw order: the fast lane
    waits for their verdicts), then `loop.queue_key`'s: most confident first, flagged after, failed last."""
    iteration = iteration or ws.current_iteration()
    if iteration is None:
        return []
    rows = ws.queue_rows(iteration)
    drawn = {v: k for k, (v, _) in enumerate(ws.audit_sample(iteration))}
    rows = [dataclasses.replace(r, audit=True) if r.video_id in drawn else r for r in rows]
    rows.sort(
        key=lambda r: (
            (0, drawn[r.video_id]) if r.audit else (1, 0),
            queue_key(r.ok, bool(r.flagged), r.confidence, r.video_id),
        )
    )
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
        return decision_problem(
            video_id,
            decision,
            self.iteration,
            video_id in self.assigned,
            video_id in self.has_pose,
            self.align_status.get(video_id, "pending"),
            lambda: self.reasons.get(video_id) or self.align_error.get(video_id),
        )


def decision_problem(
    video_id: str,
    decision: DecisionKind,
    iteration: int | None,
    assigned: bool,
    has_pose: bool,
    align_status: str,
    failure,
) -> str | None:
    """Why a decision on `video_id` does not apply (None: it does): not in the iteration, not aligned yet,
    or an acceptance without a pose (`failure()`: the alignment's reason, read only then)."""
    if not assigned:
        return f"'{video_id}' is not part of the current iteration ({iteration})"
    if not has_pose and align_status == "pending":
        return f"'{video_id}' has no alignment yet"
    if decision == "accept" and not has_pose:
        return f"'{video_id}' has no propagated pose to accept (alignment failed: {failure() or 'not ok'})"
    return None


def record_decision(
    ws: Workspace,
    iteration: int,
    video_id: str,
    decision: DecisionKind,
    reason: str | None,
    who: str,
    mode: EffortMode,
    seconds: float | None = None,
    batch: str | None = None,
) -> None:
    """Store a person's (or the simulation's) decision and its line in the effort ledger, together."""
    with ws.transaction():
        ws.write_decision(iteration, video_id, decision, reason, who, mode=mode, seconds=seconds)
        ws.record_effort("decision", mode, who, iteration, video_id, decision, seconds, batch)


def decide(
    ws: Workspace,
    video_id: str,
    decision: DecisionKind,
    reason: str | None,
    who: str,
    *,
    mode: EffortMode,
    seconds: float | None = None,
    batch: str | None = None,
) -> str | None:
    """Record one verification decision (committed at once, with its ledger line); returns None, or why
    it was not applicable. `mode` says how the person made it, `seconds` what it took (None: unmeasured),
    `batch` the request it came with (a grid page's decisions are undone together)."""
    if decision not in DECISIONS:
        raise InputError(f"decision for '{video_id}': expected one of {', '.join(DECISIONS)}, got {decision!r}")
    it = ws.current_iteration()
    assigned = it is not None and ws.reference_of(it, video_id) is not None
    row = ws.stage_row("align", video_id, it) if assigned and it is not None else None
    has_pose = assigned and it is not None and ws.pose(it, video_id) is not None

    def failure() -> str | None:
        a = ws.alignment(it, video_id) if it is not None else None
        return (a.reason if a else None) or (row.error if row else None)

    problem = decision_problem(video_id, decision, it, assigned, has_pose, row.status if row else "pending", failure)
    if problem is not None or it is None:
        return problem
    record_decision(ws, it, video_id, decision, reason, who, mode, seconds, batch)
    return None


def swap_second_opinion(ws: Workspace, iteration: int, video_id: str) -> None:
    """Make the second opinion the video's pose and the pose its second opinion (self-inverse: undo
    swaps them back). Raises InputError when the video has no pose or no second opinion."""
    pose, second = ws.pose(iteration, video_id), ws.second_opinion(iteration, video_id)
    if pose is None or second is None:
        raise InputError(f"'{video_id}' has no second opinion to take")
    with ws.transaction():
        ws.write_pose(PoseRecord(video_id, iteration, pose.kind, second.world_from_obj, second.extent, pose.n_frames))
        # the relation is symmetric (each is the other's alternative: TOP reversed, the other channel set's,
        # the vote's and the video's own), so the kind stays
        ws.write_second_opinion(SecondOpinion(video_id, iteration, second.kind, pose.world_from_obj, pose.extent, None))


def take_second_opinion(
    ws: Workspace,
    video_id: str,
    who: str,
    *,
    mode: EffortMode,
    seconds: float | None = None,
    batch: str | None = None,
) -> str | None:
    """Accept the video with its second opinion's pose (`swap_second_opinion`, then an acceptance with
    reason SECOND_OPINION_REASON, one transaction); returns None, or why it was not applicable."""
    it = ws.current_iteration()
    if it is None or ws.reference_of(it, video_id) is None:
        return f"'{video_id}' is not part of the current iteration ({it})"
    if ws.pose(it, video_id) is None or ws.second_opinion(it, video_id) is None:
        return f"'{video_id}' has no second opinion to take"
    with ws.transaction():
        swap_second_opinion(ws, it, video_id)
        record_decision(ws, it, video_id, "accept", SECOND_OPINION_REASON, who, mode, seconds, batch)
    return None


def undo_decision(ws: Workspace, iteration: int, video_id: str, who: str, mode: EffortMode) -> None:
    """Delete the video's decision (the ledger keeps the decision's time and adds the undo); an accepted
    second opinion gives the shown pose back first."""
    with ws.transaction():
        d = ws.decision(iteration, video_id)
        if d is not None and d.decision == "accept" and d.reason == SECOND_OPINION_REASON:
            swap_second_opinion(ws, iteration, video_id)
        ws.delete_decision(iteration, video_id)
        ws.record_effort("undo", mode, who, iteration, video_id, None if d is None else d.decision, None)


TOOL_MODES: tuple[EffortMode, ...] = ("single", "grid", "audit")  # the decisions a person makes in the tool


def undoable_decisions(ws: Workspace, iteration: int, who: str) -> list[tuple[str, str]]:
    """(video_id, decision) of the person's latest decision (or grid page) in the verification tool that
    still stands: read from the ledger, so it survives a restart of the tool and follows the person, not
    the page. An earlier one is found once the later ones are undone. [] when there is none."""
    entries = ws.last_actions_of(who, iteration, "decision", TOOL_MODES)
    current = ws.decisions(iteration)
    seen: set[str] = set()
    for k, e in enumerate(entries):
        key = e.batch or f"#{k}"
        if key in seen:
            continue
        seen.add(key)
        group = [x for x in entries if x.batch == e.batch] if e.batch else [e]
        standing = all(
            x.video_id is not None
            and (d := current.get(x.video_id)) is not None
            and d.decision == x.outcome
            and d.who == who
            for x in group
        )
        if standing:
            return [(x.video_id or "", x.outcome or "") for x in group]
    return []


def import_decisions(
    ws: Workspace,
    path: str | Path,
    who: str = "verifier",
    *,
    mode: EffortMode = "file",
    only: set[str] | None = None,
    only_what: str = "",
) -> tuple[int, list[str]]:
    """Apply a decisions JSONL file {"video_id", "decision", "reason"?, "seconds"?, "who"?} (validated
    first), in transactions of at most IMPORT_BATCH decisions. A line's "who" overrides `who`; its
    "seconds" is what the decision took. A line that changes a video's decision replaces it; one that
    repeats it is skipped (so the ledger counts a re-imported file once). `only` restricts the file to those videos (`only_what` names
    them in the note of a line outside). Returns (number applied, notes about skipped lines)."""
    lines = read_decisions(path)
    state = _Iteration.read(ws)
    applied, notes = 0, []
    for start in range(0, len(lines), IMPORT_BATCH):
        with ws.transaction():
            for line in lines[start : start + IMPORT_BATCH]:
                problem = state.problem(line.video_id, line.decision)
                if problem is None and only is not None and line.video_id not in only:
                    problem = f"'{line.video_id}' is not {only_what or 'one of the videos this import takes'}"
                before = None if problem or state.iteration is None else ws.decision(state.iteration, line.video_id)
                if before is not None and (before.decision, before.reason) == (line.decision, line.reason):
                    problem = f"'{line.video_id}' already has this decision (a file imported twice is counted once)"
                if problem:
                    notes.append(f"{line.where}: skipped: {problem}")
                    continue
                assert state.iteration is not None
                record_decision(
                    ws, state.iteration, line.video_id, line.decision, line.reason, line.who or who, mode, line.seconds
                )
                applied += 1
    return applied, notes
