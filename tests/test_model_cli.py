"""`every9d train` / `every9d predict` end to end on a real export (WebDataset shards read by
`every9d.export.loader`), then `every9d eval` of the predictions against the export's gt/test.jsonl."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

sys.path.insert(0, str(Path(__file__).parent))
import synthetic_samples as ss  # noqa: E402

from every9d.cli.app import main  # noqa: E402


def run(*args) -> int:
    try:
        main([str(a) for a in args])
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    from every9d.export.dataset import export_dataset
    from every9d.export.from_ground_truth import ground_truth_input
    from every9d.export.inputs import ExportOptions

    tmp = tmp_path_factory.mktemp("model_cli")
    root = ss.tiny_world(tmp / "world", videos=3)
    out = tmp / "export"
    export_dataset(
        ground_truth_input(root),
        out,
        ExportOptions(min_videos=3, test_videos=1, test_frames=2, max_side=64, shard_size=8, progress=False),
    )
    return out


def test_train_predict_eval(tmp_path, export_dir, capsys):
    run_dir = tmp_path / "run"
    common = [
        "train",
        "--data",
        export_dir,
        "--out",
        run_dir,
        "--batch-size",
        4,
        "--size",
        64,
        "--device",
        "cpu",
        "--tiny",
        "--image-size",
        64,
        "--no-progress",
        "--lr",
        "1e-3",
    ]
    assert run(*common, "--steps", 3) == 0
    assert "parameters:" in capsys.readouterr().out
    assert run(*common, "--steps", 5) == 0  # resumes to 5 steps
    log = (run_dir / "losses.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in log] == [1, 2, 3, 4, 5]
    assert (run_dir / "losses.png").exists() and (run_dir / "checkpoint.pt").exists()
    assert run(*common, "--steps", 6, "--plain-loss") == 2  # another config on the same run: refused
    assert "another training config (differs in loss.symmetry_aware)" in capsys.readouterr().err

    pred = tmp_path / "pred.jsonl"
    assert (
        run("predict", "--model", run_dir, "--data", export_dir, "--split", "test", "--out", pred, "--device", "cpu")
        == 0
    )
    assert "every9d eval" in capsys.readouterr().out
    n_test = len((export_dir / "gt" / "test.jsonl").read_text().splitlines())
    assert len(pred.read_text().splitlines()) == n_test
    assert run("eval", "--gt", export_dir / "gt" / "test.jsonl", "--pred", pred, "--out", tmp_path / "r.json") == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["overall"]["n_missing"] == 0 and report["overall"]["n_images"] == n_test


def test_mixed_batches_from_the_cli(tmp_path, export_dir):
    assert (
        run(
            "train",
            "--data",
            export_dir,
            "--second-data",
            export_dir,
            "--out",
            tmp_path / "mixed",
            "--steps",
            1,
            "--batch-size",
            4,
            "--size",
            64,
            "--device",
            "cpu",
            "--tiny",
            "--image-size",
            64,
            "--no-progress",
        )
        == 0
    )


def test_a_folder_that_is_not_an_export_is_one_clear_error(tmp_path, capsys):
    (tmp_path / "e" / "shards").mkdir(parents=True)
    code = run(
        "train",
        "--data",
        tmp_path / "e",
        "--out",
        tmp_path / "r",
        "--steps",
        1,
        "--tiny",
        "--device",
        "cpu",
        "--no-progress",
    )
    err = capsys.readouterr().err
    assert code == 2 and "shards/index.json" in err and "Traceback" not in err


def test_help_of_the_model_commands():
    for cmd in ("train", "predict"):
        assert run(cmd, "--help") == 0
