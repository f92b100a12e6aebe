"""Where a workspace stands: counts per stage and iteration, as a table and as a PNG plot."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from every9d.pipeline.stages import pending_verification
from every9d.pipeline.workspace import Workspace


@dataclass
class IterationCounts:
    iteration: int
    status: str
    videos: int
    clusters: int
    references_annotated: int
    references_pending: int
    aligned: int
    align_failed: int
    accept: int
    skip: int
    filter: int
    undecided: int

    def fractions(self) -> dict[str, float]:
        n = max(self.videos, 1)
        return {k: getattr(self, k) / n for k in ("accept", "skip", "filter", "undecided")}


def reconstruct_counts(ws: Workspace) -> dict[str, int]:
    counts = {"videos": ws.video_count(), "done": 0, "failed": 0, **ws.stage_counts("reconstruct")}
    counts["pending"] = counts["videos"] - counts["done"] - counts["failed"]
    return counts


def iteration_counts(ws: Workspace) -> list[IterationCounts]:
    """Counts per iteration, by aggregate queries (no row of a video is read into Python)."""
    out = []
    for it in ws.iterations():
        videos = ws.assignment_count(it)
        align = ws.stage_counts("align", it)
        dec = ws.decision_counts(it, assigned_only=True)
        out.append(
            IterationCounts(
                iteration=it,
                status=ws.iteration_info(it).status,
                videos=videos,
                clusters=ws.cluster_count(it),
                references_annotated=ws.annotation_count(it),
                references_pending=len(ws.pending_reference_rows(it)),
                aligned=align.get("done", 0),
                align_failed=align.get("failed", 0),
                accept=dec.get("accept", 0),
                skip=dec.get("skip", 0),
                filter=dec.get("filter", 0),
                undecided=videos - sum(dec.values()),
            )
        )
    return out


def _table(head: list[str], rows: list[list]) -> str:
    widths = [max(len(str(r[i])) for r in rows + [head]) for i in range(len(head))]
    fmt = lambda r: "  ".join(str(c).rjust(w) if i else str(c).ljust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    return "\n".join([fmt(head), "  ".join("-" * w for w in widths)] + [fmt(r) for r in rows])


def status_table(ws: Workspace) -> str:
    rc = reconstruct_counts(ws)
    lines = [
        f"workspace {ws.path}: {rc['videos']} videos ({ws.format} data at {ws.data_root})",
        f"reconstruct: {rc['done']} done, {rc['failed']} failed, {rc['pending']} pending",
        "",
    ]
    its = iteration_counts(ws)
    if not its:
        return "\n".join(lines + ["no iteration yet (run `every9d cluster --budget N`)"])
    head = [
        "iteration",
        "state",
        "videos",
        "clusters",
        "refs done",
        "refs todo",
        "aligned",
        "align failed",
        "accept",
        "skip",
        "filter",
        "undecided",
    ]
    rows: list[list] = [
        [
            c.iteration,
            c.status,
            c.videos,
            c.clusters,
            c.references_annotated,
            c.references_pending,
            c.aligned,
            c.align_failed,
            c.accept,
            c.skip,
            c.filter,
            c.undecided,
        ]
        for c in its
    ]
    lines.append(_table(head, rows))
    cur = ws.current_iteration()
    todo = len(pending_verification(ws, cur))
    if todo:
        lines.append(f"\n{todo} videos of iteration {cur} await verification (`every9d verify`)")
    return "\n".join(lines)


def verification_table(ws: Workspace) -> str:
    """The paper's verification statistics: accept / skip / filter % per iteration and in total
    (total = each video's final decision over all videos that entered the loop)."""
    its = iteration_counts(ws)
    rows = []
    for c in its:
        f = c.fractions()
        rows.append(
            [
                _ordinal(c.iteration),
                f"{100 * f['accept']:.1f}%",
                f"{100 * f['skip']:.1f}%",
                f"{100 * f['filter']:.1f}%",
                str(c.videos),
            ]
        )
    final = ws.final_decision_counts(1) if its else {}
    n_entered = ws.assignment_count(1) if its else 0
    n = max(n_entered, 1)
    rows.append(
        [
            "Total",
            f"{100 * final.get('accept', 0) / n:.1f}%",
            f"{100 * final.get('skip', 0) / n:.1f}%",
            f"{100 * final.get('filter', 0) / n:.1f}%",
            str(n_entered),
        ]
    )
    return _table(["Iter.", "Accept", "Skipped", "Filtered", "videos"], rows)


def _ordinal(i: int) -> str:
    return f"{i}{ {1: 'st', 2: 'nd', 3: 'rd'}.get(i if i < 20 else i % 10, 'th') }"


def status_plot(ws: Workspace, path: str | Path | None = None) -> Path:
    """Stacked bars of accept / skip / filter / undecided per iteration, written to WS/status.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from every9d.cache import atomic_write

    path = Path(path) if path else ws.path / "status.png"
    its = iteration_counts(ws)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    labels = [str(c.iteration) for c in its] or ["-"]
    bottom = [0] * len(its)
    colors = {"accept": "#2e8b57", "skip": "#f0a030", "filter": "#c0392b", "undecided": "#9e9e9e"}
    for key, color in colors.items():
        vals = [getattr(c, key) for c in its]
        ax.bar(labels[: len(vals)], vals, bottom=bottom, color=color, label=key)
        bottom = [b + v for b, v in zip(bottom, vals)]
    rc = reconstruct_counts(ws)
    ax.set_xlabel("iteration")
    ax.set_ylabel("videos")
    ax.set_title(f"{rc['videos']} videos: {rc['done']} reconstructed, {rc['failed']} failed")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100))
    plt.close(fig)
    return path
