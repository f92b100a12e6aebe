import json
import sqlite3

import numpy as np
import pytest

from every9d.errors import InputError
from every9d.geometry import Similarity, random_rotations
from every9d.pipeline.workspace import DB_NAME, SCHEMA_V1, SCHEMA_VERSION, Workspace, safe_id


def make_ws(tmp_path, **kw):
    data = tmp_path / "data"
    data.mkdir(exist_ok=True)
    return Workspace.create(tmp_path / "ws", data, "synth", **kw)


def test_create_uses_wal_and_current_schema(tmp_path):
    ws = make_ws(tmp_path, config={"alignment": {"n_hypotheses": 8}})
    assert ws.schema_version() == SCHEMA_VERSION == 3
    assert ws.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    tables = {r[0] for r in ws.db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"videos", "stage_status", "iterations", "clusters", "assignments", "reference_annotations",
            "alignments", "poses", "decisions", "schema_version", "meta"} <= tables
    assert ws.config == {"alignment": {"n_hypotheses": 8}}
    assert ws.artifact_root == tmp_path / "ws" / "videos"
    ws.close()
    # reopening with the same data works; other data or a different config is refused
    again = Workspace.create(tmp_path / "ws", tmp_path / "data", "synth")
    assert again.format == "synth"
    (tmp_path / "other").mkdir()
    with pytest.raises(InputError, match="already exists"):
        Workspace.create(tmp_path / "ws", tmp_path / "other", "synth")
    with pytest.raises(InputError, match="different --config"):
        Workspace.create(tmp_path / "ws", tmp_path / "data", "synth", config={"alignment": {}})


def test_open_errors(tmp_path):
    with pytest.raises(InputError, match="not an every9d workspace"):
        Workspace.open(tmp_path)
    ws = make_ws(tmp_path)
    ws.db.execute("UPDATE schema_version SET version = 99")
    ws.close()
    with pytest.raises(InputError, match="newer"):
        Workspace.open(tmp_path / "ws")


def test_migration_from_v1_keeps_rows_and_fills_new_columns(tmp_path):
    path = tmp_path / "old"
    path.mkdir()
    db = sqlite3.connect(path / DB_NAME)
    db.executescript(SCHEMA_V1)
    db.executescript(
        """
        INSERT INTO schema_version VALUES (1);
        INSERT INTO meta VALUES ('data_root', '/data'), ('format', 'synth'), ('config', '{}');
        INSERT INTO videos VALUES ('mug/1', 'mug', '/data/mug/1', 'synth', 12, 't');
        INSERT INTO videos VALUES ('mug/2', 'mug', '/data/mug/2', 'synth', 12, 't');
        INSERT INTO iterations VALUES (1, 'open', 1, 1, 'kmeans', 'medoid', 0, 't', NULL);
        INSERT INTO clusters VALUES (1, 0, 'mug/1', 2);
        INSERT INTO alignments VALUES (1, 'mug/2', 'mug/1', 1, NULL, NULL, '{"confidence": 0.75, "geo": 0.1}', 'a.npz', 't');
        INSERT INTO decisions VALUES (1, 'mug/2', 'accept', 'fine', 't');
        """
    )
    db.commit()
    db.close()
    ws = Workspace.open(path)
    assert ws.schema_version() == SCHEMA_VERSION
    a = ws.alignment(1, "mug/2")
    assert a["confidence"] == 0.75 and a["scores"]["geo"] == 0.1 and a["reference"] == "mug/1"
    assert ws.decisions(1) == {"mug/2": ("accept", "fine", "unknown")}
    assert [c.reference_video for c in ws.clusters(1)] == ["mug/1"]
    # the v3 table exists and works
    ws.write_pose(1, "mug/2", Similarity(t=[1, 2, 3]), [1, 1, 1], 12, "a.npz")
    assert ws.pose(1, "mug/2")["n_frames"] == 12
    ws.close()
    assert Workspace.open(path).schema_version() == SCHEMA_VERSION  # idempotent


def test_clustering_annotation_alignment_roundtrip(tmp_path):
    ws = make_ws(tmp_path)
    vids = [f"cat{i % 2}/v{i}" for i in range(6)]
    with ws.transaction():
        for v in vids:
            assert ws.add_video(v, v.split("/")[0], "src", 10)
        assert not ws.add_video(vids[0], "x", "src", 10)  # no duplicate
    labels = np.array([0, 1, 0, 1, 0, 1])
    ws.write_clustering(1, vids, labels, np.linspace(0.5, 1, 6), {0: vids[2], 1: vids[5]}, {"k": 2, "budget": 2, "grouping": "kmeans", "reference_method": "medoid", "seed": 0})
    cl = ws.clusters(1)
    assert [(c.cluster, c.reference_video, c.size) for c in cl] == [(0, vids[2], 3), (1, vids[5], 3)]
    assert ws.reference_of(1, vids[4]) == vids[2]
    assert ws.references(1) == {vids[2], vids[5]}
    assert ws.iteration_info(1)["k"] == 2
    R = random_rotations(1, 0)[0]
    T = Similarity(R, [0.1, 0.2, 0.3], 1.0)
    with ws.transaction():
        ws.write_annotation(1, vids[2], T, [1, 2, 3], "alice", "file")
        ws.write_alignment(1, vids[0], vids[2], True, None, Similarity(R, [1, 0, 0], 2.0), {"geo": 0.2}, 0.9, "x.npz")
        ws.write_alignment(1, vids[0], vids[2], True, None, Similarity(R, [1, 0, 0], 2.0), {"geo": 0.3}, 0.8, "x.npz")
    ann = ws.annotation(vids[2])
    np.testing.assert_allclose(ann.world_from_obj.R, R, atol=1e-10)
    np.testing.assert_allclose(ann.extent, [1, 2, 3])
    a = ws.alignment(1, vids[0])
    assert a["confidence"] == 0.8 and a["scores"] == {"geo": 0.3}
    assert abs(a["ref_from_src"].scale - 2.0) < 1e-9
    assert ws.db.execute("SELECT COUNT(*) FROM alignments").fetchone()[0] == 1


def test_decisions_latest_wins_and_validation(tmp_path):
    ws = make_ws(tmp_path)
    with ws.transaction():
        ws.add_video("a", "mug", "s", 1)
        ws.add_video("b", "mug", "s", 1)
        ws.write_decision(1, "a", "skip", "far", "sim")
        ws.write_decision(2, "a", "accept", None, "sim")
        ws.write_decision(1, "b", "filter", "bad", "sim")
    assert ws.final_decisions() == {"a": (2, "accept"), "b": (1, "filter")}
    with pytest.raises(InputError, match="expected one of"):
        ws.write_decision(1, "a", "maybe", None, "sim")


def test_transaction_rolls_back(tmp_path):
    ws = make_ws(tmp_path)
    with pytest.raises(RuntimeError):
        with ws.transaction():
            ws.add_video("a", "mug", "s", 1)
            raise RuntimeError("boom")
    assert ws.videos() == []
    with ws.transaction():
        ws.add_video("a", "mug", "s", 1)
        with ws.transaction():  # nested joins the outer
            ws.set_status("reconstruct", 0, "a", "done", None, {"recon": "r.npz"})
    assert ws.artifacts("reconstruct", "a") == {"recon": "r.npz"}
    with pytest.raises(ValueError):
        ws.set_status("reconstruct", 0, "a", "weird")


def test_safe_id_is_unique_and_safe():
    ids = ["chair/12_34", "chair_12_34", "a b/../c", "x" * 300]
    names = [safe_id(i) for i in ids]
    assert len(set(names)) == len(ids)
    assert all("/" not in n and ".." not in n and len(n) < 100 for n in names)


def test_dump_ignores_timestamps(tmp_path):
    ws = make_ws(tmp_path)
    with ws.transaction():
        ws.add_video("a", "mug", "s", 1)
    d = ws.dump()
    assert d["videos"] == [("a", "mug", "s", "synth", 1)]
    assert ("format", "synth") in d["meta"] and all(k != "created_at" for k, _ in d["meta"])
    json.dumps(d)  # plain data
