"""benchmarks/bench_design.py measures the product: its rows are the pipeline's simulated loop, so on the
demo's own settings they reproduce the demo's design table exactly, and a varied setting reaches the
workspaces it runs."""

import json
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_design  # noqa: E402


@pytest.mark.slow
def test_the_worlds_own_line_reproduces_the_demos_rows(tiny_demo, capsys):
    out, _, results, _ = tiny_demo
    assert bench_design.main([str(out), "--check", "--workers", "1", "--json", str(out / "bench.json")]) == 0
    printed = capsys.readouterr().out
    assert "(identical)" in printed
    rows = json.loads((out / "bench.json").read_text())[str(out)]["the world's config"]["rows"]
    for d in results["design"]:
        assert rows[d["key"]]["acc"] == d["acc30_sym"]
        assert rows[d["key"]]["with_pose"] == d["videos_with_pose"]
        assert rows[d["key"]]["purity"] == d["purity"]


@pytest.mark.slow
def test_check_fails_when_the_demo_printed_other_figures(tiny_demo, tmp_path, capsys):
    """--check can fail: a demo folder whose recorded rows differ from what the product computes."""
    out, _, _, _ = tiny_demo
    fake = tmp_path / "demo"
    fake.mkdir()
    results = json.loads((out / "demo_results.json").read_text())
    results["design"][0]["acc30_sym"] = results["design"][0]["acc30_sym"] - 0.25
    (fake / "demo_results.json").write_text(json.dumps(results))
    shutil.copytree(out / "ws", fake / "ws")  # the workspace points at the demo's world and artifacts
    assert bench_design.main([str(fake), "--check", "--workers", "1", "--rows", "gt_category_random"]) == 1
    assert "DIFFERENT: ['gt_category_random']" in capsys.readouterr().out


@pytest.mark.slow
def test_a_varied_setting_reaches_the_rows_workspaces(tiny_demo, capsys):
    from every9d.pipeline.workspace import Workspace

    out, _, _, _ = tiny_demo
    argv = [str(out), "--vary", "multi.verified=0,1", "--rows", "clustering_medoid_2iter", "--workers", "1"]
    assert bench_design.main([*argv, "--json", str(out / "vary.json")]) == 0
    assert bench_design.main([*argv, "--check"]) == 1  # no line to check: a failure, not a silent pass
    assert "no line runs the world's own config" in capsys.readouterr().out
    lines = json.loads((out / "vary.json").read_text())[str(out)]
    assert sorted(lines) == ["multi.verified=0", "multi.verified=1"]
    for name, line in lines.items():
        assert line["config"]["multi"]["verified"] == int(name[-1])
    made = sorted(p.parent for p in (out / "bench_design").glob("*/d0/clustering_medoid_2iter/workspace.sqlite"))
    verified = {Workspace.open(p).config.get("multi", {}).get("verified") for p in made}
    assert {0, 1} <= verified


def test_a_grid_is_every_combination_of_its_axes():
    assert bench_design.grid([]) == [{}]
    assert bench_design.grid(["multi.verified=0,2", "kmeans.whiten=off,first"]) == [
        {"multi.verified": 0, "kmeans.whiten": "off"},
        {"multi.verified": 0, "kmeans.whiten": "first"},
        {"multi.verified": 2, "kmeans.whiten": "off"},
        {"multi.verified": 2, "kmeans.whiten": "first"},
    ]
    with pytest.raises(SystemExit, match="expected SECTION.FIELD"):
        bench_design.grid(["verified=1"])


def test_named_variants_are_lines_of_their_settings():
    lines = bench_design.lines_of(["default", "candidate-vote"], ["multi.verified=0,1"])
    assert lines == [
        ("default multi.verified=0", {"multi.verified": 0}),
        ("default multi.verified=1", {"multi.verified": 1}),
        ("candidate-vote multi.verified=0", {"multi.rule": "vote", "multi.verified": 0}),
        ("candidate-vote multi.verified=1", {"multi.rule": "vote", "multi.verified": 1}),
    ]
    assert bench_design.lines_of([], []) == [("the world's config", {})]
