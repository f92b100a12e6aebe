"""`unannotate_reference` takes a saved annotation back (a stray Enter in the annotation tool): the
annotation, its reference pose and its acceptance go in one transaction, the reference awaits annotation
again and the effort ledger gains an 'undo' line; it is refused, changing nothing, when the video has no
annotation, was reviewed, had videos aligned to it, or belongs to an iteration that is over."""

import numpy as np
import pytest
from tools_fixtures import aligned_workspace, clustered_workspace

from every9d.errors import InputError
from every9d.geometry import OBJ, Similarity, world_frame
from every9d.pipeline.stages import annotate_reference, pending_references, review_reference, unannotate_reference


def _annotate(ws, vid, who="ann"):
    c, s = np.cos(0.3), np.sin(0.3)
    T = Similarity(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.array([0.1, -0.2, 0.3]), 1.0)
    T = T.renamed(dst=world_frame(vid), src=OBJ)
    annotate_reference(ws, vid, T, [0.2, 0.3, 0.4], who, "annotation tool", seconds=7.0, n_frames=12, mode="single")
    return T


def _without_effort(dump):
    return {k: v for k, v in dump.items() if k not in ("effort", "sqlite_sequence")}  # (the ledger's row ids)


def test_taking_an_annotation_back_restores_the_reference_as_it_was(tmp_path):
    ws = clustered_workspace(tmp_path / "ws")
    vid = pending_references(ws)[0].video_id
    before = ws.dump()
    T = _annotate(ws, vid)
    assert vid not in {r.video_id for r in pending_references(ws)}
    taken = unannotate_reference(ws, vid, "ann", "single")
    np.testing.assert_allclose(taken.world_from_obj.R, T.R)
    assert (taken.video_id, taken.iteration, taken.who) == (vid, 1, "ann")
    assert ws.annotation(vid) is None and ws.pose(1, vid) is None and ws.decision(1, vid) is None
    assert vid in {r.video_id for r in pending_references(ws)}
    # every table as before the save, except the ledger: the annotation's line stays, the undo is added
    assert _without_effort(ws.dump()) == _without_effort(before)
    lines = [(e.action, e.mode, e.who, e.iteration, e.video_id, e.outcome, e.seconds) for e in ws.effort_entries()]
    assert lines[-2:] == [
        ("annotation", "single", "ann", 1, vid, "annotation tool", 7.0),
        ("undo", "single", "ann", 1, vid, "annotation", None),
    ]
    # the reference can be annotated again
    _annotate(ws, vid, who="bob")
    assert ws.annotation(vid).who == "bob" and ws.decision(1, vid).reason == "reference (annotated)"


def _refused(ws, vid, why):
    before = ws.dump()
    with pytest.raises(InputError) as err:
        unannotate_reference(ws, vid, "ann", "single")
    msg = str(err.value)
    assert "\n" not in msg and f"'{vid}'" in msg and why in msg, msg
    assert ws.dump() == before  # nothing deleted, nothing added to the ledger
    return msg


def test_refused_without_an_annotation_after_a_review_or_a_new_iteration(tmp_path):
    ws = clustered_workspace(tmp_path / "ws")
    first, second, third = (r.video_id for r in pending_references(ws))
    _refused(ws, first, "it has no annotation")
    T = _annotate(ws, first)
    review_reference(ws, first, "confirm", T, [0.2, 0.3, 0.4], "rev")
    _refused(ws, first, "rev already reviewed it (confirm)")
    _annotate(ws, second)
    with ws.transaction():
        ws.open_iteration(2)
    _refused(ws, second, "it is of iteration 1, and iteration 2 has begun")
    _refused(ws, third, "it has no annotation")


def test_refused_once_videos_were_aligned_to_it(tmp_path):
    ws = aligned_workspace(tmp_path / "ws")
    it = ws.current_iteration()
    refs = sorted(ws.annotations(it))
    counts = {v: ws.aligned_to_count(it, v) for v in refs}
    assert all(n > 0 for n in counts.values())
    for vid in refs:
        _refused(ws, vid, f"{counts[vid]} videos were already aligned to it")


def test_the_persons_undoable_annotation_is_their_latest_that_still_stands(tmp_path):
    from every9d.pipeline.stages import undoable_annotation

    ws = clustered_workspace(tmp_path / "ws")
    a, b, c = (r.video_id for r in pending_references(ws)[:3])
    _annotate(ws, a)
    _annotate(ws, b)
    _annotate(ws, c, who="bob")
    assert undoable_annotation(ws, 1, "ann") == b and undoable_annotation(ws, 1, "bob") == c
    unannotate_reference(ws, b, "ann", "single")
    assert undoable_annotation(ws, 1, "ann") == a  # then the one before
    ann = ws.annotation(a)
    review_reference(ws, a, "confirm", ann.world_from_obj, ann.extent, "rev")
    assert undoable_annotation(ws, 1, "ann") is None  # reviewed: no longer takes back
    assert undoable_annotation(ws, 1, "carol") is None
