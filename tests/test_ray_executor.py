"""The Ray executor on a local Ray runtime with 2 CPUs (as on a cluster, but in this process)."""

import math

import numpy as np
import pytest
from worlds import quick_world

from every9d.geometry import Similarity

ray = pytest.importorskip("ray")

from every9d.pipeline.executors import RayExecutor  # noqa: E402

pytestmark = pytest.mark.ray


@pytest.fixture(scope="module")
def ray_runtime():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_ray_outcomes_in_completion_order_with_failures(ray_runtime):
    ex = RayExecutor()
    assert ex.workers == 2 and ex.max_in_flight == 4
    consumed = []

    def tasks():
        for x in [4.0, 9.0, -1.0, 16.0, 25.0, -4.0, 36.0]:
            consumed.append(x)
            yield x

    outs = []
    for out in ex.run(math.sqrt, tasks()):
        # never more than max_in_flight tasks submitted ahead of what has come back
        assert len(consumed) - len(outs) <= ex.max_in_flight
        outs.append(out)
    by_task = {o.task: o for o in outs}
    assert len(outs) == 7 and set(by_task) == {4.0, 9.0, -1.0, 16.0, 25.0, -4.0, 36.0}
    for x, o in by_task.items():
        if x < 0:
            assert not o.ok and "ValueError" in o.error and "math domain error" in o.error
        else:
            assert o.ok and o.value == math.sqrt(x)


def test_pipeline_stages_on_ray_match_a_serial_run(ray_runtime, tmp_path):
    """Per-video (reconstruct) and per-pair (align) work as Ray tasks; results recorded by the driver."""
    import json

    from every9d.data.synthetic import CATEGORIES
    from every9d.pipeline.executors import SerialExecutor
    from every9d.pipeline.simulation import simulate_annotations
    from every9d.pipeline.stages import init_workspace, run_align, run_cluster, run_reconstruct

    config = {
        "reconstruction": {"sample_frames": 6, "max_points": 1500},
        "surface": {"target_vertices": 100},
        "features": {"backend": "rgb", "embedding_frames": 3, "max_views": 3, "zbuffer_size": 48, "image_size": 32},
        "alignment": {
            "n_hypotheses": 16,
            "refine_steps": 2,
            "max_views": 2,
            "pca_dim": 8,
            "rescore_top": 4,
            "top_k": 1,
        },
    }
    world = tmp_path / "world"
    quick_world(world, CATEGORIES[:2], 2, 8, 80)
    dumps = []
    for name, ex in (("ray", RayExecutor()), ("serial", SerialExecutor())):
        ws, _, _ = init_workspace(tmp_path / name, world, "synth", config)
        rep = run_reconstruct(ws, ex)
        assert (rep.done, rep.failed) == (4, 0)
        run_cluster(ws, budget=2)
        simulate_annotations(ws)
        rep = run_align(ws, ex)
        assert rep.done == 2 and rep.failed == 0
        dumps.append(ws.dump())
    ray_dump, serial_dump = dumps
    for table in ("stage_status", "assignments", "clusters", "alignments", "poses"):
        assert len(ray_dump[table]) == len(serial_dump[table]) > 0, table
    assert ray_dump["stage_status"] == serial_dump["stage_status"]
    ra = {r[1]: json.loads(r[5]) for r in ray_dump["alignments"]}
    sa = {r[1]: json.loads(r[5]) for r in serial_dump["alignments"]}
    assert ra.keys() == sa.keys()
    for k in ra:
        a, b = Similarity.from_dict(ra[k]), Similarity.from_dict(sa[k])
        assert a.name == b.name
        np.testing.assert_allclose(a.matrix, b.matrix, atol=1e-6)


def test_a_task_whose_worker_dies_is_retried(ray_runtime, tmp_path):
    """The worker process is killed during the first attempt (os._exit, as the OOM killer would):
    Ray runs the task again and its outcome is the retry's; without retries it is a failed item."""
    import json
    import os

    marker = str(tmp_path / "attempted")

    def die_once(x):
        if not os.path.exists(marker + str(x)):
            open(marker + str(x), "w").close()
            os._exit(1)
        return x * 10

    log = tmp_path / "tasks.jsonl"
    ex = RayExecutor(task_log=str(log))
    assert ex.max_retries == 3
    outs = sorted(ex.run(die_once, [1, 2]), key=lambda o: o.task)
    assert [(o.ok, o.value) for o in outs] == [(True, 10), (True, 20)]
    assert all(o.where and o.where.startswith("node ") and " pid " in o.where for o in outs)
    events = [json.loads(line) for line in log.read_text().splitlines()]
    assert sorted(e["task"] for e in events if e["event"] == "start") == ["1", "1", "2", "2"]  # two attempts each
    assert sorted(e["task"] for e in events if e["event"] == "done") == ["1", "2"]

    no_retry = RayExecutor(max_retries=0)
    out = next(iter(no_retry.run(die_once, [3])))
    assert not out.ok and "Ray task failed" in out.error and out.value is None


def test_resources_from_the_environment_are_checked(ray_runtime, monkeypatch):
    from every9d.errors import InputError

    monkeypatch.setenv("EVERY9D_RAY_RESOURCES", '{"every9d": 1}')
    assert RayExecutor().resources == {"every9d": 1}
    for bad in ("every9d", '["every9d"]', '{"every9d": 0}'):
        monkeypatch.setenv("EVERY9D_RAY_RESOURCES", bad)
        with pytest.raises(InputError, match="EVERY9D_RAY_RESOURCES"):
            RayExecutor()
