"""The demo's design-validation table on a tiny world: each row measures what its label says."""

import pytest

from every9d.demo import DemoConfig, _workspace, accuracy_over
from every9d.pipeline.executors import SerialExecutor
from every9d.pipeline.iterate import run_simulated_loop
from every9d.pipeline.stages import run_reconstruct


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
    for marker in (
        "(a) verification statistics",
        "(b) references annotated",
        "(c) accepted poses",
        "(d) design validation",
    ):
        assert marker in text
    assert len(results["design"]) == 4 and (out / "export" / "poses.jsonl").is_file()


def test_seeds_write_the_report_with_mean_and_spread(tmp_path):
    import json

    from every9d.demo import REPORT_KEYS, run_demos

    cfg = DemoConfig(
        categories=2, videos_per_category=2, frames=6, size=48, n_bad=0, budgets=(2, 1), workers=1, seed=5, seeds=2
    )
    lines = []
    report = run_demos(tmp_path, cfg, log=lines.append)
    on_disk = json.loads((tmp_path / "demo_report.json").read_text())
    assert on_disk == report
    assert report["seeds"] == [5, 6] and len(report["per_seed"]) == 2
    for part in ("mean", "spread", *range(2)):
        d = report[part] if isinstance(part, str) else report["per_seed"][part]
        assert list(d) == list(REPORT_KEYS)
    for k in REPORT_KEYS[:5]:
        vals = [r[k] for r in report["per_seed"]]
        assert all(0.0 <= v <= 1.0 for v in vals)
        assert report["mean"][k] == pytest.approx(sum(vals) / 2)
        assert report["spread"][k] == pytest.approx(abs(vals[0] - vals[1]) / 2**0.5)
    # each world is a demo folder of its own, whose tables the summary averages
    for s in (5, 6):
        per = json.loads((tmp_path / f"seed_{s}" / "demo_results.json").read_text())
        assert per["report"] == report["per_seed"][s - 5] and per["seed"] == s
    text = "\n".join(lines)
    assert "mean ± spread over 2 worlds" in text and "(d) design validation" in text and "NMI" in text


def test_purity_of_the_clustering_rows_is_reported(tiny_demo):
    _, _, results, text = tiny_demo
    gt = results["design"][0]["purity"][0]
    assert gt["nmi"] == pytest.approx(1.0) and gt["ari"] == pytest.approx(1.0)
    assert all("nmi" in p for row in results["design"] for p in row["purity"])
    assert "no-ref" in text
