"""The audited fast lane (stage 5's shortcut): a person verifies a uniform random sample of the
iteration's confident alignments, and the items above the confidence that the sample certifies are
accepted without a person (`every9d.loop.audit` has the rules and the statistics).

    draw_audit     the population (undecided, unflagged alignments with a pose) in a random order of a
                   seed, the first N of it drawn; a later draw extends the same order (still uniform)
    audit_status   the sample's verdicts so far
    auto_accept    the threshold search on the verdicts, and the acceptances it allows (mode "auto")

Audit items are shown first by the verification tool (`verification_queue`) and their decisions are
recorded with mode "audit"; `every9d audit WS --from-file` imports verdicts made elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from every9d.errors import InputError
from every9d.loop.audit import DEFAULT_MAX_ERROR, LEVEL, ThresholdChoice, audit_error, audit_order, choose_threshold
from every9d.pipeline.stages.verify import import_decisions
from every9d.pipeline.workspace import Workspace
from every9d.pipeline.workspace.stored import AuditInfo, AutoAccept

AUTO_WHO = "auto (audited fast lane)"


def _current(ws: Workspace) -> int:
    it = ws.current_iteration()
    if it is None:
        raise InputError(f"{ws.path}: no iteration yet (run `every9d cluster`, then `every9d align`)")
    return it


def audit_population(ws: Workspace, iteration: int) -> list[tuple[str, float]]:
    """(video_id, confidence) of the items a fast lane could accept: undecided alignments with a pose and a
    confidence that the cycle checks did not flag, in video-id order."""
    rows = [r for r in ws.queue_rows(iteration) if r.ok and not r.flagged and r.confidence is not None]
    return sorted((r.video_id, float(r.confidence)) for r in rows if r.confidence is not None)


def draw_audit(ws: Workspace, sample: int, seed: int = 0) -> AuditInfo:
    """Draw `sample` more audit items of the current iteration. The first draw fixes the population and
    its random order (of `seed`); a later one takes the next items of that order (its seed must match)."""
    if isinstance(sample, bool) or not isinstance(sample, int) or sample < 1:
        raise InputError(f"audit: --sample must be a whole number >= 1, got {sample!r}")
    it = _current(ws)
    with ws.transaction():
        info = ws.audit(it)
        if info is None:
            population = audit_population(ws, it)
            if not population:
                raise InputError(
                    f"iteration {it}: nothing to audit (no undecided, unflagged alignment with a pose; run `every9d align`)"
                )
            conf = dict(population)
            order = audit_order([v for v, _ in population], seed)
            ws.write_audit_population(it, seed, [(v, conf[v]) for v in order], min(sample, len(order)))
        else:
            if info.seed != seed:
                raise InputError(
                    f"iteration {it}: its audit was drawn with --seed {info.seed}; a further --sample extends that "
                    f"draw (pass --seed {info.seed})"
                )
            ws.set_audit_drawn(it, min(info.drawn + sample, info.population))
        out = ws.audit(it)
    assert out is not None
    return out


@dataclass(frozen=True)
class AuditVerdict:
    video_id: str
    confidence: float  # when drawn
    decision: str | None  # None: not verified yet
    reason: str | None

    @property
    def error(self) -> bool | None:
        return None if self.decision is None else audit_error(self.decision, self.reason)


def audit_status(ws: Workspace, iteration: int | None = None) -> tuple[AuditInfo | None, list[AuditVerdict]]:
    """The iteration's audit and its sample's verdicts (in draw order)."""
    it = iteration or _current(ws)
    info = ws.audit(it)
    if info is None:
        return None, []
    decisions = ws.decisions(it)
    out = []
    for vid, conf in ws.audit_sample(it):
        d = decisions.get(vid)
        out.append(AuditVerdict(vid, conf, None if d is None else d.decision, None if d is None else d.reason))
    return info, out


def import_audit(ws: Workspace, path: str | Path, who: str = "verifier") -> tuple[int, list[str]]:
    """Audit verdicts from a decisions file (the format of `every9d verify --from-file`), for audit items only."""
    it = _current(ws)
    items = ws.audit_items(it)
    if not items:
        raise InputError(f"iteration {it}: no audit drawn yet (run `every9d audit {ws.path} --sample N` first)")
    return import_decisions(ws, path, who, mode="audit", only=items, only_what=f"an audit item of iteration {it}")


@dataclass(frozen=True)
class AutoAcceptReport:
    iteration: int
    choice: ThresholdChoice
    accepted: int  # items accepted now
    candidates: int  # undecided, unflagged items of the audit's population (before accepting)
    below: int  # of those, the ones left to people (under the threshold)
    population_above_failed: int  # population items at or above the first failed step's threshold
    population: int
    workspace: str = "WS"  # named in the next command

    def lines(self) -> list[str]:
        c = self.choice
        pct = f"{100 * c.max_error:g}%"
        out = []
        if c.threshold is None:
            out.append(
                f"auto-accepted 0 items: no confidence threshold has a {LEVEL:.0%} bound of the error rate <= {pct}"
            )
        else:
            out.append(
                f"auto-accepted {self.accepted} items at confidence >= {c.threshold:.4f}: their error rate is "
                f"<= {100 * (c.bound or 0):.2f}% (exact {LEVEL:.0%} bound from {c.errors} errors in the {c.audited} "
                f"audited items at or above it; asked <= {pct})"
            )
        out.append(f"{self.below} items left to people, in confidence order (`every9d verify {self.workspace}`)")
        failed = c.failed
        if failed is not None and c.more_needed is not None:
            out.append(
                f"the next threshold (confidence >= {failed.threshold:.4f}: {failed.errors} errors in {failed.audited} "
                f"audited, bound {100 * failed.bound:.2f}%) would pass with {c.more_needed} more right audit verdicts "
                f"at or above it (about {self.draws_for(c.more_needed)} more drawn: `every9d audit --sample`)"
            )
        elif not c.tests and c.more_needed:
            out.append(
                f"no threshold can pass at {pct} even with every audit verdict right: about {c.more_needed} more "
                "right audit verdicts are needed (`every9d audit --sample`)"
            )
        elif failed is None and c.tests:
            out.append("every audited confidence passed: a larger sample can certify lower ones")
        return out

    def draws_for(self, right_verdicts: int) -> int:
        """Draws expected to land that many items at or above the first failed step (uniform sampling)."""
        share = self.population_above_failed / max(self.population, 1)
        return int(round(right_verdicts / share)) if share > 0 else right_verdicts


def auto_accept(ws: Workspace, max_error: float = DEFAULT_MAX_ERROR, dry_run: bool = False) -> AutoAcceptReport:
    """Accept (mode "auto", who AUTO_WHO, the bound in the reason) every undecided, unflagged item of the
    audit's population whose confidence is at or above the threshold the audit certifies for `max_error`.
    Refused without an audit, or while an audit item has no verdict (a partial sample is not uniform)."""
    it = _current(ws)
    info, verdicts = audit_status(ws, it)
    if info is None:
        raise InputError(
            f"iteration {it}: nothing is accepted without an audit (run `every9d audit {ws.path} --sample N` and "
            "verify the audit items first)"
        )
    open_items = [v.video_id for v in verdicts if v.decision is None]
    if open_items:
        raise InputError(
            f"iteration {it}: {len(open_items)} of the {len(verdicts)} audit items have no verdict yet (e.g. "
            f"'{open_items[0]}'); verify them first (`every9d verify {ws.path}` shows them first)"
        )
    drawn = {v.video_id: v.confidence for v in verdicts}
    population = ws.audit_population(it)
    # the candidates: the population's undecided items, unflagged, with the alignment that was drawn (same confidence)
    now_rows = {r.video_id: r for r in ws.queue_rows(it)}
    candidates = []
    for vid, _, conf in population:
        r = now_rows.get(vid)
        if vid in drawn or r is None or not r.ok or r.flagged or r.confidence != conf:
            continue
        candidates.append((vid, conf))
    choice = choose_threshold(
        [(v.confidence, bool(v.error)) for v in verdicts],
        [c for _, _, c in population],
        max_error,
        accepting=[c for _, c in candidates],
    )
    take = [] if choice.threshold is None else [v for v, c in candidates if c >= choice.threshold]
    failed = choice.failed
    above_failed = 0 if failed is None else sum(c >= failed.threshold for _, _, c in population)
    report = AutoAcceptReport(
        it, choice, len(take), len(candidates), len(candidates) - len(take), above_failed, info.population, str(ws.path)
    )
    if dry_run or not take or choice.threshold is None or choice.bound is None:
        return report
    reason = (
        f"auto-accept: confidence >= {choice.threshold:.6f}, error rate <= {choice.bound:.4f} "
        f"(exact {LEVEL:.0%} bound, {choice.errors} errors in {choice.audited} audited)"
    )
    with ws.transaction():
        for vid in take:
            ws.write_decision(it, vid, "accept", reason, AUTO_WHO, mode="auto")
        ws.write_auto_accept(
            AutoAccept(it, choice.threshold, choice.bound, max_error, choice.audited, choice.errors, len(take))
        )
    return report
