"""Small synthetic workspaces for the tools' tests: 3 categories (mug: every axis matters, bottle: only
TOP, spatula: TOP + the BACK axis) x 4 videos, 12 frames of 96 px, the rgb feature backend, grouped by
category (3 references). Built once per test process and copied for each test that needs one.

    ws = clustered_workspace(tmp_path)   # reconstructed + clustered: 3 references await annotation
    ws = aligned_workspace(tmp_path)     # + simulated annotations + alignment: 9 videos await verification
"""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path

from worlds import quick_world

TOOLS_CATEGORIES = ("mug", "bottle", "spatula")
TINY_CONFIG = {
    "reconstruction": {"sample_frames": 8, "max_points": 2000},
    "surface": {"target_vertices": 120},
    "features": {"backend": "rgb", "embedding_frames": 4, "max_views": 4, "zbuffer_size": 48, "image_size": 32},
    "alignment": {"n_hypotheses": 24, "refine_steps": 2, "max_views": 2, "pca_dim": 8, "rescore_top": 4, "top_k": 1},
}
_TEMPLATES: dict[str, Path] = {}


def _root() -> Path:
    if "root" not in _TEMPLATES:
        _TEMPLATES["root"] = Path(tempfile.mkdtemp(prefix="every9d-tools-"))
        atexit.register(shutil.rmtree, _TEMPLATES["root"], True)
    return _TEMPLATES["root"]


def _clustered_template() -> Path:
    if "clustered" not in _TEMPLATES:
        from every9d.pipeline.executors import SerialExecutor
        from every9d.pipeline.stages import init_workspace, run_cluster, run_reconstruct

        world = _root() / "world"
        quick_world(world, TOOLS_CATEGORIES, 4, 12, 96)
        ws, _, failures = init_workspace(_root() / "clustered", world, "synth", TINY_CONFIG)
        assert not failures
        run_reconstruct(ws, SerialExecutor())
        run_cluster(ws, grouping="category")
        ws.close()
        _TEMPLATES["clustered"] = _root() / "clustered"
    return _TEMPLATES["clustered"]


def _aligned_template() -> Path:
    if "aligned" not in _TEMPLATES:
        from every9d.pipeline.executors import SerialExecutor
        from every9d.pipeline.simulation import simulate_annotations
        from every9d.pipeline.stages import run_align
        from every9d.pipeline.workspace import Workspace

        dst = _root() / "aligned"
        shutil.copytree(_clustered_template(), dst)
        ws = Workspace.open(dst)
        simulate_annotations(ws)
        run_align(ws, SerialExecutor())
        ws.close()
        _TEMPLATES["aligned"] = dst
    return _TEMPLATES["aligned"]


def _copy(template: Path, dst: Path):
    from every9d.pipeline.workspace import Workspace

    shutil.copytree(template, dst)
    return Workspace.open(dst)


def clustered_workspace(dst: Path):
    """A fresh copy of the reconstructed and clustered workspace at `dst` (opened)."""
    return _copy(_clustered_template(), Path(dst))


def aligned_workspace(dst: Path):
    """A fresh copy of the annotated (simulation) and aligned workspace at `dst` (opened)."""
    return _copy(_aligned_template(), Path(dst))


class FakeClock:
    """A clock for the tools' leases that moves only when a test says so (`clock.advance(s)`), so that a
    test waits out a lease without sleeping. Starts at the real time: leases it writes stay comparable with
    the workspace's own default (`time.time()`) until the test advances it."""

    def __init__(self, start: float | None = None):
        import time

        self.now = time.time() if start is None else float(start)

    def __call__(self) -> float:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds
