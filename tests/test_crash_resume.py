"""SIGKILL the pipeline at several points, rerun, and compare with an uninterrupted run.

The crashing runs are `every9d` subprocesses started through tests/crash_cli.py "<stage>:<n>:<point>":
the driver is killed with SIGKILL right before or right after recording its n-th result (so once
with the item's artifacts written but not recorded, once recorded). After rerunning, the database
(time stamps aside) and the artifact files must be those of a run that never crashed: nothing lost,
nothing duplicated.
"""

import json
import math
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from worlds import quick_world

from every9d.pipeline.executors import SerialExecutor

TINY_CONFIG = {
    "reconstruction": {"sample_frames": 6, "max_points": 1500},
    "surface": {"target_vertices": 100},
    "features": {"backend": "rgb", "embedding_frames": 3, "max_views": 3, "zbuffer_size": 48, "image_size": 32},
    "alignment": {"n_hypotheses": 16, "refine_steps": 2, "max_views": 2, "pca_dim": 8, "rescore_top": 4, "top_k": 1},
}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from every9d.data.synthetic import CATEGORIES

    root = tmp_path_factory.mktemp("world")
    quick_world(root, CATEGORIES[:2], 3, 8, 80)
    return root


def cli(args, crash=None, timeout=240):
    """`every9d ARGS` in a subprocess; with `crash` ("<stage>:<n>:<point>") through tests/crash_cli.py, which
    kills it there."""
    head = [str(Path(__file__).with_name("crash_cli.py")), crash] if crash else ["-m", "every9d.cli.app"]
    return subprocess.run(
        [sys.executable, *head, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def finish(ws):
    """The rest of one iteration, in process."""
    from every9d.pipeline.simulation import simulate_annotations, simulate_verification
    from every9d.pipeline.stages import run_align, run_cluster, run_reconstruct

    run_reconstruct(ws, SerialExecutor())
    run_cluster(ws, budget=2)
    simulate_annotations(ws)
    run_align(ws, SerialExecutor())
    simulate_verification(ws)


def _numbers(x):
    if isinstance(x, str) and x[:1] in "[{":
        try:
            return _numbers(json.loads(x))
        except json.JSONDecodeError:
            return x
    if isinstance(x, dict):
        return {k: _numbers(v) for k, v in sorted(x.items())}
    if isinstance(x, (list, tuple)):
        return [_numbers(v) for v in x]
    return x


def assert_same(a, b, where=""):
    if isinstance(a, float) or isinstance(b, float):
        assert (
            isinstance(a, (int, float))
            and isinstance(b, (int, float))
            and math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-8)
        ), (where, a, b)
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), (where, a, b)
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), (where, a, b)
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    else:
        assert a == b, (where, a, b)


def artifacts(ws):
    files = sorted(p.relative_to(ws.artifact_root).as_posix() for p in ws.artifact_root.rglob("*") if p.is_file())
    return files


def test_sigkill_at_several_points_then_resume_equals_uninterrupted(world, tmp_path):
    from every9d.pipeline.stages import init_workspace
    from every9d.pipeline.workspace import Workspace

    config = tmp_path / "config.json"
    config.write_text(json.dumps(TINY_CONFIG))

    # uninterrupted reference run
    ref_ws, _, _ = init_workspace(tmp_path / "ref", world, "synth", TINY_CONFIG)
    finish(ref_ws)

    ws_path = tmp_path / "crashed"
    r = cli(["init", ws_path, "--data", world, "--config", config])
    assert r.returncode == 0, r.stderr
    # 1) killed right after recording the 2nd reconstruction (process pool of 2 workers)
    r = cli(["reconstruct", ws_path, "--workers", "2"], crash="reconstruct:2:after-commit")
    assert r.returncode == -signal.SIGKILL, r.stderr
    ws = Workspace.open(ws_path)
    assert len(ws.done_videos("reconstruct")) == 2
    ws.close()
    # 2) killed with the next result's artifacts on disk but not recorded
    r = cli(["reconstruct", ws_path, "--workers", "1"], crash="reconstruct:1:before-commit")
    assert r.returncode == -signal.SIGKILL, r.stderr
    ws = Workspace.open(ws_path)
    assert len(ws.done_videos("reconstruct")) == 2
    ws.close()
    # 3) rerun the stage to the end, then cluster and annotate, and crash the alignment twice
    r = cli(["reconstruct", ws_path, "--workers", "1"])
    assert r.returncode == 0 and "4 done" in r.stdout and "2 already done" in r.stdout, r.stdout + r.stderr
    for args in (["cluster", ws_path, "--budget", "2"], ["annotate", ws_path, "--simulate"]):
        r = cli(args)
        assert r.returncode == 0, r.stderr
    r = cli(["align", ws_path, "--workers", "1"], crash="align:1:before-commit")
    assert r.returncode == -signal.SIGKILL
    r = cli(["align", ws_path, "--workers", "1"], crash="align:2:after-commit")
    assert r.returncode == -signal.SIGKILL
    ws = Workspace.open(ws_path)
    assert len(ws.done_videos("align", 1)) == 2  # two aligned videos (references are annotated, not aligned)
    finish(ws)  # rerun everything: only what is missing is done

    assert_same(_numbers(ws.dump()), _numbers(ref_ws.dump()), "db")
    assert artifacts(ws) == artifacts(ref_ws)
    assert not [p for p in ws.artifact_root.rglob("*tmp*")]
    for table in ("stage_status", "alignments", "decisions", "assignments", "poses"):
        n = ws.db.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
        assert n == ref_ws.db.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0], table
    # the per-frame poses themselves agree
    for vid in ws.assignments(1):
        pa, pb = ws.pose(1, vid), ref_ws.pose(1, vid)
        assert (pa is None) == (pb is None)
        if pa is not None:
            from every9d.pipeline.poses import frame_poses

            np.testing.assert_allclose(frame_poses(ws, pa).R, frame_poses(ref_ws, pb).R, atol=1e-6)
