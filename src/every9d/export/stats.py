"""The dataset's figures: viewpoint coverage, categories, verification (`every9d stats`).

- `viewpoints.png`: Mollweide histogram of camera directions in the canonical object frame (the paper's
  viewpoint figure), over all frames; `viewpoints_per_category.png`: the same for the most frequent
  categories. A direction is the unit vector from the box centre to the camera centre in object
  coordinates, -R^T t / |t| for cam_from_obj (R, t). Longitude 0 is the object's front (-BACK), +90 deg
  its LEFT, +-180 deg its back; latitude +90 deg looks down from the TOP. The colour is the density per
  steradian relative to a uniform sphere (1 = uniform), so bins near the poles are not under-counted.
- `categories.png`, `super_categories.png`: accepted videos per category / super-category
  (`every9d.export.categories` says where super-categories come from).
- `verification.png`: decisions per iteration (accepted, skipped, filtered, ...) and the acceptance rate.
- `references.png`: how many references an accepted video was aligned to before it was accepted.
- `report.md` embeds them, with the numbers.

`StatsData` is what the figures need; `stats_from_export(DIR)` reads it from an export (frames.parquet
streamed in batches, stats.json), and another source (a workspace) can fill it the same way.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from every9d.errors import InputError

DPI = 100
SIZES = {  # inches at DPI: the PNGs are these times DPI pixels (see `figure_size`)
    "viewpoints": (10.0, 5.6),
    "categories": (10.0, 8.0),
    "super_categories": (9.0, 5.0),
    "verification": (9.0, 5.0),
    "references": (8.0, 4.5),
}
PER_CATEGORY_COLUMNS = 4


def figure_size(name: str, n_categories: int = 0) -> tuple[int, int]:
    """(width, height) in pixels of a figure; the per-category one grows with its rows of 4 maps."""
    if name == "viewpoints_per_category":
        cols = min(PER_CATEGORY_COLUMNS, max(n_categories, 1))
        rows = -(-max(n_categories, 1) // cols)
        w, h = 3.0 * cols, 1.9 * rows + 1.3
    else:
        w, h = SIZES[name]
    return round(w * DPI), round(h * DPI)


def directions_in_object(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 3) unit vectors from the box centre to the camera, in object coordinates, for cam_from_obj (R, t)."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    c = -np.einsum("nji,nj->ni", R, t)  # camera centre in the object frame: -R^T t
    n = np.linalg.norm(c, axis=1, keepdims=True)
    return c / np.where(n > 0, n, 1.0)


def lon_lat(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Longitude (0 = front = -BACK, +pi/2 = LEFT) and latitude (+pi/2 = TOP) of unit vectors, radians."""
    d = np.asarray(d, dtype=np.float64).reshape(-1, 3)
    return np.arctan2(d[:, 0], -d[:, 1]), np.arcsin(np.clip(d[:, 2], -1.0, 1.0))


@dataclass
class ViewHistogram:
    """Counts of directions in equal-angle longitude x latitude bins."""

    n_lon: int = 72
    n_lat: int = 36
    counts: np.ndarray = field(default=None)  # type: ignore[arg-type]  # None: zeros, set in __post_init__

    def __post_init__(self):
        if self.counts is None:
            self.counts = np.zeros((self.n_lat, self.n_lon), dtype=np.int64)

    @property
    def total(self) -> int:
        return int(self.counts.sum())

    def add(self, directions: np.ndarray) -> None:
        lon, lat = lon_lat(directions)
        i = np.clip(((lat + np.pi / 2) / np.pi * self.n_lat).astype(int), 0, self.n_lat - 1)
        j = np.clip(((lon + np.pi) / (2 * np.pi) * self.n_lon).astype(int), 0, self.n_lon - 1)
        np.add.at(self.counts, (i, j), 1)

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        return np.linspace(-np.pi, np.pi, self.n_lon + 1), np.linspace(-np.pi / 2, np.pi / 2, self.n_lat + 1)

    def coarsened(self, factor: int) -> ViewHistogram:
        """Bins `factor` times wider in both angles (n_lon, n_lat must be divisible by it)."""
        f = int(factor)
        c = self.counts.reshape(self.n_lat // f, f, self.n_lon // f, f).sum(axis=(1, 3))
        return ViewHistogram(self.n_lon // f, self.n_lat // f, c)

    def for_display(self, min_mean: float = 5.0) -> ViewHistogram:
        """The finest of 5, 10, 20 degree bins with at least `min_mean` directions per bin on average
        (20 degrees when even that is sparse): few frames would otherwise show as isolated dots."""
        for f in (1, 2, 4):
            if self.n_lat % f or self.n_lon % f:
                break
            h = self.coarsened(f)
            if self.total >= min_mean * h.counts.size or f == 4:
                return h
        return self

    def density(self) -> np.ndarray:
        """Counts per steradian relative to a uniform sphere (1 = uniform)."""
        lon_e, lat_e = self.edges()
        solid = np.outer(np.diff(np.sin(lat_e)), np.diff(lon_e))  # (n_lat, n_lon) steradians
        if self.total == 0:
            return np.zeros_like(solid)
        return self.counts / self.total / solid * (4 * np.pi)


@dataclass
class StatsData:
    """What the figures show.

    Attributes:
        title: shown on the figures and the report (e.g. the dataset name).
        views: directions of every frame; per_category_views: per category.
        categories: category -> {"videos", "frames", "super_category"}.
        super_category_sources: where the super-categories come from.
        verification: iteration -> decision -> number of videos.
        references: number of references -> number of accepted videos.
        effort: what the loop cost people (`every9d.pipeline.effort`'s JSON), None when unknown.
    """

    title: str
    views: ViewHistogram
    per_category_views: dict[str, ViewHistogram]
    categories: dict[str, dict]
    super_category_sources: list[str]
    verification: dict[int, dict[str, int]]
    references: dict[int, int]
    effort: dict | None = None

    def super_categories(self) -> dict[str, dict]:
        out: dict[str, dict] = {}
        for c in self.categories.values():
            s = out.setdefault(c["super_category"], {"videos": 0, "frames": 0, "categories": 0})
            s["videos"] += c["videos"]
            s["frames"] += c["frames"]
            s["categories"] += 1
        return out


def stats_from_export(export_dir: str | Path) -> StatsData:
    """Read the figures' data from an export folder (frames.parquet streamed, stats.json)."""
    from every9d.export.dataset import STATS_FILE, read_manifest
    from every9d.export.table import iter_frame_batches

    d = Path(export_dir)
    manifest = read_manifest(d)
    try:
        st = json.loads((d / STATS_FILE).read_text())
    except FileNotFoundError:
        raise InputError(f"{d / STATS_FILE}: not found (the export is incomplete)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{d / STATS_FILE}: not a readable JSON file ({exc})") from None
    views, per_cat = ViewHistogram(), dict[str, ViewHistogram]()
    for batch in iter_frame_batches(d / "frames.parquet", columns=["R", "t", "category"]):
        dirs = directions_in_object(batch["R"], batch["t"])
        views.add(dirs)
        cats = np.asarray(batch["category"], dtype=object)
        for c in np.unique(cats):
            per_cat.setdefault(str(c), ViewHistogram()).add(dirs[cats == c])
    try:
        categories = {
            c: {"videos": int(v["videos"]), "frames": int(v["frames"]), "super_category": v["super_category"]}
            for c, v in st["categories"].items()
        }
        verification = {int(k): {str(a): int(b) for a, b in v.items()} for k, v in st["verification"].items()}
        references = {int(k): int(v) for k, v in st["references_per_accepted_video"].items()}
        sources = list(st.get("super_category_sources", []))
        effort = st.get("effort")
        if effort is not None and not isinstance(effort, dict):
            raise TypeError(f"effort must be an object, got {type(effort).__name__}")
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise InputError(f"{d / STATS_FILE}: malformed ({type(exc).__name__}: {exc})") from None
    ds = manifest.get("dataset", {})
    title = f"{ds.get('name', '?')} {ds.get('version', '')}".strip()
    return StatsData(title, views, per_cat, categories, sources, verification, references, effort)


# ----------------------------------------------------------------------------------------------
# Figures


def _figure(name: str, n_categories: int = 0, **kw):
    from matplotlib.figure import Figure

    w, h = figure_size(name, n_categories)
    return Figure(figsize=(w / DPI, h / DPI), dpi=DPI, **kw)


def _mollweide(ax, hist: ViewHistogram, vmax: float, labels: bool = True):
    hist = hist.for_display()
    lon_e, lat_e = hist.edges()
    mesh = ax.pcolormesh(lon_e, lat_e, hist.density(), cmap="viridis", vmin=0.0, vmax=vmax, shading="flat")
    ax.grid(True, color="white", alpha=0.3, linewidth=0.5)
    if labels:
        ax.set_xticks(np.radians([-150, -90, -30, 0, 30, 90, 150]))
        ax.set_xticklabels(["", "right", "", "front", "", "left", ""], color="white", fontsize=8)
    else:
        ax.set_xticklabels([])
        ax.set_yticklabels([])
    return mesh


def _vmax(hists) -> float:
    hists = [h.for_display() for h in hists if h.total]
    top = max((float(np.percentile(h.density()[h.counts > 0], 99)) for h in hists), default=1.0)
    return max(top, 1.0)


def figure_viewpoints(data: StatsData, path: Path) -> Path:
    fig = _figure("viewpoints")
    ax = fig.add_subplot(1, 1, 1, projection="mollweide")
    mesh = _mollweide(ax, data.views, _vmax([data.views]))
    ax.set_title(
        f"{data.title}: camera directions in the canonical object frame ({data.views.total} frames)\n"
        "longitude 0 = front, +90 = left; latitude +90 = top",
        fontsize=10,
    )
    fig.colorbar(mesh, ax=ax, orientation="horizontal", fraction=0.05, pad=0.06, label="density / uniform")
    fig.savefig(path)
    return path


def figure_viewpoints_per_category(data: StatsData, path: Path, max_categories: int = 12) -> Path:
    cats = sorted(data.per_category_views, key=lambda c: (-data.per_category_views[c].total, c))[:max_categories]
    fig = _figure("viewpoints_per_category", len(cats), layout="constrained")
    cols = min(PER_CATEGORY_COLUMNS, max(len(cats), 1))
    rows = -(-max(len(cats), 1) // cols)
    vmax = _vmax([data.per_category_views[c] for c in cats])
    mesh = None
    for k, c in enumerate(cats):
        ax = fig.add_subplot(rows, cols, k + 1, projection="mollweide")
        h = data.per_category_views[c]
        mesh = _mollweide(ax, h, vmax, labels=False)
        ax.set_title(f"{c} ({h.total})", fontsize=9)
    shown = f"{len(cats)} most frequent of {len(data.per_category_views)} categories"
    fig.suptitle(
        f"{data.title}: camera directions per category ({shown})\n"
        "centre = front, right half = the object's left side, top = top view",
        fontsize=10,
    )
    if mesh is not None:
        fig.colorbar(mesh, ax=fig.axes, orientation="horizontal", fraction=0.05, aspect=40, label="density / uniform")
    fig.savefig(path)
    return path


def _barh(ax, labels, values, colors=None):
    y = np.arange(len(labels))
    ax.barh(y, values, color=colors)
    ax.set_yticks(y)
    ax.set_yticklabels(labels, fontsize=7)
    ax.invert_yaxis()
    for yi, v in zip(y, values):
        ax.text(v, yi, f" {v}", va="center", fontsize=6)


def figure_categories(data: StatsData, path: Path, max_bars: int = 40) -> Path:
    from matplotlib import colormaps

    fig = _figure("categories")
    ax = fig.add_subplot(1, 1, 1)
    items = sorted(data.categories.items(), key=lambda kv: (-kv[1]["videos"], kv[0]))
    shown, rest = items[:max_bars], items[max_bars:]
    supers = sorted({v["super_category"] for v in data.categories.values()})
    cmap = colormaps["tab10" if len(supers) <= 10 else "tab20"]
    color_of = {s: cmap(i % cmap.N) for i, s in enumerate(supers)}
    labels = [c for c, _ in shown] + ([f"{len(rest)} other categories"] if rest else [])
    values = [v["videos"] for _, v in shown] + ([sum(v["videos"] for _, v in rest)] if rest else [])
    colors = [color_of[v["super_category"]] for _, v in shown] + (["0.6"] if rest else [])
    _barh(ax, labels, values, colors)
    from matplotlib.patches import Patch

    ax.legend(
        handles=[Patch(color=color_of[s], label=s) for s in supers],
        fontsize=7,
        loc="lower right",
        title="super-category",
        title_fontsize=7,
    )
    ax.set_xlabel("accepted videos")
    ax.set_title(
        f"{data.title}: accepted videos per category ({len(data.categories)} categories, "
        f"{sum(v['videos'] for v in data.categories.values())} videos)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path)
    return path


def figure_super_categories(data: StatsData, path: Path) -> Path:
    fig = _figure("super_categories")
    ax = fig.add_subplot(1, 1, 1)
    sup = sorted(data.super_categories().items(), key=lambda kv: (-kv[1]["videos"], kv[0]))
    _barh(ax, [f"{s} ({v['categories']} cat.)" for s, v in sup], [v["videos"] for _, v in sup])
    ax.set_xlabel("accepted videos")
    ax.set_title(f"{data.title}: super-categories (from {', '.join(data.super_category_sources) or '?'})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    return path


def figure_verification(data: StatsData, path: Path) -> Path:
    fig = _figure("verification")
    ax = fig.add_subplot(1, 1, 1)
    its = sorted(data.verification)
    decisions = sorted({d for v in data.verification.values() for d in v}, key=lambda d: (d != "accept", d))
    bottom = np.zeros(len(its))
    x = np.arange(len(its))
    for d in decisions:
        vals = np.array([data.verification[i].get(d, 0) for i in its], dtype=float)
        ax.bar(x, vals, bottom=bottom, label=d)
        bottom += vals
    for xi, i in zip(x, its):
        total = sum(data.verification[i].values())
        rate = data.verification[i].get("accept", 0) / total if total else 0.0
        ax.text(xi, bottom[xi], f"{rate:.0%} accepted\n({total})", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(x)
    ax.set_xticklabels([f"iteration {i}" for i in its])
    ax.set_ylabel("videos")
    ax.set_ylim(0, max(bottom.max(initial=0) * 1.25, 1))
    if decisions:
        ax.legend(fontsize=8)
    ax.set_title(f"{data.title}: verification decisions per iteration", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    return path


def figure_references(data: StatsData, path: Path) -> Path:
    fig = _figure("references")
    ax = fig.add_subplot(1, 1, 1)
    ks = sorted(data.references)
    ax.bar([str(k) for k in ks], [data.references[k] for k in ks], color="tab:blue")
    for k in ks:
        ax.text(str(k), data.references[k], f"{data.references[k]}", ha="center", va="bottom", fontsize=8)
    ax.set_xlabel("references aligned to before acceptance")
    ax.set_ylabel("accepted videos")
    ax.set_title(f"{data.title}: references per accepted video ({sum(data.references.values())} videos)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    return path


def write_report(data: StatsData, out_dir: str | Path, max_categories: int = 12) -> list[Path]:
    """Write the PNGs and out_dir/report.md embedding them; returns the PNG paths."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot create the folder ({exc.strerror or exc})") from None
    if data.views.total == 0:
        raise InputError("stats: no posed frames to show")
    pngs = [
        figure_viewpoints(data, out / "viewpoints.png"),
        figure_viewpoints_per_category(data, out / "viewpoints_per_category.png", max_categories),
        figure_categories(data, out / "categories.png"),
        figure_super_categories(data, out / "super_categories.png"),
    ]
    if data.verification:
        pngs.append(figure_verification(data, out / "verification.png"))
    if data.references:
        pngs.append(figure_references(data, out / "references.png"))
    (out / "report.md").write_text(_markdown(data, [p.name for p in pngs]))
    return pngs


def _effort_lines(e: dict) -> list[str]:
    """The report's human-effort section (the paper's Table 1 has a human-hours column)."""

    def num(x, fmt: str) -> str:
        return "-" if x is None else format(x, fmt)

    paper = e.get("paper", {})
    out = [
        "| human hours | actions | untimed | simulated | accepted | auto-accepted | human s per accepted | "
        "decisions per accepted | annotations per accepted |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {num(e.get('human_hours'), '.2f')} | {e.get('human_actions', 0)} | {e.get('untimed_actions', 0)} | "
        f"{e.get('simulated_actions', 0)} | {e.get('accepted', 0)} | {e.get('auto_accepted', 0)} | "
        f"{num(e.get('human_seconds_per_accepted'), '.1f')} | {num(e.get('decisions_per_accepted'), '.3f')} | "
        f"{num(e.get('annotations_per_accepted'), '.3f')} |",
        "",
    ]
    if e.get("projected_hours_109k") is not None and paper:
        out += [
            f"At these rates, {paper['videos']:,} videos would take {e['projected_hours_109k']:.1f} human hours "
            f"(the paper: {paper['hours']:g} h for {paper['accepted']:,} accepted videos).",
            "",
        ]
    for b in e.get("auto_bounds", []):
        out += [
            f"Auto-accepted in iteration {b['iteration']}: {b['accepted']} videos at pose confidence >= "
            f"{b['threshold']:.4f}, whose error rate is at most {100 * b['bound']:.2f}% (an exact one-sided 95% "
            f"bound from a uniform random audit: {b['errors']} errors in {b['audited']} audited items at or above "
            f"the threshold; asked at most {100 * b['max_error']:g}%). They are marked `auto_accepted` in "
            "frames.parquet and videos.jsonl.",
            "",
        ]
    return out


def _markdown(data: StatsData, pngs: list[str]) -> str:
    n_videos = sum(v["videos"] for v in data.categories.values())
    lines = [
        f"# {data.title}: dataset statistics",
        "",
        f"{data.views.total} posed frames, {n_videos} accepted videos, {len(data.categories)} categories.",
        "",
    ]
    captions = {
        "viewpoints.png": "Camera directions in the canonical object frame (Mollweide; longitude 0 = front, +90 = "
        "left, latitude +90 = top view; colour = density relative to a uniform sphere).",
        "viewpoints_per_category.png": "The same per category (most frequent categories).",
        "categories.png": "Accepted videos per category, coloured by super-category.",
        "super_categories.png": f"Super-categories ({', '.join(data.super_category_sources)}).",
        "verification.png": "Verification decisions per iteration.",
        "references.png": "References an accepted video was aligned to before it was accepted.",
    }
    for p in pngs:
        lines += [f"![{p}]({p})", "", captions[p], ""]
    lines += ["## Super-categories", "", "| super-category | categories | videos | frames |", "|---|---:|---:|---:|"]
    for s, v in sorted(data.super_categories().items(), key=lambda kv: -kv[1]["videos"]):
        lines.append(f"| {s} | {v['categories']} | {v['videos']} | {v['frames']} |")
    if data.verification:
        decisions = sorted({d for v in data.verification.values() for d in v}, key=lambda d: (d != "accept", d))
        lines += [
            "",
            "## Verification",
            "",
            "| iteration | " + " | ".join(decisions) + " | accepted |",
            "|---|" + "---:|" * (len(decisions) + 1),
        ]
        for i in sorted(data.verification):
            v = data.verification[i]
            total = sum(v.values())
            rate = f"{v.get('accept', 0) / total:.1%}" if total else "-"
            lines.append(f"| {i} | " + " | ".join(str(v.get(d, 0)) for d in decisions) + f" | {rate} |")
    if data.references:
        lines += ["", "## References per accepted video", "", "| references | videos |", "|---:|---:|"]
        lines += [f"| {k} | {data.references[k]} |" for k in sorted(data.references)]
    if data.effort:
        lines += ["", "## Human effort", ""] + _effort_lines(data.effort)
    lines += ["", "## Categories", "", "| category | super-category | videos | frames |", "|---|---|---:|---:|"]
    for c, v in sorted(data.categories.items(), key=lambda kv: (-kv[1]["videos"], kv[0])):
        lines.append(f"| {c} | {v['super_category']} | {v['videos']} | {v['frames']} |")
    return "\n".join(lines) + "\n"
