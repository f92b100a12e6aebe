"""Phone clips end to end (issue 31): plain mp4 files written by `data.video.write_clip`, and `every9d demo --phone`."""

import json
import subprocess
import sys

import numpy as np
import pytest

from every9d.data.loaders import list_sequences, load_sequence
from every9d.errors import InputError


def _frames(n=6, h=64, w=96):
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (h // 8, w // 8, 3)).astype(np.uint8).repeat(8, 0).repeat(8, 1)  # blocks survive x264
    return [np.roll(base, 2 * i, axis=1) for i in range(n)]


def test_a_written_clip_reads_back_as_a_plain_video_of_its_folders_category(tmp_path):
    from every9d.data.video import write_clip

    frames = _frames()
    write_clip(tmp_path / "clips" / "Coffee_Mugs" / "IMG_1.mp4", frames)
    assert list_sequences(tmp_path / "clips", "video") == ["Coffee_Mugs/IMG_1"]
    seq = load_sequence(tmp_path / "clips", "video", "Coffee_Mugs/IMG_1")
    assert len(seq) == len(frames) and list(seq.frame_numbers) == list(range(len(frames)))
    assert seq.cameras is None and seq.masks is None
    for i, f in enumerate(frames):
        back = seq.image(i)
        assert back.shape == f.shape
        assert np.abs(back.astype(int) - f).mean() < 6  # lossy, but the same frame, in order
    # one x264 thread and no macroblock tree (x264's settings are in the stream's SEI): the same frames make the
    # same file on every run (with the tree, 10 writes of a demo clip in one process gave 10 files)
    data = (tmp_path / "clips" / "Coffee_Mugs" / "IMG_1.mp4").read_bytes()
    assert b" threads=1 " in data and b" mbtree=0 " in data
    for k in range(3):
        write_clip(tmp_path / f"again{k}.mp4", frames)
        assert (tmp_path / f"again{k}.mp4").read_bytes() == data
    with pytest.raises(InputError, match="even H and W"):
        write_clip(tmp_path / "odd.mp4", [np.zeros((63, 96, 3), np.uint8)])
    with pytest.raises(InputError, match="no frames"):
        write_clip(tmp_path / "none.mp4", [])
    with pytest.raises(InputError, match="every frame must be 64x96x3"):
        write_clip(tmp_path / "mixed" / "IMG_2.mp4", [frames[0], frames[1][:32]])
    assert not list((tmp_path / "mixed").iterdir())  # nothing half written is left for the loader to take


def test_demo_phone_runs_clips_in_folders_through_the_loop_beside_the_dataset(tmp_path):
    out = tmp_path / "phone"
    args = ["--phone", "--out", out, "--categories", "2", "--videos", "2", "--frames", "24"]
    r = subprocess.run(
        [sys.executable, "-m", "every9d.cli.app", "demo", *map(str, args)], capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "| phone clips (SfM, no masks, no depth) | 4 |" in r.stdout
    # the clips are plain files in category folders; their truth is outside them, one record per frame
    assert sorted(p.relative_to(out / "clips").as_posix() for p in (out / "clips").rglob("*.mp4")) == [
        "bowl/bowl_000.mp4",
        "bowl/bowl_001.mp4",
        "mug/mug_000.mp4",
        "mug/mug_001.mp4",
    ]
    assert not [p for p in (out / "clips").rglob("*") if p.is_file() and p.suffix != ".mp4"]
    gt = [json.loads(line) for line in (out / "gt" / "frames.jsonl").read_text().splitlines()]
    assert len(gt) == 4 * 24 and gt[0]["image_id"] == "mug/mug_000/0"
    report = json.loads((out / "phone_report.json").read_text())
    phone, dataset = report["rows"]
    assert phone["videos"] == dataset["videos"] == 4
    assert not phone["failed"] and not dataset["failed"]  # no clip fails for lack of masks or cameras
    assert phone["frames_posed_per_video"] > 20  # every frame registered, not only SfM's sample
    assert dataset["acc30_sym"] > 0.9  # the simulated annotator and verifier read the same truth
    assert phone["accept"] + phone["skip"] + phone["filter"] == 4
    # the simulated verifier's accepts are right: the phone row is not scored against another gauge's truth
    assert phone["acc30_sym"] >= phone["accept"] / 4 - 0.1
    assert report["gap_points"] == pytest.approx(100 * (dataset["acc30_sym"] - phone["acc30_sym"]))


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--seeds", "2"], "--phone runs one world: leave out --seeds"),
        (["--size", "191"], "--size: clips are H.264 (4:2:0) and need an even size, got 191"),
        (["--categories", "99"], "--categories: at most"),
        (["--frames", "0"], "--frames: expected a positive number, got 0"),
    ],
)
def test_demo_phone_refuses_what_it_cannot_run_in_one_line(tmp_path, args, needle):
    r = subprocess.run(
        [sys.executable, "-m", "every9d.cli.app", "demo", "--phone", "--out", str(tmp_path / "o"), *args],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and needle in lines[0]
    assert not (tmp_path / "o").exists()  # nothing written
