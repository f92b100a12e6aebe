"""The Ray executor on a local Ray runtime with 2 CPUs (as on a cluster, but in this process)."""

import math

import pytest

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
