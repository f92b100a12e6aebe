"""The human-effort ledger (every person's action, append-only) and the audited fast lane's records
(each iteration's audit population and sample, and the auto-acceptances). Storage only: the rules are
`every9d.loop.audit` and `every9d.pipeline.stages.audit`."""

from __future__ import annotations

from collections.abc import Sequence

from every9d.errors import InputError
from every9d.pipeline.workspace.store import Store, now
from every9d.pipeline.workspace.stored import (
    EFFORT_ACTIONS,
    EFFORT_MODES,
    AuditInfo,
    AutoAccept,
    EffortAction,
    EffortEntry,
    EffortMode,
)


class Ledger(Store):
    """The effort ledger, the audits and the auto-acceptances."""

    def record_effort(
        self,
        action: EffortAction,
        mode: EffortMode,
        who: str,
        iteration: int | None,
        video_id: str | None,
        outcome: str | None,
        seconds: float | None,
        batch: str | None = None,
    ) -> None:
        """Append one human action to the ledger (never updated or deleted: an undone decision's time
        was spent all the same). `batch` names the request it came with (a grid page's decisions)."""
        if action not in EFFORT_ACTIONS:
            raise InputError(f"effort: action must be one of {', '.join(EFFORT_ACTIONS)}, got {action!r}")
        if mode not in EFFORT_MODES:
            raise InputError(f"effort: mode must be one of {', '.join(EFFORT_MODES)}, got {mode!r}")
        if seconds is not None and not (seconds >= 0 and seconds < float("inf")):
            raise InputError(f"effort of '{video_id}': seconds must be a finite number >= 0, got {seconds!r}")
        self._write(
            "INSERT INTO effort(action, mode, who, iteration, video_id, outcome, seconds, at, batch) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                action,
                mode,
                who,
                iteration,
                video_id,
                outcome,
                None if seconds is None else float(seconds),
                now(),
                batch,
            ),
        )

    def effort_entries(self) -> list[EffortEntry]:
        """The whole ledger, in the order it was written."""
        rows = self._rows(
            "SELECT action, mode, who, iteration, video_id, outcome, seconds, at, batch FROM effort ORDER BY id"
        )
        return [EffortEntry(*r) for r in rows]

    def batch_recorded(self, batch: str) -> bool:
        """Whether actions of the request `batch` are in the ledger already (a re-sent request)."""
        return self._one("SELECT 1 FROM effort WHERE batch = ? LIMIT 1", (batch,)) is not None

    def last_actions_of(
        self, who: str, iteration: int, action: EffortAction, modes: Sequence[str], limit: int = 500
    ) -> list[EffortEntry]:
        """The person's latest actions of one kind in the iteration, made in `modes`, newest first (their undo)."""
        marks = ", ".join("?" * len(modes))
        rows = self._rows(
            "SELECT action, mode, who, iteration, video_id, outcome, seconds, at, batch FROM effort "
            f"WHERE who = ? AND iteration = ? AND action = ? AND mode IN ({marks}) ORDER BY id DESC LIMIT ?",
            (who, iteration, action, *modes, limit),
        )
        return [EffortEntry(*r) for r in rows]

    # ---- audits ---------------------------------------------------------------------------
    def audit(self, iteration: int) -> AuditInfo | None:
        row = self._one(
            "SELECT iteration, seed, population, drawn, drawn_at FROM audits WHERE iteration = ?", (iteration,)
        )
        return None if row is None else AuditInfo(*row)

    def write_audit_population(self, iteration: int, seed: int, order: Sequence[tuple[str, float]], drawn: int) -> None:
        """The iteration's audit population, in its random order ((video_id, confidence) by rank), and the
        first sample's size. An iteration has one population: a later draw extends `drawn`."""
        if self.audit(iteration) is not None:
            raise InputError(f"iteration {iteration} already has an audit population")
        self._write(
            "INSERT INTO audits(iteration, seed, population, drawn, drawn_at) VALUES (?, ?, ?, ?, ?)",
            (iteration, int(seed), len(order), int(drawn), now()),
        )
        self.db.executemany(
            "INSERT INTO audit_population(iteration, video_id, rank, confidence) VALUES (?, ?, ?, ?)",
            [(iteration, vid, rank, float(conf)) for rank, (vid, conf) in enumerate(order)],
        )

    def set_audit_drawn(self, iteration: int, drawn: int) -> None:
        self._write("UPDATE audits SET drawn = ?, drawn_at = ? WHERE iteration = ?", (int(drawn), now(), iteration))

    def audit_sample(self, iteration: int) -> list[tuple[str, float]]:
        """(video_id, confidence when drawn) of the iteration's audit items, in draw order."""
        return self._rows(
            "SELECT p.video_id, p.confidence FROM audit_population p JOIN audits a ON a.iteration = p.iteration "
            "WHERE p.iteration = ? AND p.rank < a.drawn ORDER BY p.rank",
            (iteration,),
        )

    def audit_items(self, iteration: int) -> set[str]:
        return {v for v, _ in self.audit_sample(iteration)}

    def audit_population(self, iteration: int) -> list[tuple[str, int, float]]:
        """(video_id, rank, confidence when drawn) of the whole population, in rank order."""
        return self._rows(
            "SELECT video_id, rank, confidence FROM audit_population WHERE iteration = ? ORDER BY rank", (iteration,)
        )

    def write_auto_accept(self, record: AutoAccept) -> None:
        self._write(
            "INSERT INTO auto_accepts(iteration, threshold, bound, max_error, audited, errors, accepted, at) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (
                record.iteration,
                record.threshold,
                record.bound,
                record.max_error,
                record.audited,
                record.errors,
                record.accepted,
                now(),
            ),
        )

    def auto_accepts(self) -> list[AutoAccept]:
        rows = self._rows(
            "SELECT iteration, threshold, bound, max_error, audited, errors, accepted, at FROM auto_accepts ORDER BY id"
        )
        return [AutoAccept(*r) for r in rows]
