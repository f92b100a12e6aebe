"""Every error a user can cause is one line on stderr and exit code 2, never a traceback; nothing
already saved is lost. The commands run as a user runs them: `python -m every9d.cli.app ...`."""

import contextlib
import sqlite3
import subprocess
import sys

import pytest
from worlds import quick_world

TINY = {
    "reconstruction": {"sample_frames": 6, "max_points": 1500},
    "surface": {"target_vertices": 80},
    "features": {"backend": "rgb", "embedding_frames": 3, "max_views": 3, "zbuffer_size": 40, "image_size": 32},
    "alignment": {"n_hypotheses": 16, "refine_steps": 1, "max_views": 2, "pca_dim": 8, "rescore_top": 4, "top_k": 1},
}


def cli(*args):
    r = subprocess.run(
        [sys.executable, "-m", "every9d.cli.app", *map(str, args)], capture_output=True, text=True, timeout=300
    )
    return r.returncode, r.stdout, r.stderr


def assert_one_line_error(code, err, *needles):
    assert code == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for n in needles:
        assert n in lines[0], (n, lines[0])


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    """A workspace after one simulated iteration with accepted videos."""
    from every9d.pipeline import (
        init_workspace,
        run_align,
        run_cluster,
        run_reconstruct,
        simulate_annotations,
        simulate_verification,
    )

    root = tmp_path_factory.mktemp("cli")
    quick_world(root / "world", ("bowl",), 3, 6, 48)
    ws, _, _ = init_workspace(root / "ws", root / "world", "synth", TINY)
    run_reconstruct(ws)
    run_cluster(ws, budget=1)
    simulate_annotations(ws)
    run_align(ws)
    simulate_verification(ws)
    assert any(d.decision == "accept" for d in ws.final_decisions().values())
    return ws


def test_corrupt_and_foreign_databases(tmp_path):
    (tmp_path / "corrupt").mkdir()
    (tmp_path / "corrupt" / "workspace.sqlite").write_bytes(b"\x00garbage" * 500)
    assert_one_line_error(*cli("status", tmp_path / "corrupt")[::2], "workspace.sqlite", "not a database")
    (tmp_path / "foreign").mkdir()
    db = sqlite3.connect(tmp_path / "foreign" / "workspace.sqlite")
    db.execute("CREATE TABLE photos (path TEXT)")
    db.commit()
    db.close()
    for cmd in (["status"], ["queue"], ["references"], ["align"], ["export", "--out", tmp_path / "o"]):
        code, _, err = cli(cmd[0], tmp_path / "foreign", *cmd[1:])
        assert_one_line_error(code, err, "not an every9d workspace")
    assert_one_line_error(*cli("status", tmp_path / "nothing")[::2], "not an every9d workspace")


def test_output_paths_that_are_files_or_unwritable(done, tmp_path):
    f = tmp_path / "a_file"
    f.write_text("keep me")
    assert_one_line_error(*cli("export", done.path, "--out", f)[::2], str(f), "not a folder")
    assert f.read_text() == "keep me"
    # a folder nobody may create files in (as root permissions do not bind: /proc refuses everyone)
    assert_one_line_error(*cli("export", done.path, "--out", "/proc/every9d-export")[::2], "/proc/every9d-export")
    assert_one_line_error(*cli("status", done.path, "--plot", "/proc/every9d/status.png")[::2], "status.png")
    assert_one_line_error(*cli("init", f, "--data", tmp_path)[::2], "not a directory")


def test_human_stage_files_that_apply_nothing_fail(done, tmp_path):
    empty = tmp_path / "none.jsonl"
    empty.write_text("\n")
    assert_one_line_error(*cli("annotate", done.path, "--from-file", empty)[::2], "nothing applied")
    ref = sorted(done.references(1))[0]
    again = tmp_path / "again.jsonl"
    again.write_text('{"video_id": "%s", "R": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0,0], "extent": [1,1,1]}\n' % ref)
    assert_one_line_error(
        *cli("annotate", done.path, "--from-file", again)[::2], "nothing applied", "already annotated"
    )
    assert_one_line_error(
        *cli("verify", done.path, "--from-file", tmp_path / "missing.jsonl")[::2], "missing.jsonl", "cannot read"
    )
    bad = tmp_path / "bad.jsonl"
    bad.write_bytes(b"\xff\xfe\x00")
    assert_one_line_error(*cli("verify", done.path, "--from-file", bad)[::2], "bad.jsonl", "UTF-8")


@contextlib.contextmanager
def small_disk(path):
    """A 64 KiB tmpfs at `path` (a real full disk), or None where mounting is not allowed."""
    path.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(path)], capture_output=True)
    try:
        yield path if r.returncode == 0 else None
    finally:
        if r.returncode == 0:
            subprocess.run(["umount", str(path)], capture_output=True)


def test_a_full_disk_during_export_is_one_line_and_leaves_no_partial_file(done, tmp_path):
    # a real full disk where this machine allows a tmpfs
    with small_disk(tmp_path / "disk") as disk:
        if disk is None:
            pytest.skip("cannot mount a tmpfs here (needs root)")
        (disk / "filler").write_bytes(b"x" * (64 * 1024 - 4096))
        code, _, err = cli("export", done.path, "--out", disk / "export")
        assert_one_line_error(code, err, "No space left on device")
        assert not [p for p in (disk / "export").rglob("*") if p.is_file()] if (disk / "export").exists() else True


def test_cluster_choices_are_checked_by_the_cli_with_the_flag_named(done):
    code, _, err = cli("cluster", done.path, "--grouping", "kmean", "--k", "1")
    assert code == 2 and "Traceback" not in err and "'--grouping'" in err and "'kmean' is not one of" in err
    code, _, err = cli("iterate", done.path, "--reference", "best", "--k", "1")
    assert code == 2 and "Traceback" not in err and "'--reference'" in err and "'best' is not one of" in err
    # the library's own message names the argument, the CLI's the flags
    assert_one_line_error(*cli("cluster", done.path)[::2], "give exactly one of --k N or --budget N")
    from every9d.errors import InputError
    from every9d.loop.policy import check_partition

    with pytest.raises(InputError, match=r"^grouping: expected one of kmeans, category, got 'kmean'$"):
        check_partition("kmean", "medoid", 1, 3)
    with pytest.raises(InputError, match=r"^k 4: expected 1..3 \(the pool has 3 videos\)$"):
        check_partition("kmeans", "medoid", 4, 3)
    check_partition("category", "random", None, 3)  # no k needed
    check_partition("kmeans", "medoid")  # the choices alone, before the pool is known
    with pytest.raises(InputError, match=r"^k None: expected 1..3"):
        check_partition("kmeans", "medoid", None, 3)
