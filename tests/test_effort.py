"""Human effort (issue 30): the ledger every person's action goes to, its summary (`every9d effort`),
and the audited fast lane (`every9d audit`, `every9d verify --auto-accept`) on a real aligned workspace."""

import json
import sqlite3
import subprocess
import sys

import numpy as np
import pytest
from tools_fixtures import aligned_workspace

from every9d.errors import InputError
from every9d.geometry import Similarity, random_rotations, world_frame
from every9d.loop.audit import remainder_errors_upper
from every9d.pipeline.effort import effort_curve, effort_plot, effort_summary
from every9d.pipeline.simulation import simulate_audit
from every9d.pipeline.stages import (
    audit_status,
    auto_accept,
    decide,
    draw_audit,
    import_audit,
    import_decisions,
    undo_decision,
    verification_queue,
)
from every9d.pipeline.stages.audit import AUTO_WHO
from every9d.pipeline.workspace import DB_NAME, MIGRATIONS, SCHEMA_V1, SCHEMA_VERSION, Workspace


def cli(*args):
    r = subprocess.run(
        [sys.executable, "-m", "every9d.cli.app", *map(str, args)], capture_output=True, text=True, timeout=300
    )
    return r.returncode, r.stdout, r.stderr


def _unflagged(ws):
    """The tiny world's cycle checks flag most videos; the fast lane needs unflagged ones to work on."""
    with ws.transaction():
        ws.db.execute("UPDATE alignments SET cycle_flagged = 0")
    return ws


def test_the_ledger_keeps_every_human_action_and_the_time_of_undone_ones(tmp_path):
    ws = aligned_workspace(tmp_path / "ws")
    it = ws.current_iteration()
    sim = ws.effort_entries()
    assert [e.action for e in sim] == ["annotation"] * 3 and all(e.simulated for e in sim)  # the template's
    a, b = [r.video_id for r in verification_queue(ws)][:2]
    assert decide(ws, a, "accept", None, "alice", mode="single", seconds=2.5) is None
    assert decide(ws, b, "skip", "pose wrong", "bob", mode="grid", seconds=4.0) is None
    undo_decision(ws, it, b, "bob", "grid")
    assert decide(ws, b, "accept", None, "bob", mode="single", seconds=1.5) is None
    entries = ws.effort_entries()[3:]
    assert [(e.action, e.mode, e.who, e.outcome, e.seconds) for e in entries] == [
        ("decision", "single", "alice", "accept", 2.5),
        ("decision", "grid", "bob", "skip", 4.0),
        ("undo", "grid", "bob", "skip", None),
        ("decision", "single", "bob", "accept", 1.5),
    ]
    assert ws.decision(it, a).mode == "single" and ws.decision(it, a).seconds == 2.5
    s = effort_summary(ws)
    assert s.human_seconds == 8.0  # the undone skip's 4 s were spent all the same
    assert s.human_actions == 3 and s.simulated_actions == 3 and s.untimed_actions == 0
    assert s.decisions["single"].count == 2 and s.decisions["single"].median_s == 2.0
    assert s.decisions["grid"].total_s == 4.0
    assert s.annotations.count == 0  # simulated annotations are not human actions
    assert s.people == {"alice": {"actions": 1, "seconds": 2.5}, "bob": {"actions": 2, "seconds": 5.5}}
    assert s.accepted == 3 + 2  # the references (accepted with their annotation) and the two videos
    assert "8 s" in s.line() and "3 simulated actions" in s.line()
    minutes, actions, accepted = effort_curve(ws)  # the plot's curve: every ledger line a step
    assert minutes[-1] * 60 == pytest.approx(8.0) and actions[-1] == 6 and accepted.tolist() == [0, 1, 2, 3, 4, 4, 4, 5]
    assert effort_plot(ws, tmp_path / "effort.png").stat().st_size > 5000


def test_a_decisions_file_carries_seconds_and_who_and_a_reimport_counts_once(tmp_path):
    ws = aligned_workspace(tmp_path / "ws")
    a, b = [r.video_id for r in verification_queue(ws)][:2]
    f = tmp_path / "d.jsonl"
    f.write_text(
        json.dumps({"video_id": a, "decision": "accept", "seconds": 3, "who": "carol"})
        + "\n"
        + json.dumps({"video_id": b, "decision": "skip"})
        + "\n"
    )
    assert import_decisions(ws, f, "verifier") == (2, [])
    rows = [(e.who, e.mode, e.seconds) for e in ws.effort_entries() if e.action == "decision"]
    assert rows == [("carol", "file", 3.0), ("verifier", "file", None)]
    n, notes = import_decisions(ws, f, "verifier")
    assert n == 0 and len(notes) == 2 and "already has this decision" in notes[0]
    assert len(ws.effort_entries()) == 3 + 2
    assert effort_summary(ws).untimed_actions == 1
    for bad, needle in ((-1, "seconds must be a number >= 0"), ("3", "seconds must be"), (True, "seconds must")):
        f.write_text(json.dumps({"video_id": a, "decision": "accept", "seconds": bad}) + "\n")
        with pytest.raises(InputError, match=f"{f}:1: {needle}"):
            import_decisions(ws, f)
    f.write_text(json.dumps({"video_id": a, "decision": "accept", "who": ""}) + "\n")
    with pytest.raises(InputError, match=f"{f}:1: who must be a person's name"):
        import_decisions(ws, f)


def test_audit_items_come_first_and_auto_accept_takes_only_what_the_audit_certifies(tmp_path):
    ws = _unflagged(aligned_workspace(tmp_path / "ws"))
    it = ws.current_iteration()
    with pytest.raises(InputError, match="nothing is accepted without an audit"):
        auto_accept(ws, 0.5)
    info = draw_audit(ws, 5, seed=2)
    assert (info.population, info.drawn, info.seed) == (9, 5, 2)
    sample = [v for v, _ in ws.audit_sample(it)]
    queue = verification_queue(ws)
    assert [r.video_id for r in queue[:5]] == sample and all(r.audit for r in queue[:5])
    assert not any(r.audit for r in queue[5:])
    with pytest.raises(InputError, match="5 of the 5 audit items have no verdict yet"):
        auto_accept(ws, 0.5)
    # verdicts from a file: only audit items are taken
    others = [r.video_id for r in queue[5:]]
    f = tmp_path / "audit.jsonl"
    f.write_text(
        "".join(json.dumps({"video_id": v, "decision": "accept", "seconds": 2}) + "\n" for v in sample + others[:1])
    )
    n, notes = import_audit(ws, f, "dana")
    assert n == 5 and len(notes) == 1 and "not an audit item" in notes[0]
    assert all(e.mode == "audit" for e in ws.effort_entries() if e.action == "decision")
    # a candidate flagged after the draw is never auto-accepted, and the bound is spread over fewer items
    candidates = {v: c for v, _, c in ws.audit_population(it) if v not in sample}
    flagged = max(candidates, key=candidates.get)
    with ws.transaction():
        ws.db.execute("UPDATE alignments SET cycle_flagged = 1 WHERE video_id = ?", (flagged,))
    assert auto_accept(ws, 0.7, dry_run=True).candidates == len(candidates) - 1
    with ws.transaction():
        ws.db.execute("UPDATE alignments SET cycle_flagged = 0 WHERE video_id = ?", (flagged,))
    report = auto_accept(ws, 0.7)
    conf = dict(ws.audit_sample(it))
    low = min(conf.values())
    # 5 right verdicts of a population of 9: the steps pass down to the lowest audited confidence; its
    # bound: the most errors the unaudited items above it could hold (hypergeometric), over those accepted
    expected = sorted(v for v, c in candidates.items() if c >= low)
    n_pop = sum(c >= low for _, _, c in ws.audit_population(it))
    assert report.choice.threshold == low and report.choice.errors == 0
    assert report.choice.bound == pytest.approx(remainder_errors_upper(0, 5, n_pop) / len(expected))
    assert report.choice.bound <= 0.7
    auto = sorted(v for v, d in ws.decisions(it).items() if d.mode == "auto")
    assert auto == expected and report.accepted == len(expected) and len(expected) < len(candidates)
    assert all(ws.decision(it, v).who == AUTO_WHO and "error rate <=" in ws.decision(it, v).reason for v in auto)
    [record] = ws.auto_accepts()
    assert (record.audited, record.errors, record.accepted, record.max_error) == (5, 0, len(expected), 0.7)
    s = effort_summary(ws)
    assert s.auto_accepted == len(expected) and s.decisions["audit"].count == 5 and s.human_seconds == 10.0
    assert s.auto_bounds[0]["threshold"] == record.threshold


def test_an_audit_error_at_the_top_stops_the_fast_lane(tmp_path):
    ws = _unflagged(aligned_workspace(tmp_path / "ws"))
    it = ws.current_iteration()
    draw_audit(ws, 6, seed=0)
    sample = dict(ws.audit_sample(it))
    top = max(sample, key=sample.get)
    for v in sample:
        assert decide(ws, v, "skip" if v == top else "accept", None, "erin", mode="audit") is None
    report = auto_accept(ws, 0.5)
    # every step of the sequence holds the top audited item, an error: with 3 left to accept, that error
    # and the ones the unaudited could hold push every bound over 0.5, so nothing is accepted
    assert all(t.errors >= 1 and t.bound > 0.5 for t in report.choice.tests)
    assert report.choice.threshold is None and report.accepted == 0
    assert not [d for d in ws.decisions(it).values() if d.mode == "auto"] and ws.auto_accepts() == []
    assert report.choice.more_needed and "more right audit verdicts" in "\n".join(report.lines())


def test_a_later_draw_extends_the_first_with_the_same_order(tmp_path):
    one = _unflagged(aligned_workspace(tmp_path / "one"))
    two = _unflagged(aligned_workspace(tmp_path / "two"))
    draw_audit(one, 2, seed=5)
    assert draw_audit(one, 3, seed=5).drawn == 5
    draw_audit(two, 5, seed=5)
    it = one.current_iteration()
    assert one.audit_sample(it) == two.audit_sample(it)
    with pytest.raises(InputError, match="drawn with --seed 5"):
        draw_audit(one, 1, seed=6)
    assert draw_audit(one, 100, seed=5).drawn == 9  # capped at the population
    with pytest.raises(InputError, match="--sample must be a whole number >= 1"):
        draw_audit(one, 0)


def test_the_simulated_audit_is_simulated_and_counts_as_verdicts(tmp_path):
    ws = _unflagged(aligned_workspace(tmp_path / "ws"))
    draw_audit(ws, 5)
    rep = simulate_audit(ws)
    assert sum(rep.applied.values()) == 5
    info, verdicts = audit_status(ws)
    assert all(v.decision is not None for v in verdicts)
    s = effort_summary(ws)
    assert s.human_seconds == 0.0 and s.simulated_actions == 3 + 5
    assert s.simulated_by_action == {"annotation": 3, "decision": 5}
    text = s.table()
    assert "simulated (not human time): 3 annotations, 5 decisions" in text and "nothing to project" in text


def _v9_workspace(path):
    path.mkdir()
    db = sqlite3.connect(path / DB_NAME)
    db.executescript(SCHEMA_V1)
    db.execute("INSERT INTO schema_version VALUES (1)")
    for v in range(1, 9):
        MIGRATIONS[v](db)
    db.execute("UPDATE schema_version SET version = 9")
    T = json.dumps(Similarity(random_rotations(1, 0)[0], [1, 2, 3], dst=world_frame("ref"), src="obj").to_dict())
    for stmt in f"""
        INSERT INTO meta VALUES ('data_root', '/data'), ('format', 'synth'), ('config', '{{}}');
        INSERT INTO videos VALUES ('ref', 'mug', 's', 'synth', 4, 't'), ('src', 'mug', 's', 'synth', 5, 't'),
            ('bad', 'mug', 's', 'synth', 5, 't');
        INSERT INTO iterations VALUES (1, 'open', 1, 1, 'kmeans', 'medoid', 0, 't', NULL);
        INSERT INTO reference_annotations VALUES ('ref', 1, '{T}', '[1, 2, 3]', 'tool', '2026-01-01T00:00:01', 'alice', 30);
        INSERT INTO decisions VALUES (1, 'ref', 'accept', 'reference (annotated)', '2026-01-01T00:00:01', 'alice');
        INSERT INTO decisions VALUES (1, 'src', 'accept', NULL, '2026-01-01T00:00:02', 'bob');
        INSERT INTO decisions VALUES (1, 'bad', 'skip', 'orphan', '2026-01-01T00:00:03', 'pipeline')
    """.split(";"):
        db.execute(stmt)
    db.commit()
    db.close()


def test_migration_to_v10_carries_what_older_files_know_into_the_ledger(tmp_path):
    _v9_workspace(tmp_path / "v9")
    ws = Workspace.open(tmp_path / "v9")
    assert ws.schema_version() == SCHEMA_VERSION == 10
    got = [(e.action, e.mode, e.who, e.video_id, e.seconds) for e in ws.effort_entries()]
    # the annotation with its seconds, bob's decision without them; the pipeline's skip and the reference's
    # acceptance (part of its annotation) are no human actions
    assert got == [("annotation", "unknown", "alice", "ref", 30.0), ("decision", "unknown", "bob", "src", None)]
    assert ws.decision(1, "bad").mode == "pipeline" and ws.decision(1, "src").mode == "unknown"
    s = effort_summary(ws)
    assert s.human_seconds == 30.0 and s.untimed_actions == 1 and s.annotations.median_s == 30.0
    ws.close()
    assert len(Workspace.open(tmp_path / "v9").effort_entries()) == 2  # opening again adds nothing


def test_the_cli_audits_auto_accepts_and_reports_effort(tmp_path):
    ws = _unflagged(aligned_workspace(tmp_path / "ws"))
    ws.close()
    path = tmp_path / "ws"
    code, out, err = cli("verify", path, "--auto-accept")
    assert code == 2 and "nothing is accepted without an audit" in err and "Traceback" not in err
    code, out, err = cli("verify", path, "--max-error", "0.1", "--simulate")
    assert code == 2 and "--max-error and --dry-run apply to --auto-accept only" in err
    code, out, err = cli("audit", path, "--sample", "5", "--simulate")
    assert code == 0, err
    assert "5 of 9 items drawn" in out and "5 of 5 verdicts" in out
    code, out, err = cli("verify", path, "--auto-accept", "--max-error", "0.5", "--dry-run")
    assert code == 0 and out.startswith("(dry run) auto-accepted"), out + err
    assert not [d for d in Workspace.open(path).decisions(1).values() if d.mode == "auto"]
    code, out, err = cli("verify", path, "--auto-accept", "--max-error", "0.5")
    assert code == 0 and "items left to people" in out, out + err
    code, out, err = cli("effort", path, "--json", "--out", tmp_path / "effort.png")
    assert code == 0, err
    e = json.loads(out)
    assert e["schema"] == "every9d.effort/1" and e["human_hours"] == 0.0 and e["simulated_actions"] == 8
    assert e["auto_accepted"] == sum(1 for d in Workspace.open(path).decisions(1).values() if d.mode == "auto")
    assert (tmp_path / "effort.png").stat().st_size > 5000
    code, out, err = cli("status", path)
    assert code == 0 and "human effort: 0 min 00 s over 0 actions" in out, out + err
    assert np.isfinite(e["paper"]["hours"])


def test_the_export_marks_auto_accepted_videos_and_reports_the_bound(tmp_path):
    import pyarrow.parquet as pq

    from every9d.export.from_workspace import export_workspace
    from every9d.export.inputs import ExportOptions

    ws = _unflagged(aligned_workspace(tmp_path / "ws"))
    draw_audit(ws, 5)
    it = ws.current_iteration()
    for v, _ in ws.audit_sample(it):
        assert decide(ws, v, "accept", None, "fay", mode="audit", seconds=1.0) is None
    report = auto_accept(ws, 0.5)
    auto = {v for v, d in ws.decisions(it).items() if d.mode == "auto"}
    assert auto and report.accepted == len(auto)
    out = tmp_path / "out"
    export_workspace(ws, out, ExportOptions(min_videos=100, shard_size=64, max_side=64))
    videos = [json.loads(line) for line in (out / "videos.jsonl").read_text().splitlines()]
    assert {v["video_id"] for v in videos if v["auto_accepted"]} == auto
    assert all(not v["auto_accepted"] for v in videos if v["video_id"] not in auto)
    t = pq.read_table(out / "frames.parquet", columns=["video_id", "auto_accepted"]).to_pydict()
    marked = {v for v, a in zip(t["video_id"], t["auto_accepted"]) if a}
    assert marked == auto
    stats = json.loads((out / "stats.json").read_text())
    assert stats["effort"]["auto_accepted"] == len(auto) and stats["effort"]["auto_bounds"][0]["audited"] == 5
    from every9d.export.stats import stats_from_export, write_report

    data = stats_from_export(out)
    assert data.effort["auto_accepted"] == len(auto)
    write_report(data, tmp_path / "rep")
    text = (tmp_path / "rep" / "report.md").read_text()
    assert "## Human effort" in text and f"Auto-accepted in iteration {it}: {len(auto)} videos" in text


def test_a_correction_after_align_redoes_the_alignments_made_from_the_old_annotation(tmp_path):
    from every9d.geometry.rotations import rotation_about
    from every9d.pipeline.executors import SerialExecutor
    from every9d.pipeline.stages import review_reference, run_align

    ws = aligned_workspace(tmp_path / "ws")
    it = ws.current_iteration()
    ref = verification_queue(ws)[0].reference
    members = sorted(v for v, a in ws.alignments(it).items() if a.reference == ref)
    assert members and all(ws.pose(it, v) is not None for v in members)
    old = {v: ws.pose(it, v).world_from_obj for v in members}
    ann = ws.annotation(ref)
    turn = Similarity(rotation_about(np.array([0.0, 0, 1]), np.radians(90)), np.zeros(3), dst="obj", src="obj")
    corrected = ann.world_from_obj @ turn  # the reviewer turns the frame 90 degrees about TOP
    review_reference(ws, ref, "correct", corrected, ann.extent[[1, 0, 2]], "rita", 12.0)
    assert all(ws.pose(it, v) is None and ws.alignment(it, v) is None for v in members)
    assert all(ws.stage_row("align", v, it).status == "pending" for v in members)
    assert [(e.action, e.who, e.outcome) for e in ws.effort_entries()][-1] == ("review", "rita", "correct")
    run_align(ws, SerialExecutor())
    for v in members:  # redone from the corrected annotation: each pose turned by the same 90 degrees
        new = ws.pose(it, v).world_from_obj
        np.testing.assert_allclose((old[v].inverse() @ new).R, turn.R, atol=1e-6)
    # once a member is verified, a correction would change an accepted pose: refused, and says why
    other = next(c.reference_video for c in ws.clusters(it) if c.reference_video != ref)
    member = next(v for v, a in ws.alignments(it).items() if a.reference == other)
    assert decide(ws, member, "accept", None, "ann", mode="single") is None
    o = ws.annotation(other)
    with pytest.raises(InputError, match="1 videos aligned to its annotation were already verified"):
        review_reference(ws, other, "correct", o.world_from_obj @ turn, o.extent, "rita")
