"""The demo's design-validation table on a tiny world: each row measures what its label says."""

import pytest

from every9d.pipeline.demo import DemoConfig, _workspace, accuracy_over, run_demo
from every9d.pipeline.executors import SerialExecutor
from every9d.pipeline.iterate import run_simulated_loop
from every9d.pipeline.stages import run_reconstruct


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    cfg = DemoConfig(categories=3, videos_per_category=3, frames=8, size=64, n_bad=0, budgets=(2, 1), workers=1)
    lines = []
    results = run_demo(out, cfg, log=lines.append)
    return out, cfg, results, "\n".join(lines)


def test_one_iteration_row_counts_only_the_first_iteration(tiny_demo):
    """Row 3 (clustering, medoid, one iteration at the first budget) reuses the main run's first
    iteration; it must equal a workspace that runs only that one iteration, not the main run's
    result after its later iterations."""
    out, cfg, results, _ = tiny_demo
    row = results["design"][2]
    assert (row["grouping"], row["reference"], row["budgets"]) == ("kmeans", "medoid", [cfg.budgets[0]])
    alone, _ = _workspace(out / "check-one-iteration", out / "world", cfg, out / "artifacts")
    run_reconstruct(alone, SerialExecutor())
    run_simulated_loop(alone, [cfg.budgets[0]], SerialExecutor(), seed=cfg.seed, log=lambda s: None)
    assert len(alone.iterations()) == 1
    good = sorted(v.video_id for v in alone.videos())
    overall, with_pose = accuracy_over(alone, good)
    assert row["acc30_sym"] == pytest.approx(overall["acc30_sym"])
    assert row["videos_with_pose"] == with_pose


def test_demo_prints_every_table(tiny_demo):
    out, _, results, text = tiny_demo
    for marker in ("(a) verification statistics", "(b) references annotated", "(c) accepted poses", "(d) design validation"):
        assert marker in text
    assert len(results["design"]) == 4 and (out / "export" / "poses.jsonl").is_file()
