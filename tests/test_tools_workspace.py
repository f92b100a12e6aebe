"""What the workspace keeps for the browser tools (schema v5): leases of queue items, reviews of
reference annotations, the review-before-alignment setting (and `run_align` honouring it)."""

import sqlite3

import numpy as np
import pytest
from tools_fixtures import clustered_workspace

from every9d.errors import InputError
from every9d.geometry import Similarity, random_rotations, world_frame
from every9d.pipeline.stages import review_reference
from every9d.pipeline.workspace import DB_NAME, MIGRATIONS, SCHEMA_V1, SCHEMA_VERSION, Workspace
from every9d.pipeline.workspace.stored import PoseRecord


def _v4_workspace(path):
    path.mkdir()
    db = sqlite3.connect(path / DB_NAME)
    db.executescript(SCHEMA_V1)
    db.execute("INSERT INTO schema_version VALUES (1)")
    for v in (1, 2, 3):
        MIGRATIONS[v](db)
    db.execute("UPDATE schema_version SET version = 4")
    T = Similarity(random_rotations(1, 0)[0], [1, 2, 3], dst=world_frame("ref"), src="obj").to_dict()
    import json

    for stmt in f"""
        INSERT INTO meta VALUES ('data_root', '/data'), ('format', 'synth'), ('config', '{{}}');
        INSERT INTO videos VALUES ('ref', 'mug', 's', 'synth', 4, 't'), ('src', 'mug', 's', 'synth', 5, 't');
        INSERT INTO iterations VALUES (1, 'open', 1, 1, 'kmeans', 'medoid', 0, 't', NULL);
        INSERT INTO clusters VALUES (1, 0, 'ref', 2);
        INSERT INTO assignments VALUES (1, 'ref', 0, 1.0), (1, 'src', 0, 0.9);
        INSERT INTO reference_annotations VALUES ('ref', 1, '{json.dumps(T)}', '[1, 2, 3]', 'file', 't', 'alice', 12.5);
        INSERT INTO decisions VALUES (1, 'ref', 'accept', 'reference (annotated)', 't', 'alice')
    """.split(";"):
        db.execute(stmt)
    db.commit()
    db.close()


def test_migration_from_v4_adds_leases_reviews_and_the_review_setting(tmp_path):
    _v4_workspace(tmp_path / "v4")
    ws = Workspace.open(tmp_path / "v4")
    assert ws.schema_version() == SCHEMA_VERSION == 10
    assert ws.review_required() is False
    ann = ws.annotation("ref")
    assert (ann.who, ann.seconds) == ("alice", 12.5)  # v4 rows are untouched
    assert ws.unreviewed_annotations(1) == ["ref"] and ws.leases() == []
    assert ws.cycle_checked(1) == {}  # v6: the alignments table has the cycle-check columns
    ws.set_review_required(True)
    ws.close()
    ws = Workspace.open(tmp_path / "v4")  # idempotent, and the setting persists
    assert ws.schema_version() == SCHEMA_VERSION and ws.review_required() is True


def _ws(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    ws = Workspace.create(tmp_path / "ws", data, "synth")
    with ws.transaction():
        for i in range(6):
            ws.add_video(f"v{i}", "mug", "s", 4)
    return ws


def test_leases_are_exclusive_renewed_and_expire(tmp_path):
    ws = _ws(tmp_path)
    queue = [f"v{i}" for i in range(6)]
    a = ws.acquire_leases("verify", 1, queue, "pageA", "ann", 2, ttl_s=10, at=100.0)
    b = ws.acquire_leases("verify", 1, queue, "pageB", "bob", 3, ttl_s=10, at=101.0)
    assert a == ["v0", "v1"] and b == ["v2", "v3", "v4"]  # never the same item for two pages
    # asking again returns the same items (a reload), in queue order, renewed
    assert ws.acquire_leases("verify", 1, queue, "pageA", "ann", 2, ttl_s=10, at=105.0) == ["v0", "v1"]
    assert ws.lease_of("verify", 1, "v0", at=114.0).holder == "pageA"
    # a decision ends the lease at the next acquire; the page gets the next free item
    ws.write_decision(1, "v0", "accept", None, "ann", mode="unknown")
    assert ws.acquire_leases("verify", 1, queue, "pageA", "ann", 2, ttl_s=10, at=106.0) == ["v1", "v5"]
    # pageB's browser went away: after its leases expire, its items go to pageA
    assert ws.acquire_leases("verify", 1, queue, "pageA", "ann", 5, ttl_s=10, at=112.0) == [
        "v1",
        "v2",
        "v3",
        "v4",
        "v5",
    ]
    # one item: held by someone else -> their lease comes back, nothing changes
    other = ws.take_lease("verify", 1, "v2", "pageB", "bob", 10, at=113.0)
    assert other.holder == "pageA"
    assert ws.renew_leases("pageA", 10, at=120.0) == 5
    assert ws.release_leases("pageA", "verify", "v1") == 1
    assert ws.take_lease("verify", 1, "v1", "pageB", "bob", 10, at=121.0).holder == "pageB"
    assert ws.release_leases("pageA") == 4 and [l.video_id for l in ws.leases(at=121.0)] == ["v1"]
    with pytest.raises(InputError, match="tool must be"):
        ws.acquire_leases("sort", 1, queue, "p", "x", 1, 10)


def test_leases_of_different_tools_are_independent(tmp_path):
    ws = _ws(tmp_path)
    assert ws.acquire_leases("annotate", 1, ["v0"], "p1", "a", 1, 10, at=0) == ["v0"]
    assert ws.acquire_leases("verify", 1, ["v0"], "p2", "b", 1, 10, at=0) == ["v0"]
    assert ws.acquire_leases("annotate", 1, ["v0"], "p2", "b", 1, 10, at=0) == []


def _annotated(tmp_path):
    ws = _ws(tmp_path)
    T = Similarity(random_rotations(1, 1)[0], [0.1, 0.2, 0.3], dst=world_frame("v0"), src="obj")
    with ws.transaction():
        ws.open_iteration(1)
        ws.write_annotation(1, "v0", T, [1, 2, 3], "alice", "tool", 30.0)
        ws.write_pose(PoseRecord("v0", 1, "reference", T, np.array([1.0, 2, 3]), 4))
    return ws, T


def test_review_confirm_keeps_the_annotation_and_both_records(tmp_path):
    ws, T = _annotated(tmp_path)
    with pytest.raises(InputError, match="must repeat"):
        review_reference(ws, "v0", "confirm", T @ Similarity(t=[0, 0, 0.01], dst="obj", src="obj"), [1, 2, 3], "bob")
    rev = review_reference(ws, "v0", "confirm", T, [1, 2, 3], "bob", 4.0)
    assert (
        rev.verdict == "confirm" and rev.who == "bob" and rev.original.who == "alice" and rev.original.seconds == 30.0
    )
    assert ws.unreviewed_annotations(1) == []
    with pytest.raises(InputError, match="already reviewed"):
        review_reference(ws, "v0", "confirm", T, [1, 2, 3], "carol")
    with pytest.raises(InputError, match="no annotation"):
        review_reference(ws, "v1", "confirm", T.renamed(dst=world_frame("v1")), [1, 2, 3], "bob")


def test_review_correction_replaces_annotation_and_pose_keeps_the_original(tmp_path):
    ws, T = _annotated(tmp_path)
    C = Similarity(random_rotations(1, 2)[0], [0, 0, 0], dst=world_frame("v0"), src="obj")
    with pytest.raises(InputError, match=r"^review of .v0.: world_from_obj must be rigid"):
        review_reference(ws, "v0", "correct", Similarity(C.R, C.t, 2.0, dst=C.dst, src="obj"), [1, 1, 1], "bob")
    rev = review_reference(ws, "v0", "correct", C, [3, 2, 1], "bob", 9.0)
    np.testing.assert_allclose(rev.original.world_from_obj.R, T.R)
    np.testing.assert_allclose(rev.world_from_obj.R, C.R)
    ann = ws.annotation("v0")
    np.testing.assert_allclose(ann.world_from_obj.R, C.R)
    assert ann.who == "bob" and list(ann.extent) == [3, 2, 1]
    np.testing.assert_allclose(ws.pose(1, "v0").world_from_obj.R, C.R)
    assert ws.review("v0", 1).original.source == "tool"


def test_run_align_refuses_unreviewed_annotations_when_review_is_required(tmp_path):
    from every9d.pipeline.executors import SerialExecutor
    from every9d.pipeline.simulation import simulate_annotations
    from every9d.pipeline.stages import run_align

    ws = clustered_workspace(tmp_path / "ws")
    simulate_annotations(ws)
    ws.set_review_required(True)
    rep = run_align(ws, SerialExecutor())
    assert rep.done == 0 and ws.alignments(1) == {}
    assert any("refused to align 9 videos" in n and "3 unreviewed" in n for n in rep.notes), rep.notes
    mug_ref = next(c.reference_video for c in ws.clusters(1) if c.category == "mug")
    ann = ws.annotation(mug_ref)
    review_reference(ws, mug_ref, "confirm", ann.world_from_obj, ann.extent, "reviewer")
    rep = run_align(ws, SerialExecutor())
    assert rep.done == 3 and {ws.video(v).category for v in ws.alignments(1)} == {"mug"}
    assert any("refused to align 6 videos" in n for n in rep.notes)
    # without the requirement, nothing waits
    ws.set_review_required(False)
    assert run_align(ws, SerialExecutor()).done == 6
    # a correction after alignment (nothing verified yet) redoes the alignments made from the old annotation
    bottle_ref = next(c.reference_video for c in ws.clusters(1) if c.category == "bottle")
    ann = ws.annotation(bottle_ref)
    review_reference(ws, bottle_ref, "correct", ann.world_from_obj, ann.extent * 2, "x")
    bottles = [v for v in ws.assignments(1) if ws.video(v).category == "bottle" and v != bottle_ref]
    assert all(ws.alignment(1, v) is None and ws.stage_row("align", v, 1).status == "pending" for v in bottles)
    assert run_align(ws, SerialExecutor()).done == len(bottles) == 3  # (test_effort checks the poses it makes)


def test_the_simulated_verifier_takes_a_right_second_opinion_and_only_then(tmp_path):
    """An aligned video whose shown pose is TOP-reversed (its two placements swapped by hand) is skipped
    by the paper's verifier and accepted through its second opinion by one who looks at it; the accepted
    pose is then the right one again, and the align artifact keeps the second opinion (file version 2)."""
    from tools_fixtures import aligned_workspace

    from every9d.pipeline.artifacts import AlignResult
    from every9d.pipeline.simulation import second_opinion_right, simulate_verification, simulated_decision
    from every9d.pipeline.stages.verify import swap_second_opinion

    for use in (False, True):
        ws = aligned_workspace(tmp_path / f"ws{use}")
        right = [v for v in ws.second_opinion_videos(1) if simulated_decision(ws, 1, v)[0] == "accept"]
        assert right
        vid = right[0]
        assert not second_opinion_right(ws, 1, vid)  # TOP reversed is wrong while the shown pose is right
        good = ws.pose(1, vid).world_from_obj
        swap_second_opinion(ws, 1, vid)
        assert simulated_decision(ws, 1, vid)[0] == "skip" and second_opinion_right(ws, 1, vid)
        rep = simulate_verification(ws, second_opinion=use)
        d = ws.decision(1, vid)
        if use:
            assert d.decision == "accept" and rep.applied.get("accept (second opinion)", 0) >= 1
            np.testing.assert_allclose(ws.pose(1, vid).world_from_obj.matrix, good.matrix, atol=1e-9)
        else:
            assert d.decision == "skip" and "accept (second opinion)" not in rep.applied
        art = ws.video_dir(vid) / ws.stage_row("align", vid, 1).artifacts["alignment"]
        res = AlignResult.load(art)
        assert res.second is not None and res.second["kind"] == "top reversed"
        ws.close()
