"""`every9d train` / `every9d predict` end to end, then `every9d eval` on the predictions.

The shard loader (`every9d.export.loader`) is built in another branch; until it is merged these tests
put a stand-in with the SAMPLES.md interface in its place (samples from the synthetic world), so they
exercise the CLI, `every9d.model.data` and the run folder, not the shard format."""

from __future__ import annotations

import json
import sys
import types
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


@pytest.fixture
def export_dir(tmp_path, monkeypatch):
    root = ss.tiny_world(tmp_path / "world")
    samples = ss.world_samples(root, max_size=64)
    loader = types.ModuleType("every9d.export.loader")

    def iter_samples(root, split, shuffle, seed, epoch, rank, world_size):
        chosen = [s for s in samples if s["split"] == split]
        return iter(chosen[rank::world_size])

    loader.iter_samples = iter_samples
    loader.collate = ss.collate
    package = types.ModuleType("every9d.export")
    package.loader = loader
    monkeypatch.setitem(sys.modules, "every9d.export", package)
    monkeypatch.setitem(sys.modules, "every9d.export.loader", loader)
    out = tmp_path / "export"
    (out / "shards").mkdir(parents=True)
    (out / "gt").mkdir()
    test = [s for s in samples if s["split"] == "test"]
    (out / "gt" / "test.jsonl").write_text("".join(json.dumps(r) + "\n" for r in ss.gt_records(test)))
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


def test_missing_loader_is_one_clear_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "every9d.export", None)  # as if the export package were absent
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
    assert code == 2 and "every9d.export.loader" in err and "Traceback" not in err


def test_help_of_the_model_commands():
    for cmd in ("train", "predict"):
        assert run(cmd, "--help") == 0
