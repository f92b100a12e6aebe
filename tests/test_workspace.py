import json
import sqlite3

import numpy as np
import pytest

from every9d.errors import InputError
from every9d.geometry import FrameMismatchError, Similarity, random_rotations, world_frame
from every9d.pipeline.workspace import DB_NAME, SCHEMA_V1, SCHEMA_VERSION, Workspace, WorkspaceError, safe_id
from every9d.pipeline.workspace.stored import AlignmentRecord, Decision, PoseRecord


def make_ws(tmp_path, **kw):
    data = tmp_path / "data"
    data.mkdir(exist_ok=True)
    return Workspace.create(tmp_path / "ws", data, "synth", **kw)


def test_create_uses_wal_and_current_schema(tmp_path):
    ws = make_ws(tmp_path, config={"alignment": {"n_hypotheses": 8}})
    assert ws.schema_version() == SCHEMA_VERSION == 10
    assert ws.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    tables = {r[0] for r in ws.db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {
        "videos",
        "stage_status",
        "iterations",
        "clusters",
        "assignments",
        "reference_annotations",
        "alignments",
        "poses",
        "decisions",
        "schema_version",
        "meta",
    } <= tables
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
        INSERT INTO meta VALUES ('data_root', '/data'), ('format', 'synth'),
            ('config', '{"alignment": {"alpha": 0.3, "n_hypotheses": 64}}');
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
    # v7: a renamed config field is stored under its new name, and the config builds
    assert ws.config == {"alignment": {"appearance_weight": 0.3, "n_hypotheses": 64}}
    from every9d.pipeline.config import PipelineConfig

    assert PipelineConfig.from_dict(ws.config).alignment.appearance_weight == 0.3
    a = ws.alignment(1, "mug/2")
    assert a.confidence == 0.75 and a.scores["geo"] == 0.1 and a.reference == "mug/1"
    d = ws.decisions(1)["mug/2"]
    assert (d.decision, d.reason, d.who) == ("accept", "fine", "unknown")
    assert [c.reference_video for c in ws.clusters(1)] == ["mug/1"]
    # the v3 table (as v4) exists and works
    ws.write_pose(
        PoseRecord("mug/2", 1, "aligned", Similarity(t=[1, 2, 3], dst=world_frame("mug/2"), src="obj"), [1, 1, 1], 12)
    )
    assert ws.pose(1, "mug/2").n_frames == 12
    ws.close()
    assert Workspace.open(path).schema_version() == SCHEMA_VERSION  # idempotent


def test_migration_to_v8_renames_the_frame_counts_and_keeps_the_artifact_keys(tmp_path):
    from every9d.cache import config_key
    from every9d.pipeline.config import PipelineConfig

    old = {
        "data": {"frame_stride": 2, "max_frames": 40},
        "reconstruction": {"n_frames": 12, "max_points": 3000},
        "features": {"max_frames": 8, "embedding_frames": 16},
    }
    ws = Workspace.create(tmp_path / "ws", tmp_path, "synth", config=old)
    with ws.transaction():  # as a v7 workspace left it
        ws.db.execute("UPDATE schema_version SET version = 7")
    ws.close()
    ws = Workspace.open(tmp_path / "ws")
    assert ws.schema_version() == SCHEMA_VERSION == 10
    assert ws.config == {
        "data": {"load_stride": 2, "load_frames": 40},
        "reconstruction": {"sample_frames": 12, "max_points": 3000},
        "features": {"projection_frames": 8, "embedding_frames": 16},
    }
    cfg = PipelineConfig.from_dict(ws.config)
    assert (cfg.data.load_stride, cfg.data.load_frames) == (2, 40)
    assert (cfg.reconstruction.sample_frames, cfg.features.projection_frames) == (12, 8)
    # the artifacts computed before the rename stay valid: their keys spell the old names
    from every9d.cache import key_form

    recon = key_form(cfg.reconstruction)
    assert recon["n_frames"] == 12 and "sample_frames" not in recon
    assert key_form(cfg.data)["frame_stride"] == 2 and key_form(cfg.features)["max_frames"] == 8
    assert config_key(cfg.reconstruction) != config_key(PipelineConfig().reconstruction)


def test_clustering_annotation_alignment_roundtrip(tmp_path):
    ws = make_ws(tmp_path)
    vids = [f"cat{i % 2}/v{i}" for i in range(6)]
    with ws.transaction():
        for v in vids:
            assert ws.add_video(v, v.split("/")[0], "src", 10)
        assert not ws.add_video(vids[0], "x", "src", 10)  # no duplicate
    labels = np.array([0, 1, 0, 1, 0, 1])
    ws.write_clustering(
        1,
        vids,
        labels,
        np.linspace(0.5, 1, 6),
        {0: vids[2], 1: vids[5]},
        {"k": 2, "budget": 2, "grouping": "kmeans", "reference_method": "medoid", "seed": 0},
    )
    cl = ws.clusters(1)
    assert [(c.cluster, c.reference_video, c.size) for c in cl] == [(0, vids[2], 3), (1, vids[5], 3)]
    assert ws.reference_of(1, vids[4]) == vids[2]
    assert ws.references_by_video(1) == {v: (vids[2] if labels[i] == 0 else vids[5]) for i, v in enumerate(vids)}
    assert ws.references(1) == {vids[2], vids[5]}
    assert ws.iteration_info(1).k == 2
    R = random_rotations(1, 0)[0]
    T = Similarity(R, [0.1, 0.2, 0.3], 1.0, dst=world_frame(vids[2]), src="obj")
    ref_from_src = Similarity(R, [1, 0, 0], 2.0, dst=world_frame(vids[2]), src=world_frame(vids[0]))
    with ws.transaction():
        ws.write_annotation(1, vids[2], T, [1, 2, 3], "alice", "file", seconds=12.5)
        ws.write_alignment(AlignmentRecord(vids[0], 1, vids[2], True, None, ref_from_src, {"geo": 0.2}, 0.9))
        ws.write_alignment(AlignmentRecord(vids[0], 1, vids[2], True, None, ref_from_src, {"geo": 0.3}, 0.8))
    ann = ws.annotation(vids[2])
    np.testing.assert_allclose(ann.world_from_obj.R, R, atol=1e-15)
    np.testing.assert_allclose(ann.extent, [1, 2, 3])
    assert (ann.who, ann.seconds, ann.world_from_obj.name) == ("alice", 12.5, f"world:{vids[2]}_from_obj")
    a = ws.alignment(1, vids[0])
    assert a.confidence == 0.8 and a.scores == {"geo": 0.3}
    assert abs(a.ref_from_src.scale - 2.0) < 1e-12 and a.ref_from_src.name == f"world:{vids[2]}_from_world:{vids[0]}"
    assert list(ws.alignments(1)) == [vids[0]]
    # stored transforms compose across the two videos: the source's pose is the annotation carried over
    src_from_obj = a.ref_from_src.inverse() @ ann.world_from_obj
    assert src_from_obj.name == f"world:{vids[0]}_from_obj"
    np.testing.assert_allclose(ref_from_src.apply(src_from_obj.apply(np.eye(3))), T.apply(np.eye(3)), atol=1e-12)
    with pytest.raises(FrameMismatchError):
        ann.world_from_obj.inverse() @ a.ref_from_src.inverse()


def test_frames_are_checked_on_write(tmp_path):
    ws = make_ws(tmp_path)
    with ws.transaction():
        ws.add_video("a", "mug", "s", 1)
        ws.add_video("b", "mug", "s", 1)
    with pytest.raises(InputError, match="world:a_from_obj"):
        with ws.transaction():
            ws.write_annotation(1, "a", Similarity(dst=world_frame("b"), src="obj"), [1, 1, 1], "x", "y")
    with pytest.raises(InputError, match="world:b_from_world:a"):
        with ws.transaction():
            ws.write_alignment(AlignmentRecord("a", 1, "b", True, None, Similarity(dst="world", src="world"), {}, 0.5))
    with pytest.raises(InputError, match="rigid"):
        with ws.transaction():
            ws.write_pose(
                PoseRecord("a", 1, "aligned", Similarity(scale=2, dst=world_frame("a"), src="obj"), [1, 1, 1], 3)
            )
    assert ws.annotations() == {} and ws.alignments(1) == {} and ws.poses() == {}


def test_migration_from_v3_names_frames_and_replaces_the_reference_sentinel(tmp_path):
    """A v3 workspace recorded a reference as an identity alignment with reason 'reference' and stored
    bare 4x4 matrices; v4 gives the pose kind 'reference' and names every transform's frames."""
    path = tmp_path / "v3"
    path.mkdir()
    db = sqlite3.connect(path / DB_NAME)
    db.executescript(SCHEMA_V1)
    db.execute("INSERT INTO schema_version VALUES (1)")
    from every9d.pipeline.workspace import MIGRATIONS

    MIGRATIONS[1](db)
    MIGRATIONS[2](db)
    db.execute("UPDATE schema_version SET version = 3")
    R = random_rotations(1, 3)[0]
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, [1, 2, 3]
    S = np.eye(4)
    S[:3, :3], S[:3, 3] = 2 * R.T, [0, 1, 0]
    rows = f"""
        INSERT INTO meta VALUES ('data_root', '/data'), ('format', 'synth'), ('config', '{{}}');
        INSERT INTO videos VALUES ('ref', 'mug', 's', 'synth', 4, 't'), ('src', 'mug', 's', 'synth', 5, 't');
        INSERT INTO iterations VALUES (1, 'open', 1, 1, 'kmeans', 'medoid', 0, 't', NULL);
        INSERT INTO clusters VALUES (1, 0, 'ref', 2);
        INSERT INTO assignments VALUES (1, 'ref', 0, 1.0), (1, 'src', 0, 0.9);
        INSERT INTO reference_annotations VALUES ('ref', 1, '{json.dumps(M.tolist())}', '[1, 2, 3]', 'file', 't', 'alice');
        INSERT INTO alignments VALUES (1, 'ref', 'ref', 1, 'reference', '{json.dumps(np.eye(4).tolist())}', '{{}}', 'p.npz', 't', 1.0);
        INSERT INTO alignments VALUES (1, 'src', 'ref', 1, NULL, '{json.dumps(S.tolist())}', '{{}}', 'q.npz', 't', 0.7);
        INSERT INTO poses VALUES (1, 'ref', '{json.dumps(M.tolist())}', '[1, 2, 3]', 4, 'p.npz');
        INSERT INTO poses VALUES (1, 'src', '{json.dumps(M.tolist())}', '[2, 2, 2]', 5, 'q.npz');
        INSERT INTO stage_status VALUES ('align', 1, 'ref', 'done', NULL, '{{"poses": "p.npz"}}', 't');
        INSERT INTO stage_status VALUES ('align', 1, 'src', 'done', NULL, '{{"poses": "q.npz"}}', 't');
        INSERT INTO decisions VALUES (1, 'ref', 'accept', 'reference (annotated)', 't', 'alice');
    """
    for stmt in rows.split(";"):
        if stmt.strip():
            db.execute(stmt)
    db.commit()
    db.close()
    ws = Workspace.open(path)
    assert ws.schema_version() == SCHEMA_VERSION
    assert ws.pose(1, "ref").kind == "reference" and ws.pose(1, "src").kind == "aligned"
    assert list(ws.alignments(1)) == ["src"]  # the fake identity alignment is gone
    assert set(ws.stage_rows("align", 1)) == {"src"}
    a = ws.alignment(1, "src")
    assert a.ref_from_src.name == "world:ref_from_world:src" and abs(a.ref_from_src.scale - 2) < 1e-12
    ann = ws.annotation("ref")
    assert ann.world_from_obj.name == "world:ref_from_obj" and ann.seconds is None
    np.testing.assert_allclose(ann.world_from_obj.matrix, M, atol=1e-15)
    assert ws.pose(1, "src").world_from_obj.name == "world:src_from_obj"


def test_corrupt_foreign_and_readonly_databases_are_one_line_errors(tmp_path):
    bad = tmp_path / "corrupt"
    bad.mkdir()
    (bad / DB_NAME).write_bytes(b"this is not an sqlite file at all" * 100)
    with pytest.raises(WorkspaceError, match="workspace.sqlite: .*not a database"):
        Workspace.open(bad)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    db = sqlite3.connect(foreign / DB_NAME)
    db.execute("CREATE TABLE t (x)")
    db.commit()
    db.close()
    with pytest.raises(WorkspaceError, match="not an every9d workspace"):
        Workspace.open(foreign)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(InputError, match="not a directory"):
        Workspace.create(tmp_path / "afile", tmp_path, "synth")


def test_readonly_folder_and_full_disk_roll_back_and_keep_what_was_committed(tmp_path):
    import os

    ws = make_ws(tmp_path)
    with ws.transaction():
        ws.add_video("a", "mug", "s", 1)
    # a full disk: SQLite cannot grow the file past max_page_count (SQLITE_FULL, as on a full disk)
    pages = ws.db.execute("PRAGMA page_count").fetchone()[0]
    ws.db.execute(f"PRAGMA max_page_count = {pages}")
    with pytest.raises(WorkspaceError, match="rolled back.*full"):
        with ws.transaction():
            for i in range(2000):
                ws.add_video(f"v{i:05d}-" + "x" * 200, "mug", "s", 1)
    ws.db.execute("PRAGMA max_page_count = 1073741823")
    assert [v.video_id for v in ws.videos()] == ["a"]
    ws.close()
    # a read-only database: file permissions where they bind (not for root), else SQLite's query_only
    ro = Workspace.open(tmp_path / "ws")
    if os.geteuid() != 0:
        (tmp_path / "ws" / DB_NAME).chmod(0o444)
        ro.close()
        ro = Workspace.open(tmp_path / "ws")
    else:
        ro.db.execute("PRAGMA query_only = ON")
    with pytest.raises(WorkspaceError, match="readonly|read-only|cannot write"):
        with ro.transaction():
            ro.add_video("b", "mug", "s", 1)
    assert [v.video_id for v in ro.videos()] == ["a"]


def test_decisions_latest_wins_and_validation(tmp_path):
    ws = make_ws(tmp_path)
    with ws.transaction():
        ws.add_video("a", "mug", "s", 1)
        ws.add_video("b", "mug", "s", 1)
        ws.write_decision(1, "a", "skip", "far", "sim", mode="unknown")
        ws.write_decision(2, "a", "accept", None, "sim", mode="unknown")
        ws.write_decision(1, "b", "filter", "bad", "sim", mode="unknown")
    final = {v: (d.iteration, d.decision) for v, d in ws.final_decisions().items()}
    assert final == {"a": (2, "accept"), "b": (1, "filter")}
    assert isinstance(ws.decision(1, "a"), Decision) and ws.decision(1, "a").reason == "far"
    with ws.transaction():
        assert ws.delete_decision(2, "a") and not ws.delete_decision(2, "a")
    assert ws.final_decisions()["a"].decision == "skip"
    with pytest.raises(InputError, match="expected one of"):
        ws.write_decision(1, "a", "maybe", None, "sim", mode="unknown")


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


def _bookkeeping_ws(tmp_path, n=9):
    """Two iterations over n videos: iteration 1 clusters all (3 clusters), annotates two references,
    aligns the rest, decides most; iteration 2 re-clusters what was skipped."""
    ws = make_ws(tmp_path)
    vids = [f"v{i}" for i in range(n)]
    R = random_rotations(n, 1)
    with ws.transaction():
        for v in vids:
            ws.add_video(v, "mug" if v < "v5" else "cup", "s", 4)
            ws.set_status("reconstruct", 0, v, "done", None, {"recon": f"r-{v}.npz", "surface": "s", "embedding": "e"})
    labels = np.array([i % 3 for i in range(n)])
    ws.write_clustering(1, vids, labels, np.ones(n), {0: "v0", 1: "v1", 2: "v2"}, {"k": 3})
    with ws.transaction():
        for ref in ("v0", "v1"):
            T = Similarity(R[0], np.zeros(3), dst=world_frame(ref), src="obj")
            ws.write_annotation(1, ref, T, [1, 1, 1], "ann", "file")
            ws.write_pose(PoseRecord(ref, 1, "reference", T, np.ones(3), 4))
            ws.write_decision(1, ref, "accept", "reference (annotated)", "ann", mode="unknown")
        for i, v in enumerate(vids[3:], 3):
            ref = f"v{i % 3}"
            if ref == "v2":
                continue  # its reference is not annotated
            ok = i != 4
            T = Similarity(R[i], np.ones(3), dst=world_frame(ref), src=world_frame(v)) if ok else None
            ws.write_alignment(AlignmentRecord(v, 1, ref, ok, None if ok else "no overlap", T, {"x": 1.0}, 0.1 * i))
            ws.set_status("align", 1, v, "done", None, {})
            if ok:
                ws.write_pose(
                    PoseRecord(
                        v, 1, "aligned", Similarity(R[i], np.zeros(3), dst=world_frame(v), src="obj"), np.ones(3), 4
                    )
                )
        ws.write_decision(1, "v3", "accept", None, "ver", mode="unknown")
        ws.write_decision(1, "v4", "skip", "failed", "ver", mode="unknown")
        ws.write_decision(1, "v6", "filter", "bad", "ver", mode="unknown")
        ws.write_decision(1, "v7", "skip", "far", "ver", mode="unknown")
    return ws, vids


def test_column_only_and_aggregate_queries_agree_with_the_full_reads(tmp_path):
    ws, vids = _bookkeeping_ws(tmp_path)
    assert ws.video_count() == len(vids) and ws.assignment_count(1) == len(vids) and ws.cluster_count(1) == 3
    assert ws.annotation_count(1) == 2
    assert [(c.reference_video, c.cluster, c.category) for c in ws.pending_reference_rows(1)] == [("v2", 2, "mug")]
    rows = ws.stage_rows("align", 1)
    assert ws.stage_statuses("align", 1) == {v: (r.status, r.error) for v, r in rows.items()}
    assert ws.posed_videos(1) == {v for _, v in ws.poses(1)}
    assert ws.alignment_reasons(1) == {v: a.reason for v, a in ws.alignments(1).items()}
    assert ws.alignment_reasons(1)["v4"] == "no overlap"
    full = ws.decisions(1)
    assert ws.decision_counts(1) == {"accept": 3, "skip": 2, "filter": 1}
    assert ws.decision_counts(1) == {
        d: sum(x.decision == d for x in full.values()) for d in ("accept", "skip", "filter")
    }
    # a decision of a video not assigned in the iteration counts only without assigned_only
    with ws.transaction():
        ws.add_video("stray", "mug", "s", 4)
        ws.write_decision(1, "stray", "filter", None, "ver", mode="unknown")
    assert ws.decision_counts(1)["filter"] == 2 and ws.decision_counts(1, assigned_only=True)["filter"] == 1
    assert ws.alignment_counts() == {v: 1 for v in ws.alignments(1)}


def test_accepted_videos_stream_in_pages_with_pose_alignment_and_artifacts(tmp_path):
    ws, vids = _bookkeeping_ws(tmp_path)
    # iteration 2: the skipped v7 is accepted again (its latest decision wins), v4 stays skipped
    ws.write_clustering(2, ["v4", "v7"], np.array([0, 0]), np.ones(2), {0: "v7"}, {"k": 1})
    T = Similarity(random_rotations(1, 5)[0], np.zeros(3), dst=world_frame("v7"), src="obj")
    with ws.transaction():
        ws.write_annotation(2, "v7", T, [1, 2, 3], "ann", "file")
        ws.write_pose(PoseRecord("v7", 2, "reference", T, np.array([1.0, 2, 3]), 4))
        ws.write_decision(2, "v7", "accept", "reference (annotated)", "ann", mode="unknown")
    final = ws.final_decisions()
    expected = sorted(v for v, d in final.items() if d.decision == "accept")
    for batch in (1, 2, 1000):  # pages of any size give the same stream
        got = list(ws.accepted_videos(batch=batch))
        assert [a.video_id for a in got] == expected == ["v0", "v1", "v3", "v7"]
    by = {a.video_id: a for a in got}
    assert [vid for vid, _ in ws.accepted_categories()] == expected
    assert dict(ws.accepted_categories())["v7"] == "cup"
    assert by["v7"].decision == final["v7"] and by["v7"].pose.iteration == 2 and by["v7"].pose.kind == "reference"
    np.testing.assert_allclose(by["v7"].pose.extent, [1, 2, 3])
    assert by["v3"].reference == "v0" and by["v3"].confidence == pytest.approx(0.3) and by["v3"].pose.kind == "aligned"
    assert by["v0"].reference is None and by["v3"].recon_artifacts["recon"] == "r-v3.npz"
    assert ws.accepted_without_pose() is None
    assert [(v, d.decision) for v, _, d in ws.final_decisions_except("accept")] == [("v4", "skip"), ("v6", "filter")]
    assert ws.final_decision_counts(1) == {"accept": 4, "skip": 1, "filter": 1}
    with ws.transaction():
        ws.write_decision(
            1, "v5", "accept", None, "ver", mode="unknown"
        )  # accepted without a pose: the export refuses it
    assert ws.accepted_without_pose() == ("v5", 1)
    assert next(a for a in ws.accepted_videos() if a.video_id == "v5").pose is None
