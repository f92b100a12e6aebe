"""What the loop cost people: the effort ledger summed up (`every9d effort`, `every9d status`, the export).

Human time is the seconds recorded with each person's action (the tools measure them; a file's lines
may carry them). Simulated actions are counted as actions but never as human time; actions recorded
before the ledger (schema < 10) or without seconds count as actions with unknown time. The projection
applies this workspace's rates to the paper's 109K input videos, next to the paper's 199 human hours.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from every9d.pipeline.workspace import Workspace
from every9d.pipeline.workspace.stored import EffortEntry

PAPER_VIDEOS = 109_000  # Every9D-21M's input videos
PAPER_ACCEPTED = 81_600
PAPER_HOURS = 199.0
SCHEMA = "every9d.effort/1"


@dataclass(frozen=True)
class TimeStats:
    """Count of actions, how many had measured seconds, and the seconds' total, median and 90th percentile."""

    count: int
    timed: int
    total_s: float
    median_s: float | None
    p90_s: float | None

    @classmethod
    def of(cls, entries: list[EffortEntry]) -> TimeStats:
        sec = np.asarray([e.seconds for e in entries if e.seconds is not None], dtype=np.float64)
        if not len(sec):
            return cls(len(entries), 0, 0.0, None, None)
        return cls(len(entries), len(sec), float(sec.sum()), float(np.median(sec)), float(np.quantile(sec, 0.9)))


@dataclass(frozen=True)
class EffortSummary:
    videos: int  # input videos of the workspace
    accepted: int  # videos whose latest decision is accept (references, verified, auto-accepted)
    auto_accepted: int
    human_seconds: float
    human_actions: int  # annotations, reviews and decisions by people (undos not counted as actions)
    untimed_actions: int  # of those, without measured seconds
    simulated_actions: int
    annotations: TimeStats
    reviews: TimeStats
    decisions: dict[str, TimeStats]  # by mode (single, grid, audit, file, unknown)
    people: dict[str, dict] = field(default_factory=dict)  # who -> {"actions", "seconds"}
    simulated_by_action: dict[str, int] = field(default_factory=dict)  # annotation / decision -> count
    auto_bounds: list[dict] = field(default_factory=list)  # each auto-acceptance: threshold, bound, accepted

    @property
    def human_hours(self) -> float:
        return self.human_seconds / 3600.0

    def per_accepted(self, n: float) -> float | None:
        return n / self.accepted if self.accepted else None

    @property
    def decisions_total(self) -> int:
        return sum(s.count for s in self.decisions.values())

    @property
    def projected_hours(self) -> float | None:
        """This workspace's human seconds per input video, applied to the paper's 109K videos."""
        return self.human_seconds / self.videos * PAPER_VIDEOS / 3600.0 if self.videos else None

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(
            schema=SCHEMA,
            human_hours=self.human_hours,
            decisions_per_accepted=self.per_accepted(self.decisions_total),
            annotations_per_accepted=self.per_accepted(self.annotations.count),
            human_seconds_per_accepted=self.per_accepted(self.human_seconds),
            projected_hours_109k=self.projected_hours,
            paper={"videos": PAPER_VIDEOS, "accepted": PAPER_ACCEPTED, "hours": PAPER_HOURS},
        )
        return d

    def line(self) -> str:
        """The one-line summary `every9d status` prints."""
        per = self.per_accepted(self.human_seconds)
        sim = f", {self.simulated_actions} simulated actions (not human time)" if self.simulated_actions else ""
        auto = f", {self.auto_accepted} auto-accepted" if self.auto_accepted else ""
        return (
            f"human effort: {_hms(self.human_seconds)} over {self.human_actions} actions"
            f"{f' ({self.untimed_actions} untimed)' if self.untimed_actions else ''}; {self.accepted} accepted{auto}"
            + (f"; {per:.1f} human-s per accepted video" if per is not None else "")
            + sim
        )

    def table(self) -> str:
        def row(name: str, s: TimeStats) -> str:
            med = "-" if s.median_s is None else f"{s.median_s:.1f}"
            p90 = "-" if s.p90_s is None else f"{s.p90_s:.1f}"
            return f"  {name:28s} {s.count:7d} {s.timed:7d} {med:>9s} {p90:>9s} {s.total_s / 60:10.1f}"

        out = [
            self.line(),
            f"  {'':28s} {'actions':>7s} {'timed':>7s} {'median s':>9s} {'p90 s':>9s} {'total min':>10s}",
            row("reference annotation", self.annotations),
            row("review of an annotation", self.reviews),
        ]
        out += [row(f"decision ({mode})", s) for mode, s in sorted(self.decisions.items())]
        dpa, apa = self.per_accepted(self.decisions_total), self.per_accepted(self.annotations.count)
        if dpa is not None and apa is not None:
            out.append(f"  by people, per accepted video: {dpa:.3f} decisions, {apa:.3f} annotations")
        for who, p in sorted(self.people.items()):
            out.append(f"  {who}: {p['actions']} actions, {_hms(p['seconds'])}")
        for b in self.auto_bounds:
            out.append(
                f"  auto-accepted {b['accepted']} in iteration {b['iteration']} at confidence >= {b['threshold']:.4f} "
                f"(error rate <= {100 * b['bound']:.2f}%, 95% bound from {b['audited']} audited)"
            )
        if self.simulated_by_action:
            sim = self.simulated_by_action
            out.append(
                "  simulated (not human time): "
                + ", ".join(f"{n} {a}s" for a, n in sorted(sim.items()))
                + (
                    f"; per accepted video {sim.get('decision', 0) / self.accepted:.3f} decisions, "
                    f"{sim.get('annotation', 0) / self.accepted:.3f} annotations"
                    if self.accepted
                    else ""
                )
            )
        proj = self.projected_hours
        if not self.human_seconds:
            out.append("  no human time measured yet: nothing to project")
        elif proj is not None:
            out.append(
                f"  at these rates, {PAPER_VIDEOS:,} videos would take {proj:.1f} human hours "
                f"(the paper: {PAPER_HOURS:g} h for {PAPER_ACCEPTED:,} accepted)"
            )
        return "\n".join(out)


def _hms(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min" if h else f"{m} min {s:02d} s"


def effort_summary(ws: Workspace) -> EffortSummary:
    entries = ws.effort_entries()
    human = [e for e in entries if not e.simulated and e.action != "undo"]
    undos = [e for e in entries if not e.simulated and e.action == "undo"]
    counts = ws.final_decision_counts_all()
    people: dict[str, dict] = {}
    for e in human + undos:
        p = people.setdefault(e.who, {"actions": 0, "seconds": 0.0})
        p["actions"] += e.action != "undo"
        p["seconds"] += e.seconds or 0.0
    modes = sorted({e.mode for e in human if e.action == "decision"})
    autos = ws.auto_accepts()
    return EffortSummary(
        videos=ws.video_count(),
        accepted=counts.get("accept", 0),
        auto_accepted=ws.auto_accepted_count(),
        human_seconds=float(sum(e.seconds or 0.0 for e in human + undos)),
        human_actions=len(human),
        untimed_actions=sum(e.seconds is None for e in human),
        simulated_actions=sum(e.simulated and e.action != "undo" for e in entries),
        annotations=TimeStats.of([e for e in human if e.action == "annotation"]),
        reviews=TimeStats.of([e for e in human if e.action == "review"]),
        decisions={m: TimeStats.of([e for e in human if e.action == "decision" and e.mode == m]) for m in modes},
        people=people,
        simulated_by_action={
            a: sum(e.simulated and e.action == a for e in entries)
            for a in ("annotation", "decision")
            if any(e.simulated and e.action == a for e in entries)
        },
        auto_bounds=[asdict(a) for a in autos],
    )


def effort_curve(ws: Workspace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cumulative human minutes, cumulative person actions incl. simulated, accepted so far) after each
    ledger line: an acceptance by a person (a reference's annotation is its acceptance) adds one, an
    undone acceptance or annotation takes it back; auto-acceptances join at their time."""
    events: list[tuple[str, int, float, int, int]] = []  # (at, order, seconds, actions, accepted delta)
    for k, e in enumerate(ws.effort_entries()):
        if e.action == "undo":
            delta = -int(e.outcome in ("accept", "annotation"))
        else:
            delta = int(e.action == "annotation" or (e.action == "decision" and e.outcome == "accept"))
        sec = 0.0 if e.simulated else (e.seconds or 0.0)
        events.append((e.at, k, sec, int(e.action != "undo"), delta))
    for a in ws.auto_accepts():
        events.append((a.at, 1 << 40, 0.0, 0, a.accepted))
    events.sort(key=lambda x: (x[0], x[1]))
    minutes = np.cumsum([0.0] + [x[2] for x in events]) / 60.0
    actions = np.cumsum([0] + [x[3] for x in events])
    accepted = np.cumsum([0] + [x[4] for x in events])
    return minutes, actions, accepted


def effort_plot(ws: Workspace, out: str | Path, summary: EffortSummary | None = None) -> Path:
    """Accepted videos against cumulative human minutes, and against person actions (simulated included)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = summary or effort_summary(ws)
    minutes, acts, acc = effort_curve(ws)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    axes[0].step(minutes, acc, where="post")
    axes[0].set_xlabel("cumulative human minutes (measured)")
    axes[0].set_ylabel("accepted videos")
    axes[0].set_title(f"{summary.human_hours:.2f} human hours, {summary.accepted} accepted")
    axes[1].step(acts, acc, where="post", color="tab:orange")
    axes[1].set_xlabel("person actions (simulated included)")
    axes[1].set_title(f"{summary.auto_accepted} auto-accepted (no action)")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def effort_json(summary: EffortSummary) -> str:
    return json.dumps(summary.to_dict(), indent=1, sort_keys=True)
