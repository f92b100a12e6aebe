"""The canonicalization loop on a tiny synthetic world (3 categories x 3 videos, 12 frames, 96 px),
with the rgb feature backend and a handful of RANSAC hypotheses: the mechanics are checked, not the
alignment accuracy (the demo measures that)."""

import json
import math
import os
import re
import shutil

import numpy as np
import pytest
from worlds import quick_world

from every9d.data.sequence import CallableSource, GroundTruth, Sequence
from every9d.errors import InputError
from every9d.geometry import (
    Camera,
    Pose9D,
    Similarity,
    axis_angle_to_matrix,
    geodesic_angle,
    random_rotations,
    world_frame,
)
from every9d.pipeline.artifacts import FramePoses
from every9d.pipeline.config import PipelineConfig
from every9d.pipeline.executors import ProcessExecutor, SerialExecutor, make_executor
from every9d.pipeline.simulation import recon_from_data, rotation_errors_deg, simulated_annotation

TINY_CONFIG = {
    "reconstruction": {"sample_frames": 8, "max_points": 2000},
    "surface": {"target_vertices": 120},
    "features": {"backend": "rgb", "embedding_frames": 4, "max_views": 4, "zbuffer_size": 48, "image_size": 32},
    "alignment": {"n_hypotheses": 24, "refine_steps": 2, "max_views": 2, "pca_dim": 8, "rescore_top": 4, "top_k": 1},
}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from every9d.data.synthetic import CATEGORIES

    root = tmp_path_factory.mktemp("world")
    ids = quick_world(root, CATEGORIES[:3], 3, 12, 96, n_bad=1)
    return root, ids


@pytest.fixture(scope="module")
def loop(world, tmp_path_factory):
    """A workspace after one full simulated iteration."""
    from every9d.pipeline.simulation import simulate_annotations, simulate_verification
    from every9d.pipeline.stages import init_workspace, run_align, run_cluster, run_reconstruct

    root, ids = world
    ws, added, failures = init_workspace(tmp_path_factory.mktemp("ws") / "ws", root, "synth", TINY_CONFIG)
    assert added == len(ids) and not failures
    reports = {"reconstruct": run_reconstruct(ws, SerialExecutor())}
    reports["cluster"] = run_cluster(ws, budget=3)
    reports["annotate"] = simulate_annotations(ws)
    reports["align"] = run_align(ws, SerialExecutor())
    # counted now: later tests' workspaces share these artifacts and add pairs of their own
    reports["pair_files"] = len(list(ws.artifact_root.rglob("pair-*.json")))
    reports["verify"] = simulate_verification(ws)
    return ws, reports


def annotated_copy(loop, world, path, config=None):
    """A new workspace on the same world that shares the loop's artifacts (reconstruct loads them),
    clustered into 3 and annotated by the simulation: ready to align."""
    from every9d.pipeline.simulation import simulate_annotations
    from every9d.pipeline.stages import init_workspace, run_cluster, run_reconstruct

    done_ws, _ = loop
    ws, _, _ = init_workspace(path, world[0], "synth", config or TINY_CONFIG, artifacts=done_ws.path / "videos")
    run_reconstruct(ws, SerialExecutor())  # shared artifacts: loaded, not recomputed
    run_cluster(ws, budget=3)
    simulate_annotations(ws)
    return ws


# ---------------------------------------------------------------------------------------------
# units that need no world


def test_process_pool_outcomes_failures_and_a_dying_worker():
    ex = ProcessExecutor(2)
    try:
        outs = list(ex.run(math.sqrt, [4.0, -1.0, 9.0]))
        by = {o.task: o for o in outs}
        assert by[4.0].ok and by[4.0].value == 2.0 and by[9.0].value == 3.0
        assert not by[-1.0].ok and "math domain error" in by[-1.0].error
        # a task that kills its worker process fails; the pool is replaced and later tasks run
        outs = list(ex.run(os._exit, [3]))
        assert not outs[0].ok and "worker process died" in outs[0].error
        assert [o.value for o in ex.run(math.sqrt, [16.0])] == [4.0]
    finally:
        ex.close()
    assert isinstance(make_executor("local", 1), SerialExecutor)
    with pytest.raises(InputError, match="--executor"):
        make_executor("slurm")


def test_build_config_nested_and_errors():
    configs = PipelineConfig.from_dict(
        {"reconstruction": {"sample_frames": 8, "colmap": {}}, "alignment": {"n_hypotheses": 16}}
    )
    assert configs.reconstruction.sample_frames == 8 and configs.alignment.n_hypotheses == 16
    with pytest.raises(InputError, match="unknown AlignConfig field"):
        PipelineConfig.from_dict({"alignment": {"n_hypothesis": 3}})
    with pytest.raises(InputError, match="unknown section"):
        PipelineConfig.from_dict({"aligment": {}})


def _cameras(n=6, seed=0):
    rng = np.random.default_rng(seed)
    K = np.array([[100.0, 0, 48], [0, 100.0, 48], [0, 0, 1]])
    cams = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        eye = np.array([2 * np.cos(a), 2 * np.sin(a), 0.5 + 0.2 * rng.normal()])
        cams.append(Camera.look_at(eye, [0, 0, 0], [0, 0, 1], K, 96, 96))
    return cams


def _sequence(cams, gt=None, category="mug"):
    images = CallableSource(len(cams), lambda i: np.zeros((96, 96, 3), np.uint8))
    return Sequence("v", category, np.arange(10, 10 + len(cams)), images, cameras=cams, gt=gt)


def test_simulated_annotation_in_a_rescaled_reconstruction_world():
    cams = _cameras()
    gt = GroundTruth(
        Similarity(random_rotations(1, 3)[0], [0.1, -0.2, 0.05], 1.0, dst="world", src="obj"), np.array([0.3, 0.2, 0.5])
    )
    seq = _sequence(cams, gt)
    A, s, t = random_rotations(1, 4)[0], 2.5, np.array([1.0, -3.0, 0.5])
    recon_cams = []
    for c in cams:  # the same physical cameras in X_r = s A X_d + t
        R_r = c.R @ A.T
        recon_cams.append(Camera.from_Rt(c.K, R_r, s * c.t - R_r @ t, 96, 96, world=world_frame("v")))
    T = recon_from_data(seq, seq.frame_numbers, recon_cams)
    np.testing.assert_allclose(T.R, A, atol=1e-9)
    np.testing.assert_allclose([T.scale], [s], rtol=1e-9)
    np.testing.assert_allclose(T.t, t, atol=1e-9)
    assert T.name == "world:v_from_dataset:v"

    W, extent = simulated_annotation(seq, seq.frame_numbers, recon_cams)
    assert W.name == "world:v_from_obj"
    np.testing.assert_allclose(extent, s * gt.extent)
    for c_d, c_r in zip(cams, recon_cams):
        pose_gt = gt.pose_in(c_d)
        pose_r = Pose9D.from_transforms(c_r.cam_from_world, W, extent)
        np.testing.assert_allclose(pose_r.R, pose_gt.R, atol=1e-9)
        np.testing.assert_allclose(pose_r.t, s * pose_gt.t, atol=1e-9)


def test_per_frame_truth_without_cameras_gives_the_same_annotation_and_errors_as_the_data_cameras():
    """A phone clip has no cameras; its truth is each frame's cam_from_obj. The simulation must give the
    annotation (rotation, translation, scaled extent) and the verifier's errors the data's cameras give."""
    from every9d.pipeline.simulation import gt_rotations, truth_cameras

    cams = _cameras()
    gt = GroundTruth(
        Similarity(random_rotations(1, 3)[0], [0.1, -0.2, 0.05], 1.0, dst="world", src="obj"), np.array([0.3, 0.2, 0.5])
    )
    with_cams = _sequence(cams, gt)
    by_frame = {
        int(f): Similarity(gt.pose_in(c).R, gt.pose_in(c).t, 1.0, dst="cam", src="world")
        for f, c in zip(with_cams.frame_numbers, cams)
    }
    identity = Similarity(np.eye(3), np.zeros(3), 1.0, dst="world", src="obj")
    phone = _sequence(cams, GroundTruth(identity, gt.extent, cameras_by_frame=by_frame))
    phone.cameras = None
    A, s, t = random_rotations(1, 4)[0], 0.37, np.array([1.0, -3.0, 0.5])  # an SfM gauge
    recon_cams = [Camera.from_Rt(c.K, c.R @ A.T, s * c.t - c.R @ A.T @ t, 96, 96, world=world_frame("v")) for c in cams]
    frames = with_cams.frame_numbers[::2]
    W0, e0 = simulated_annotation(with_cams, frames, recon_cams[::2])
    W1, e1 = simulated_annotation(phone, frames, recon_cams[::2])
    assert W1.name == W0.name
    np.testing.assert_allclose(W1.R, W0.R, atol=1e-9)
    np.testing.assert_allclose(W1.t, W0.t, atol=1e-9)
    np.testing.assert_allclose(e1, e0, rtol=1e-9)
    np.testing.assert_allclose(e1, s * gt.extent, rtol=1e-9)  # the gauge's scale, recovered from the centres
    np.testing.assert_allclose(gt_rotations(phone, frames), gt_rotations(with_cams, frames), atol=1e-12)
    with pytest.raises(InputError, match="the ground truth has no frame 99"):
        truth_cameras(phone, [10, 99])


def test_rotation_errors_are_symmetry_aware():
    cams = _cameras()
    R = random_rotations(1, 5)[0]
    gt = GroundTruth(Similarity(R, [0, 0, 0], 1.0), np.ones(3))
    turn = axis_angle_to_matrix(np.array([0, 0, np.pi / 2]))  # 90 deg about TOP
    for category, want in (("bottle", 0.0), ("chair", 90.0)):  # bottle: symmetric about TOP; chair: none
        seq = _sequence(cams, gt, category)
        n = len(cams)
        poses = FramePoses(
            "v", seq.frame_numbers, np.stack([c.R @ R @ turn for c in cams]), np.zeros((n, 3)), np.ones(3)
        )
        np.testing.assert_allclose(rotation_errors_deg(seq, poses), want, atol=1e-6)


def test_annotation_and_decision_files_are_validated_with_file_and_line(tmp_path):
    from every9d.pipeline.imports import parse_annotation, parse_decision, read_jsonl

    f = tmp_path / "a.jsonl"
    f.write_text(
        '{"video_id": "x", "R": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0,0], "extent": [1,1,1]}\n\n{"video_id": "y"\n'
    )
    with pytest.raises(InputError, match=r"a.jsonl:3: not valid JSON"):
        read_jsonl(f)
    with pytest.raises(InputError, match=r"f:4: decision must be one of accept, skip, filter"):
        parse_decision({"video_id": "x", "decision": "maybe"}, "f:4")
    with pytest.raises(InputError, match=r"f:7: missing key 't'"):
        parse_annotation({"video_id": "x", "R": np.eye(3).tolist(), "extent": [1, 1, 1]}, "f:7")
    with pytest.raises(InputError, match=r"f:2: R: not a rotation"):
        parse_annotation({"video_id": "x", "R": (2 * np.eye(3)).tolist(), "t": [0, 0, 0], "extent": [1, 1, 1]}, "f:2")
    with pytest.raises(InputError, match=r"f:2: extent must be positive"):
        parse_annotation({"video_id": "x", "R": np.eye(3).tolist(), "t": [0, 0, 0], "extent": [1, 0, 1]}, "f:2")
    line = parse_annotation({"video_id": "x", "R": np.eye(3).tolist(), "t": [1, 2, 3], "extent": [1, 2, 3]}, "f:1")
    assert line.video_id == "x" and line.world_from_obj.t.tolist() == [1, 2, 3] and line.extent.tolist() == [1, 2, 3]
    assert line.world_from_obj.name == "world:x_from_obj"


# ---------------------------------------------------------------------------------------------
# the loop


def _bad(world):
    from every9d.data.loaders import load_sequence

    root, ids = world
    return {v for v in ids if load_sequence(root, "synth", v).meta.get("bad")}


def test_reconstruct_is_done_once(loop):
    from every9d.pipeline.stages import run_reconstruct

    ws, reports = loop
    assert reports["reconstruct"].done == 9 and reports["reconstruct"].failed == 0
    for v in ws.videos():
        art = ws.artifacts("reconstruct", v.video_id)
        for name in ("recon", "surface", "embedding"):
            assert (ws.video_dir(v.video_id) / art[name]).is_file()
    again = run_reconstruct(ws, SerialExecutor())
    assert (again.done, again.already) == (0, 9)


def _surface(ws, vid):
    from every9d.features.featured_surface import FeaturedSurface
    from every9d.pipeline.artifacts import VideoArtifacts

    art = VideoArtifacts.from_dict(ws.stage_rows("reconstruct")[vid].artifacts, vid)
    return FeaturedSurface.load(ws.video_dir(vid) / art.surface)


def test_clusters_and_references_chosen_by_alignment(loop):
    """Each cluster's reference is, of its most central members (brute-force mean cosine of the
    centred embeddings), the one the others align to most confidently, recomputed here with align()."""
    from every9d.alignment import align
    from every9d.clustering import center_embeddings
    from every9d.pipeline.stages import load_embeddings

    ws, reports = loop
    pc = PipelineConfig.from_dict(ws.config)
    assign = ws.assignments(1)
    assert len(assign) == 9 and len(ws.clusters(1)) == 3
    vids = sorted(assign)
    E = center_embeddings(load_embeddings(ws, vids)).astype(np.float64)
    E /= np.linalg.norm(E, axis=1, keepdims=True)
    for c in ws.clusters(1):
        mem = [v for v in vids if assign[v] == c.cluster]
        idx = [vids.index(v) for v in mem]
        centrality = {v: float(np.mean(E[idx] @ E[vids.index(v)])) for v in mem}
        ranked = sorted(mem, key=lambda v: (-centrality[v], v))
        cands = ranked[: pc.references.candidates]
        scores = []
        for r in cands:
            others = [m for m in ranked if m != r][: pc.references.sample]
            a = [align(_surface(ws, m), _surface(ws, r), pc.alignment) for m in others]
            scores.append(np.mean([x.confidence if x.ok else 0.0 for x in a]))
        want = cands[int(np.argmax(scores))]
        assert c.reference_video == want, (c.cluster, cands, scores)
    assert sum(c.size for c in ws.clusters(1)) == 9
    # (which member counts as the medoid of a two-member cluster is a tie: not asserted)
    assert any(
        re.fullmatch(r"references chosen by alignment in 3 clusters: [0-3] differ from the medoid", n)
        for n in reports["cluster"].notes
    )


def test_whitened_clustering_is_kmeans_and_medoids_of_the_whitened_centred_embeddings(loop, world, tmp_path):
    """With kmeans.whiten "first" the cluster stage clusters the first iteration, and picks its
    medoids, on the centred embeddings whitened on ceil(whiten_dims * k) directions (recomputed here
    step by step); the second iteration clusters the centred ones."""
    import dataclasses

    from every9d.clustering import center_embeddings, medoids, spherical_kmeans, whiten_embeddings
    from every9d.pipeline.stages import load_embeddings

    cfg = {**TINY_CONFIG, "references": {"candidates": 1}, "kmeans": {"whiten": "first"}}
    ws = annotated_copy(loop, world, tmp_path / "whitened", cfg)
    kc = PipelineConfig.from_dict(ws.config).kmeans
    assert (kc.whiten, kc.whiten_dims) == ("first", 1.25)
    assign = ws.assignments(1)
    vids = sorted(assign)
    E = whiten_embeddings(center_embeddings(load_embeddings(ws, vids)), 4, kc.whiten_shrink)  # ceil(1.25 * 3)
    labels = spherical_kmeans(E, 3, dataclasses.replace(kc, seed=kc.seed + ws.iteration_info(1).seed)).labels
    assert [assign[v] for v in vids] == [int(x) for x in labels]
    want = {c: vids[i] for c, i in medoids(E, labels).items()}
    assert {c.cluster: c.reference_video for c in ws.clusters(1)} == want
    # the check can fail: on this world the centred embeddings' medoids are other videos
    assert medoids(center_embeddings(load_embeddings(ws, vids)), labels) != medoids(E, labels)
    # iteration 2 (the skipped videos) clusters the centred embeddings
    from every9d.pipeline.iterate import next_iteration
    from every9d.pipeline.stages import iteration_pool, run_align, run_cluster

    run_align(ws, SerialExecutor())
    for v in sorted(ws.alignments(1)):
        ws.write_decision(1, v, "skip", None, "test", mode="unknown")
    assert next_iteration(ws, force=True)[0] == 2
    run_cluster(ws, k=2)
    pool = iteration_pool(ws, 2)
    C = center_embeddings(load_embeddings(ws, pool))
    want2 = spherical_kmeans(C, 2, dataclasses.replace(kc, seed=kc.seed + ws.iteration_info(2).seed)).labels
    got = ws.assignments(2)
    assert [got[v] for v in pool] == [int(x) for x in want2]
    assert sorted(ws.references(2)) == sorted(pool[i] for i in medoids(C, want2).values())


def test_one_candidate_is_the_medoid_and_a_failed_choice_keeps_it(loop, world, tmp_path):
    from every9d.clustering import center_embeddings, medoids
    from every9d.pipeline.stages import load_embeddings, run_cluster

    cfg = {**TINY_CONFIG, "references": {"candidates": 1}}
    ws = annotated_copy(loop, world, tmp_path / "one", cfg)
    assign = ws.assignments(1)
    vids = sorted(assign)
    labels = np.array([assign[v] for v in vids])
    want = {c: vids[i] for c, i in medoids(center_embeddings(load_embeddings(ws, vids)), labels).items()}
    assert {c.cluster: c.reference_video for c in ws.clusters(1)} == want
    assert ws.iteration_info(1).reference_method == "medoid"
    assert loop[0].iteration_info(1).reference_method == "medoid+alignment"
    # a medoid whose surface cannot be read: its cluster keeps it (and says so), the others are chosen
    from every9d.pipeline.stages import init_workspace, run_reconstruct

    done, _ = loop
    shutil.copytree(done.path / "videos", tmp_path / "videos")
    for f in (tmp_path / "videos").glob("*/refchoice-*.json"):
        f.unlink()  # the loop's reference choices: cached, they would be loaded without aligning
    ws2, _, _ = init_workspace(tmp_path / "broken", world[0], "synth", TINY_CONFIG, artifacts=tmp_path / "videos")
    run_reconstruct(ws2, SerialExecutor())
    victim = sorted(want.values())[0]
    (ws2.video_dir(victim) / ws2.artifacts("reconstruct", victim)["surface"]).write_bytes(b"not an npz")
    report = run_cluster(ws2, budget=3)
    broken = [n for n in report.notes if "reference choice of the cluster of" in n]
    assert len(broken) == 1 and victim in broken[0] and "its medoid kept" in broken[0], report.notes
    assert "references chosen by alignment in 3 clusters" in " ".join(report.notes) and "(1 failed)" in " ".join(
        report.notes
    )
    assert victim in {c.reference_video for c in ws2.clusters(1)}


def test_stage_reports_count_the_pairs_they_read_and_computed(loop):
    _, reports = loop
    cluster, align = reports["cluster"], reports["align"]
    # a fresh workspace: the reference choice reads nothing; the align stage and its cycle checks read
    # back the reference choice's pairs (each chosen candidate's sample) and compute the rest
    assert cluster.pairs_read == 0 and cluster.pairs_computed > 0
    assert align.pairs_read > 0
    # each pair computed once, in one stage or the other, and written once
    assert cluster.pairs_computed + align.pairs_computed == reports["pair_files"]
    line = f"pair alignments: {align.pairs_computed} computed, {align.pairs_read} read from the files of earlier steps"
    assert line in align.summary()
    assert "pair alignments" not in reports["reconstruct"].summary()


def test_references_get_their_exact_ground_truth_and_are_accepted(loop, world):
    from every9d.data.loaders import load_sequence
    from every9d.pipeline.poses import video_frame_poses

    ws, _ = loop
    bad = _bad(world)
    decisions = ws.decisions(1)
    for ref in ws.references(1):
        if ref in bad:
            assert decisions[ref].decision == "filter" and ws.annotation(ref) is None
            continue
        d = decisions[ref]
        assert (d.decision, d.reason, d.who) == ("accept", "reference (annotated)", "simulation")
        assert ws.pose(1, ref).kind == "reference" and ws.alignment(1, ref) is None
        seq = load_sequence(world[0], "synth", ref)
        fp = video_frame_poses(ws, ref, 1)
        assert len(fp) >= 2
        for f, R, t in zip(fp.frame_numbers, fp.R, fp.t):
            gt = seq.gt_pose(int(np.flatnonzero(seq.frame_numbers == f)[0]))
            np.testing.assert_allclose(R, gt.R, atol=1e-6)
            np.testing.assert_allclose(t, gt.t, atol=1e-6)
        np.testing.assert_allclose(fp.extent, seq.gt.extent, rtol=1e-6)


def test_simulated_verifier_follows_its_rules(loop, world):
    from every9d.data.loaders import load_sequence
    from every9d.orientation.symmetry import group_for
    from every9d.pipeline.poses import video_frame_poses

    ws, reports = loop
    bad = _bad(world)
    decisions = ws.decisions(1)
    assert set(decisions) == set(ws.assignments(1))  # everything decided
    refs = ws.references(1)
    for vid, d in decisions.items():
        decision, reason, who = d.decision, d.reason, d.who
        assert who in ("simulation", "pipeline")
        if vid in bad:
            assert decision == "filter"
            continue
        if vid in refs:
            continue
        pose = ws.pose(1, vid)
        if pose is None:
            assert decision == "skip"
            continue
        assert pose.kind == "aligned" and ws.alignment(1, vid).ok
        seq = load_sequence(world[0], "synth", vid)
        fp = video_frame_poses(ws, vid, 1)
        pos = [int(np.flatnonzero(seq.frame_numbers == f)[0]) for f in fp.frame_numbers]
        R_gt = np.stack([seq.gt_pose(p).R for p in pos])
        err = np.degrees(np.median(group_for(seq.category).error(R_gt, fp.R)))
        assert decision == ("accept" if err <= 30 else "skip"), (vid, err, decision, reason)
        assert f"{err:.1f}" in reason


def test_export_matches_accepted_poses_and_evaluates(loop, world, tmp_path):
    """`every9d export WS` (the dataset product) from a real workspace: every frame of every accepted
    video, the evaluator's files, the split, the shards; the poses are those the pipeline recorded."""
    from every9d.evaluation import evaluate, load_records
    from every9d.export.from_workspace import export_workspace
    from every9d.export.inputs import ExportOptions
    from every9d.export.loader import ShardDataset
    from every9d.pipeline.poses import video_frame_poses
    from every9d.pipeline.simulation import gt_records

    ws, _ = loop
    out = tmp_path / "out"
    rep = export_workspace(
        ws, out, ExportOptions(min_videos=2, test_videos=1, test_frames=3, shard_size=8, progress=False)
    )
    accepted = sorted(v for v, d in ws.decisions(1).items() if d.decision == "accept")
    assert rep.n_videos == len(accepted) >= 2 and not rep.failures
    recs = [json.loads(l) for l in (out / "poses.jsonl").read_text().splitlines()]
    # the dataset's own cameras: every frame of the video is posed, not only the reconstruction's 8
    assert len(recs) == rep.n_frames == 12 * len(accepted)
    by_id = {r["image_id"]: r for r in recs}
    for vid in accepted:  # the exported frames that the pipeline also posed carry exactly its poses
        fp = video_frame_poses(ws, vid, 1)
        for f, R, t in zip(fp.frame_numbers, fp.R, fp.t):
            np.testing.assert_allclose(by_id[f"{vid}/{int(f)}"]["R"], R, atol=1e-9)
            np.testing.assert_allclose(by_id[f"{vid}/{int(f)}"]["t"], t, atol=1e-9)
    videos = [json.loads(l) for l in (out / "videos.jsonl").read_text().splitlines()]
    assert sorted(v["video_id"] for v in videos) == accepted
    for v in videos:  # a reference is its own reference; an aligned video names its cluster's
        assert v["reference"] == ws.reference_of(1, v["video_id"])
    frames = {
        vid: [int(r["image_id"].rsplit("/", 1)[1]) for r in recs if r["image_id"].startswith(vid + "/")]
        for vid in accepted
    }
    report = evaluate(gt_records(ws, accepted, frames), load_records(out / "poses.jsonl"))
    # the simulated verifier only accepts poses within 30 deg (rigidly propagated: every frame alike)
    assert report.overall["acc30_sym"] == 1.0 and report.overall["n_missing"] == 0
    split = json.loads((out / "split.json").read_text())
    assert sorted(split["train"] + split["test"]) == accepted and not set(split["train"]) & set(split["test"])
    n_test = sum(1 for _ in ShardDataset(out, "test", shuffle=False))
    assert n_test == rep.n_test_samples == 3 * len(split["test"]) > 0
    assert len((out / "gt" / "test.jsonl").read_text().splitlines()) == n_test


def test_import_files_report_and_skip_or_fail_with_file_line(loop, tmp_path):
    from every9d.pipeline.stages import import_annotations, import_decisions

    ws, _ = loop
    f = tmp_path / "d.jsonl"
    f.write_text(json.dumps({"video_id": "nope", "decision": "accept"}) + "\n")
    n, notes = import_decisions(ws, f)
    assert n == 0 and "d.jsonl:1" in notes[0] and "not part of the current iteration" in notes[0]
    f.write_text(json.dumps({"video_id": "x", "decision": "maybe"}) + "\n")
    with pytest.raises(InputError, match=r"d.jsonl:1: decision must be one of"):
        import_decisions(ws, f)
    a = tmp_path / "a.jsonl"
    ref = sorted(r for r in ws.references(1) if ws.annotation(r) is not None)[0]
    a.write_text(json.dumps({"video_id": ref, "R": np.eye(3).tolist(), "t": [0, 0, 0], "extent": [1, 1, 1]}) + "\n")
    n, notes = import_annotations(ws, a)
    assert n == 0 and "already annotated" in notes[0]
    np.testing.assert_allclose(ws.annotation(ref).extent, ws.pose(1, ref).extent)  # unchanged


def test_iterate_reclusters_only_the_skipped_with_new_references(loop, world, tmp_path):
    from every9d.pipeline.iterate import next_iteration
    from every9d.pipeline.stages import decide, import_decisions, pending_references, run_cluster
    from every9d.pipeline.status import status_plot, status_table, verification_table

    ws, _ = loop
    d1 = ws.decisions(1)
    skipped = sorted(v for v, d in d1.items() if d.decision == "skip")
    assert skipped, "the tiny config is expected to leave some videos skipped"
    new, notes = next_iteration(ws)
    assert new == 2 and ws.iteration_info(1).status == "closed"
    run_cluster(ws, budget=2)
    assert sorted(ws.assignments(2)) == skipped
    assert ws.references(2).isdisjoint(ws.references(1))
    assert {r.video_id for r in pending_references(ws)} == ws.references(2)
    # no alignment yet in iteration 2: a decision is reported and skipped, not fatal
    assert "no alignment yet" in decide(ws, skipped[0], "accept", None, "me", mode="single")
    f = tmp_path / "d.jsonl"
    f.write_text(json.dumps({"video_id": skipped[0], "decision": "filter"}) + "\n")
    assert import_decisions(ws, f)[0] == 0
    with pytest.raises(InputError, match="no decision yet"):
        next_iteration(ws)
    table = status_table(ws)
    assert "iteration" in table and "refs todo" in table
    vt = verification_table(ws).splitlines()
    assert vt[2].startswith("1st") and vt[3].startswith("2nd") and vt[-1].startswith("Total")
    acc = sum(1 for d in d1.values() if d.decision == "accept")
    assert f"{100 * acc / 9:.1f}%" in vt[2]
    png = status_plot(ws)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_one_broken_video_fails_alone(world, tmp_path):
    from every9d.pipeline.stages import init_workspace, run_reconstruct

    root, ids = world
    copy = tmp_path / "world"
    shutil.copytree(root, copy)
    broken = ids[4]
    images = sorted((copy / broken / "images").iterdir())
    for p in images[1:-1]:
        p.write_bytes(b"not an image")
    ws, _, _ = init_workspace(tmp_path / "ws", copy, "synth", TINY_CONFIG)
    rep = run_reconstruct(ws, SerialExecutor(), video_ids=[ids[0], broken])
    assert (rep.done, rep.failed) == (1, 1)
    row = ws.stage_rows("reconstruct")[broken]
    assert row.status == "failed" and row.error
    assert ws.stage_rows("reconstruct")[ids[0]].status == "done"


def test_cli_commands(loop, tmp_path):
    from typer.testing import CliRunner

    from every9d.cli.app import app

    ws, _ = loop
    r = CliRunner().invoke(app, ["references", str(ws.path), "--json"])
    assert r.exit_code == 0
    refs = json.loads(r.stdout)
    assert all(set(x) == {"video_id", "cluster", "category"} for x in refs)
    r = CliRunner().invoke(app, ["status", str(ws.path), "--plot", str(tmp_path / "s.png")])
    assert r.exit_code == 0 and "verification statistics" in r.stdout and (tmp_path / "s.png").exists()
    for cmd in (
        "init",
        "reconstruct",
        "cluster",
        "annotate",
        "align",
        "queue",
        "verify",
        "iterate",
        "status",
        "references",
        "export",
        "demo",
    ):
        assert CliRunner().invoke(app, [cmd, "--help"]).exit_code == 0, cmd


def test_pool_workers_exit_when_the_driver_is_killed(tmp_path):
    import subprocess
    import sys
    import time

    script = tmp_path / "driver.py"
    script.write_text(
        "import os, time\n"
        "from every9d.pipeline.executors import ProcessExecutor\n"
        "ex = ProcessExecutor(2)\n"
        "out = ex.run(time.sleep, [30, 30])\n"
        "import threading\n"
        "def report():\n"
        "    time.sleep(4)\n"
        "    print(' '.join(str(p) for p in ex._pool._processes), flush=True)\n"
        "    os.kill(os.getpid(), 9)\n"
        "threading.Thread(target=report).start()\n"
        "list(out)\n"
    )
    t = time.time()
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert r.returncode == -9 and time.time() - t < 30  # the orphans released the pipes
    pids = [int(p) for p in r.stdout.split()]
    assert len(pids) == 2
    time.sleep(1.5)
    for pid in pids:  # gone, or a zombie waiting for whoever adopted it to reap it
        try:
            state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
        except FileNotFoundError:
            continue
        assert state in ("Z", "X"), f"worker {pid} still running (state {state})"


def test_verification_queue_is_ordered_by_confidence(loop, world, tmp_path):
    """Before verification, the queue holds every aligned non-reference video, most confident
    first (the cycle checks' flagged ones after the others), failed alignments last; `every9d queue
    --json` prints the same."""
    from typer.testing import CliRunner

    from every9d.cli.app import app
    from every9d.pipeline.stages import run_align, verification_queue

    ws = annotated_copy(loop, world, tmp_path / "ws")
    run_align(ws, SerialExecutor())
    queue = verification_queue(ws)
    refs = set(ws.references(1))
    assert {r.video_id for r in queue} == set(ws.assignments(1)) - refs - set(ws.decisions(1))
    assert len(queue) >= 4
    ok = [r for r in queue if r.ok]
    assert queue[: len(ok)] == ok  # failed ones last
    flagged = [bool(r.flagged) for r in ok]
    assert flagged == sorted(flagged)  # unflagged first
    for part in (True, False):
        conf = [r.confidence for r in ok if bool(r.flagged) == part]
        assert conf == sorted(conf, reverse=True)
    assert len({r.confidence for r in ok}) > 1
    for r in ok:
        assert r.confidence == pytest.approx(ws.alignment(1, r.video_id).confidence)
        assert r.reference == ws.reference_of(1, r.video_id)
    out = CliRunner().invoke(app, ["queue", str(ws.path), "--json"])
    assert out.exit_code == 0 and [r["video_id"] for r in json.loads(out.stdout)] == [r.video_id for r in queue]


def test_stats_of_a_workspace_agree_with_those_of_its_export(loop, tmp_path):
    from typer.testing import CliRunner

    from every9d.cli.app import app
    from every9d.export.from_workspace import export_workspace, stats_from_workspace
    from every9d.export.inputs import ExportOptions
    from every9d.export.stats import stats_from_export

    ws, _ = loop
    export_workspace(ws, tmp_path / "out", ExportOptions(min_videos=2, test_videos=1, test_frames=2, progress=False))
    a, b = stats_from_workspace(ws), stats_from_export(tmp_path / "out")
    assert {c: v["videos"] for c, v in a.categories.items()} == {c: v["videos"] for c, v in b.categories.items()}
    assert a.verification == b.verification and a.references == b.references
    accepted = [v for v, d in ws.final_decisions().items() if d.decision == "accept"]
    assert a.views.total == sum(ws.pose(1, v).n_frames for v in accepted)  # the reconstructed frames
    r = CliRunner().invoke(app, ["stats", str(ws.path), "--out", str(tmp_path / "fig")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "fig" / "report.md").is_file() and (tmp_path / "fig" / "viewpoints.png").read_bytes()[
        :4
    ] == b"\x89PNG"


def test_the_pipeline_featurizes_through_featurize_video(world, tmp_path):
    """FeatureConfig.embedding_source reaches the pipeline: "projection" embeddings are the projection
    pass's pooled global descriptors (one network pass), not the frames' own pass."""
    from every9d.data.loaders import load_sequence
    from every9d.features import featurize_video
    from every9d.features.embedding import load_embedding
    from every9d.pipeline.stages import init_workspace, run_reconstruct
    from every9d.reconstruction.types import ObjectReconstruction

    root, ids = world
    embs = {}
    for source in ("frames", "projection"):
        cfg = json.loads(json.dumps(TINY_CONFIG))
        cfg["features"]["embedding_source"] = source
        ws, _, _ = init_workspace(tmp_path / source, root, "synth", cfg)
        run_reconstruct(ws, SerialExecutor(), video_ids=[ids[0]])
        art = ws.artifacts("reconstruct", ids[0])
        embs[source] = load_embedding(ws.video_dir(ids[0]) / art["embedding"])
        recon = ObjectReconstruction.load(ws.video_dir(ids[0]) / art["recon"])
        conf = PipelineConfig.from_dict(cfg)
        direct = featurize_video(load_sequence(root, "synth", ids[0]), recon, conf.features, surface=conf.surface)
        np.testing.assert_allclose(embs[source], direct.embedding, atol=1e-6)
    assert float(embs["frames"] @ embs["projection"]) < 0.9999  # really a different embedding


class _NoTasks:
    """An executor that must not be given any task (everything is a cache hit)."""

    def run(self, fn, tasks):
        tasks = list(tasks)
        assert not tasks, f"{len(tasks)} tasks ran although their results were cached"
        return iter(())


def test_align_records_cached_alignments_without_running_a_task(loop, world, tmp_path):
    """A workspace sharing the artifacts of one that aligned the same pairs records every alignment from
    the cache (no task is run, not even shipped to a worker) in batched transactions, equal to the first."""
    from every9d.pipeline import driver
    from every9d.pipeline.stages import run_align

    done_ws, _ = loop
    ws = annotated_copy(loop, world, tmp_path / "ws")
    old = driver.CACHED_BATCH
    driver.CACHED_BATCH = 2  # several transactions even for this small world
    try:
        rep = run_align(ws, _NoTasks())
    finally:
        driver.CACHED_BATCH = old
    assert rep.done == len(done_ws.alignments(1)) > 2 and rep.failed == 0
    assert ws.dump()["alignments"] == done_ws.dump()["alignments"]
    assert ws.dump()["poses"] == done_ws.dump()["poses"]
    assert run_align(ws, _NoTasks()).already == rep.done  # a rerun finds everything done


def _turned_about_up(ref_from_src: Similarity) -> Similarity:
    """An alignment turned 180 degrees about the reference world's vertical (as if the aligner had flipped it)."""
    d = ref_from_src.dst
    turn = Similarity(axis_angle_to_matrix(np.array([0.0, 0.0, math.pi])), np.zeros(3), 1.0, dst=d, src=d)
    return turn @ ref_from_src


def test_cycle_checks_flag_a_wrong_alignment_and_order_the_queue(loop, world, tmp_path):
    """After the align stage every cluster with two or more aligned members has its cycle checks recorded;
    an alignment turned 180 degrees (written as if the aligner had returned it) is flagged on the next run,
    and the queue puts it after the unflagged ones (a likely skip) with `every9d queue` saying why."""
    from typer.testing import CliRunner

    from every9d.cli.app import app
    from every9d.pipeline.stages import run_align, verification_queue
    from every9d.pipeline.workspace.stored import AlignmentRecord

    ws = annotated_copy(loop, world, tmp_path / "ws")
    rep = run_align(ws, SerialExecutor())
    checked = ws.cycle_checked(1)
    by_ref: dict = {}
    for a in ws.alignments(1).values():
        if a.ok:
            by_ref.setdefault(a.reference, []).append(a.video_id)
    expect = {v for vids in by_ref.values() if len(vids) >= 2 for v in vids}
    assert expect and set(checked) == expect, (checked, by_ref)
    assert any("cycle checks of" in n for n in rep.notes)
    # the most confident member of a checked cluster, turned 180 degrees about its vertical: its cycles break
    members = max((vids for vids in by_ref.values() if len(vids) >= 2), key=len)
    victim = max(members, key=lambda v: ws.alignment(1, v).confidence)
    a = ws.alignment(1, victim)
    with ws.transaction():
        ws.write_alignment(
            AlignmentRecord(victim, 1, a.reference, True, None, _turned_about_up(a.ref_from_src), a.scores, 0.99)
        )
    assert victim not in ws.cycle_checked(1)  # a new alignment is unchecked
    run_align(ws, SerialExecutor())
    assert ws.cycle_checked(1)[victim] is True
    queue = verification_queue(ws)
    order = [r.video_id for r in queue]
    ok = [r for r in queue if r.ok]
    flags = [bool(r.flagged) for r in ok]
    assert flags == sorted(flags)  # unflagged first, flagged after them, failed last
    assert order.index(victim) >= sum(1 for f in flags if not f)  # 0.99 confident, yet not first
    out = CliRunner().invoke(app, ["queue", str(ws.path)])
    line = next(ln for ln in out.stdout.splitlines() if victim in ln)
    assert "likely skip" in line


@pytest.mark.parametrize("vote", [True, False])
def test_cycle_vote_replaces_an_alignment_its_cycles_outweigh_and_propagates_it(loop, world, tmp_path, vote):
    """A member turned 180 degrees with a confidence of 0.01 (written as if the aligner had returned it):
    on the next run its cycles through the other members outweigh it, so its alignment becomes the placement
    the winning cycle proposes (recorded with the partner and its own placement) and its pose is the
    reference's annotation propagated with it, as the align stage propagates. With the vote off it keeps
    the turned one and is flagged."""
    from every9d.alignment.propagate import propagate
    from every9d.features.featured_surface import FeaturedSurface
    from every9d.pipeline.stages import run_align
    from every9d.pipeline.workspace.stored import AlignmentRecord

    cfg = {**TINY_CONFIG, "consistency": {"vote": vote}}
    ws = annotated_copy(loop, world, tmp_path / "ws", cfg)
    run_align(ws, SerialExecutor())
    by_ref: dict = {}
    for a in ws.alignments(1).values():
        if a.ok and "cycle_vote" not in a.scores:
            by_ref.setdefault(a.reference, []).append(a.video_id)
    members = max(by_ref.values(), key=len)
    assert len(members) >= 2
    victim = sorted(members)[0]
    a = ws.alignment(1, victim)
    turned = _turned_about_up(a.ref_from_src)
    with ws.transaction():
        ws.write_alignment(AlignmentRecord(victim, 1, a.reference, True, None, turned, a.scores, 0.01))
    rep = run_align(ws, SerialExecutor())
    now = ws.alignment(1, victim)
    if not vote:
        assert np.allclose(now.ref_from_src.R, turned.R) and ws.cycle_checked(1)[victim] is True
        assert any(" 0 placed as their cycles agree" in n for n in rep.notes), rep.notes
        return
    assert now.scores["cycle_vote"]["via"] in members and now.scores["cycle_vote"]["via"] != victim
    assert np.allclose(Similarity.from_dict(now.scores["cycle_vote"]["own_ref_from_src"]).R, turned.R)
    assert (now.ref_from_src.dst, now.ref_from_src.src) == (turned.dst, turned.src)
    assert math.degrees(geodesic_angle(now.ref_from_src.R, turned.R)) > 30.0
    assert now.confidence == pytest.approx(0.01) and now.reference == a.reference
    surf = FeaturedSurface.load(ws.video_dir(victim) / ws.artifacts("reconstruct", victim)["surface"])
    expect = propagate(surf, [], now, ws.annotation(a.reference).world_from_obj)
    pose = ws.pose(1, victim)
    assert np.allclose(pose.world_from_obj.R, expect.world_from_obj.R) and np.allclose(pose.extent, expect.extent)
    assert pose.n_frames > 0 and any("placed as their cycles agree" in n for n in rep.notes)
    # the verifier is told: the queue row (and `every9d queue`) names the member it was placed through
    from typer.testing import CliRunner

    from every9d.cli.app import app
    from every9d.pipeline.stages import verification_queue

    row = next(r for r in verification_queue(ws) if r.video_id == victim)
    assert row.via == now.scores["cycle_vote"]["via"]
    assert all(r.via is None for r in verification_queue(ws) if "cycle_vote" not in ws.alignment(1, r.video_id).scores)
    out = CliRunner().invoke(app, ["queue", str(ws.path)])
    assert f"placed through {row.via}" in next(ln for ln in out.stdout.splitlines() if victim in ln)


def test_multi_reference_alignment_records_the_winning_reference(loop, world, tmp_path):
    """With multi.n_references = 2 (always the most confident candidate) every alignment tried its own
    reference and one other annotated reference, and records the more confident one (pair confidence) as its
    reference."""
    from every9d.pipeline.stages import run_align

    cfg = {
        **TINY_CONFIG,
        "multi": {"n_references": 2, "keep_own_above": 1.0, "closer_than_own": False},
        "consistency": {"n_partners": 0},
    }
    ws = annotated_copy(loop, world, tmp_path / "ws", cfg)
    run_align(ws, SerialExecutor())
    refs = set(ws.references(1))
    aligned = [a for a in ws.alignments(1).values() if a.ok]
    assert aligned and not ws.cycle_checked(1)  # checks off
    for a in aligned:
        cands = a.scores["candidates"]
        assert len(cands) == 2 and cands[0]["ref_id"] == ws.reference_of(1, a.video_id)
        assert {c["ref_id"] for c in cands} <= refs
        best = max((c for c in cands if c["ok"]), key=lambda c: c["confidence"])
        assert a.reference == best["ref_id"] and a.scores["pair_confidence"] == pytest.approx(best["confidence"])
        assert a.confidence != pytest.approx(best["confidence"])  # the pose's: the pair's and its TOP reversal
        assert ws.pose(1, a.video_id) is not None


def test_each_iteration_draws_with_the_seed_plus_its_number(loop, world, tmp_path):
    """`every9d cluster --seed S` then `every9d iterate` draw iteration i's k-means and random
    references with S + i - 1, as the demo's loop and its benchmarks do: the same workspace clustered
    through the CLI and through the demo gives the same clusters."""
    import dataclasses

    from every9d.clustering import center_embeddings, select_references, spherical_kmeans
    from every9d.pipeline.config import PipelineConfig
    from every9d.pipeline.iterate import next_iteration
    from every9d.pipeline.stages import iteration_pool, load_embeddings, run_align, run_cluster

    ws = annotated_copy(loop, world, tmp_path / "ws", {**TINY_CONFIG, "consistency": {"n_partners": 0}})
    run_align(ws, SerialExecutor())
    for v in sorted(ws.alignments(1)):  # every aligned video skipped: iteration 2 has them all again
        ws.write_decision(1, v, "skip", None, "test", mode="unknown")
    assert next_iteration(ws, force=True)[0] == 2
    run_cluster(ws, k=3, reference="random", seed=3)
    assert ws.iteration_info(2).seed == 4
    pool = iteration_pool(ws, 2)
    kc = PipelineConfig.from_dict(ws.config).kmeans
    E = center_embeddings(load_embeddings(ws, pool))
    want = spherical_kmeans(E, 3, dataclasses.replace(kc, seed=kc.seed + 4)).labels
    got = ws.assignments(2)
    assert [got[v] for v in pool] == [int(x) for x in want]
    refs = {c: pool[i] for c, i in select_references(E, want, "random", seed=4).items()}
    assert sorted(ws.references(2)) == sorted(refs.values())
    # the draw with the bare seed (what the CLI did before) picks other references here
    assert {pool[i] for i in select_references(E, want, "random", seed=3).values()} != set(refs.values())


def test_later_iterations_also_try_the_nearest_accepted_video(loop, world, tmp_path):
    """From iteration 2 on (here multi.verified = 1) each video is also aligned to the video accepted earlier
    whose embedding is nearest to its own (brute force here), and the winner's pose, annotated or
    verified, is what is propagated."""
    from every9d.geometry import OBJ, world_frame
    from every9d.pipeline.iterate import next_iteration
    from every9d.pipeline.simulation import simulate_annotations, simulate_verification
    from every9d.pipeline.stages import load_embeddings, run_align, run_cluster

    cfg = {**TINY_CONFIG, "multi": {"keep_own_above": 1.0, "verified": 1}, "consistency": {"n_partners": 0}}
    ws = annotated_copy(loop, world, tmp_path / "ws", cfg)
    run_align(ws, SerialExecutor())
    assert all("candidates" not in a.scores for a in ws.alignments(1).values())  # nothing verified yet
    simulate_verification(ws)
    accepted = sorted(v for v, d in ws.decisions(1).items() if d.decision == "accept")
    assert next_iteration(ws, force=True)[0] == 2
    run_cluster(ws, budget=1)  # one reference for the skipped videos: the others are aligned
    simulate_annotations(ws)
    run_align(ws, SerialExecutor())
    B = load_embeddings(ws, accepted).astype(np.float64)
    B /= np.linalg.norm(B, axis=1, keepdims=True)
    aligned = [a for a in ws.alignments(2).values() if a.ok]
    assert aligned
    for a in aligned:
        q = load_embeddings(ws, [a.video_id])[0].astype(np.float64)
        nearest = accepted[int(np.argmax(B @ (q / np.linalg.norm(q))))]
        cands = a.scores["candidates"]
        assert [c["ref_id"] for c in cands] == [ws.reference_of(2, a.video_id), nearest]
        best = max((c for c in cands if c["ok"]), key=lambda c: c["confidence"])
        assert a.reference == best["ref_id"]
        # the winner's pose, composed: an annotation for a reference of iteration 2, a verified pose otherwise
        src_pose = ws.annotation(a.reference) if a.reference in ws.references(2) else ws.pose(1, a.reference)
        assert src_pose is not None and a.ref_from_src is not None
        want = a.ref_from_src.inverse() @ src_pose.world_from_obj
        got = ws.pose(2, a.video_id).world_from_obj
        assert (got.dst, got.src) == (world_frame(a.video_id), OBJ)
        np.testing.assert_allclose(got.R, want.R, atol=1e-6)


def test_later_iterations_keep_the_own_reference_only_over_less_similar_candidates(loop, world, tmp_path):
    """With keep_own_above = 0 the own reference is ok enough to be kept over every farther candidate,
    and an accepted video at least as similar to the video (cosine of the stored embeddings,
    brute force here) competes with it on confidence (MultiConfig.closer_compete)."""
    from every9d.pipeline.iterate import next_iteration
    from every9d.pipeline.simulation import simulate_annotations, simulate_verification
    from every9d.pipeline.stages import load_embeddings, run_align, run_cluster

    multi = {"keep_own_above": 0.0, "verified": 2, "closer_compete": True}
    cfg = {**TINY_CONFIG, "multi": multi, "consistency": {"n_partners": 0}}
    ws = annotated_copy(loop, world, tmp_path / "ws", cfg)
    run_align(ws, SerialExecutor())
    simulate_verification(ws)
    assert next_iteration(ws, force=True)[0] == 2
    run_cluster(ws, budget=1)
    simulate_annotations(ws)
    run_align(ws, SerialExecutor())
    aligned = [a for a in ws.alignments(2).values() if a.ok]
    assert aligned
    not_own = 0
    for a in aligned:
        cands = a.scores["candidates"]
        E = load_embeddings(ws, [a.video_id] + [c["ref_id"] for c in cands]).astype(np.float64)
        E /= np.linalg.norm(E, axis=1, keepdims=True)
        sims = E[1:] @ E[0]
        np.testing.assert_allclose([c["similarity"] for c in cands], sims, atol=1e-8)
        own = ws.reference_of(2, a.video_id)
        assert cands[0]["ref_id"] == own
        rivals = [c for i, c in enumerate(cands) if c["ok"] and (i == 0 or sims[i] >= sims[0] - 1e-9)]
        assert a.reference == max(rivals, key=lambda c: c["confidence"])["ref_id"]
        not_own += a.reference != own
    # the rule has something to decide here: some video is placed through a closer accepted video
    assert not_own > 0
    # by default (closer_compete off) the own reference is kept over every candidate at this threshold
    cfg["multi"] = {**multi, "closer_compete": False}
    ws = annotated_copy(loop, world, tmp_path / "ws_off", cfg)
    run_align(ws, SerialExecutor())
    simulate_verification(ws)
    next_iteration(ws, force=True)
    run_cluster(ws, budget=1)
    simulate_annotations(ws)
    run_align(ws, SerialExecutor())
    off = [a for a in ws.alignments(2).values() if a.ok]
    assert off and all(a.reference == ws.reference_of(2, a.video_id) for a in off if a.scores["candidates"][0]["ok"])
    assert all("similarity" not in c for a in off for c in a.scores["candidates"])


def test_align_result_keeps_a_second_opinion_without_a_score(tmp_path):
    """Another channel set's placement has no objective on the chosen set's features: its total is None,
    and the artifact keeps it None (not NaN, not 0) through a save and a load."""
    import numpy as np

    from every9d.geometry import Similarity, world_frame
    from every9d.pipeline.artifacts import AlignResult

    pose = Similarity(R=np.eye(3), t=np.zeros(3), scale=1.0, dst=world_frame("v"), src="obj")
    ref_from_src = Similarity(R=np.eye(3), t=np.zeros(3), scale=1.0, dst=world_frame("r"), src=world_frame("v"))
    for total in (None, 0.25):
        second = {"kind": "other channels", "world_from_obj": pose, "extent": np.ones(3), "total": total}
        res = AlignResult("v", "r", True, "", 0.5, {}, ref_from_src, pose, np.ones(3), 4, second=second)
        res.save(tmp_path / "a.json")
        back = AlignResult.load(tmp_path / "a.json")
        assert back.second is not None and back.second["kind"] == "other channels" and back.second["total"] == total
