"""The loop's rules (`every9d.loop.policy`) on plain data: what each rule decides, without a workspace."""

import numpy as np
import pytest

from every9d.clustering import KMeansConfig
from every9d.errors import InputError
from every9d.loop import (
    ACCEPT_DEG,
    align_gate,
    candidate_order,
    iteration_pool,
    loop_draw,
    partition_pool,
    queue_key,
    simulated_verdict,
    undecided_at_close,
    verified_bank,
)


def test_the_first_pool_is_every_reconstructed_video_and_later_ones_only_the_skipped():
    assert iteration_pool(1, ["b", "a", "c"], {"a": "skip"}) == ["b", "a", "c"]
    previous = {"d": "skip", "a": "accept", "c": "skip", "b": "filter", "e": None}
    assert iteration_pool(2, ["a", "b", "c", "d", "e"], previous) == ["c", "d"]  # an undecided one is not skipped
    assert iteration_pool(3, [], {}) == []


def test_each_iteration_draws_with_its_own_seed():
    assert [loop_draw(7, i) for i in (1, 2, 3)] == [7, 8, 9]


def blobs(n_per: int, k: int, d: int = 8, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """k tight groups of unit vectors around random directions (rows grouped by label)."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(k, d))
    labels = np.repeat(np.arange(k), n_per)
    X = centres[labels] + 0.02 * rng.normal(size=(len(labels), d))
    return X / np.linalg.norm(X, axis=1, keepdims=True), labels


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two labelings group the rows alike (up to renaming the clusters)."""
    return all(len(set(b[a == c])) == 1 for c in set(a)) and len(set(a)) == len(set(b))


def test_kmeans_partition_recovers_separated_groups_and_picks_a_member_of_each():
    X, truth = blobs(5, 3)
    part = partition_pool(X, "kmeans", "medoid", KMeansConfig(), iteration=1, draw=0, k=3)
    assert part.k == 3 and same_partition(part.labels, truth)
    assert sorted(part.references) == [0, 1, 2]
    for c, row in part.references.items():
        assert part.labels[row] == c
    assert part.space.shape == X.shape and np.all(part.similarity > 0.9)


def test_the_medoid_is_the_member_closest_to_the_others():
    X, _ = blobs(6, 2, seed=3)
    part = partition_pool(X, "kmeans", "medoid", KMeansConfig(center=False), iteration=1, draw=0, k=2)
    for c, row in part.references.items():
        members = np.flatnonzero(part.labels == c)
        mean_cos = [(X[m] @ X[members].T).mean() for m in members]
        assert row == members[int(np.argmax(mean_cos))]


def test_random_references_follow_the_draw():
    X, _ = blobs(8, 3, seed=1)
    drawn = {
        tuple(sorted(partition_pool(X, "kmeans", "random", KMeansConfig(), 1, draw, k=3).references.values()))
        for draw in range(6)
    }
    again = partition_pool(X, "kmeans", "random", KMeansConfig(), 1, 4, k=3).references
    assert again == partition_pool(X, "kmeans", "random", KMeansConfig(), 1, 4, k=3).references
    assert len(drawn) > 1  # another draw, other references


def test_category_grouping_follows_the_categories_not_the_embeddings():
    X, _ = blobs(4, 2, seed=2)
    cats = ["mug", "car"] * 4  # across the embedding groups
    part = partition_pool(X, "category", "medoid", KMeansConfig(), 1, 0, categories=cats)
    assert same_partition(part.labels, np.array([c == "mug" for c in cats]))
    with pytest.raises(InputError, match="category per video"):
        partition_pool(X, "category", "medoid", KMeansConfig(), 1, 0)


@pytest.mark.parametrize("k", [0, 9, None])
def test_k_outside_the_pool_is_refused(k):
    X, _ = blobs(4, 2)
    with pytest.raises(InputError, match="expected 1..8"):
        partition_pool(X, "kmeans", "medoid", KMeansConfig(), 1, 0, k=k)


def test_a_member_waits_for_its_reference_or_follows_it_out():
    assert align_gate("r", True) == ("align", "")
    assert align_gate("r", True, None, reference_unreviewed=True) == ("review", "")
    assert align_gate("r", False) == ("wait", "")
    assert align_gate("r", False, "accept") == ("wait", "")
    assert align_gate("r", False, "filter") == ("orphan", "reference r was filtered")
    assert align_gate("r", False, "skip") == ("orphan", "reference r was skipped")


def test_candidates_keep_the_own_reference_first_and_each_once():
    assert candidate_order("r", [], []) == ["r"]
    assert candidate_order("r", ["a", "b"], ["c", "a", "r", "d"]) == ["r", "a", "b", "c", "d"]


def test_only_videos_accepted_earlier_with_a_pose_are_verified_references():
    accepted = [("a", 1, True), ("b", 2, True), ("c", 1, False), ("d", 3, True)]
    assert verified_bank(accepted, 3) == ["a", "b"]
    assert verified_bank(accepted, 1) == []


def test_the_queue_puts_confident_first_then_flagged_then_failed():
    rows = [
        (False, False, None, "f"),  # failed
        (True, True, 0.9, "x"),  # flagged, however confident
        (True, False, 0.4, "b"),
        (True, False, 0.8, "c"),
        (True, False, 0.8, "a"),  # a tie: by id
        (True, False, None, "n"),  # ok without a confidence: last of the unflagged
    ]
    order = sorted(rows, key=lambda r: queue_key(*r))
    assert [r[3] for r in order] == ["a", "c", "b", "n", "x", "f"]


def test_the_simulated_verifier_accepts_at_the_threshold_and_filters_bad_videos():
    assert simulated_verdict(None, ACCEPT_DEG)[0] == "accept"
    assert simulated_verdict(None, np.nextafter(ACCEPT_DEG, 90.0))[0] == "skip"
    assert simulated_verdict("two objects", 1.0) == ("filter", "bad video: two objects")
    assert simulated_verdict(None, None, "not ok") == ("skip", "no propagated pose (not ok)")
    assert simulated_verdict(None, None) == ("skip", "no propagated pose (no alignment)")


def test_an_iteration_closes_by_skipping_what_is_undecided():
    assert undecided_at_close(["a", "b", "c"], {"b": object()}) == ["a", "c"]


def test_every_variant_is_pipeline_settings_that_differ_from_the_defaults():
    import dataclasses
    import re
    from pathlib import Path

    from every9d.loop import VARIANTS, variant
    from every9d.pipeline.config import PipelineConfig, parse_overrides

    default = PipelineConfig()
    headings = set(
        re.findall(r"^#+ (.+)$", (Path(__file__).parents[1] / "benchmarks" / "RESULTS.md").read_text(), re.M)
    )
    assert variant("default").settings == () and variant("default").status == "default"
    for v in VARIANTS.values():
        built = PipelineConfig.from_dict(parse_overrides(v.overrides()))
        for key, value in v.settings:
            section, name = key.split(".")
            assert getattr(getattr(built, section), name) == value
            assert getattr(getattr(default, section), name) != value, f"{v.name}: {key} is the default already"
        changed = [s.name for s in dataclasses.fields(default) if getattr(built, s.name) != getattr(default, s.name)]
        assert len(changed) == len({k.split(".")[0] for k, _ in v.settings})
        assert v.status == "default" or v.results in headings, f"{v.name}: no RESULTS section {v.results!r}"
    with pytest.raises(InputError, match="expected one of default, no-verified"):
        variant("loudest")


def test_ground_truth_kept_outside_the_data_is_read_and_checked(tmp_path):
    import json

    from every9d.pipeline.simulation import load_truth_file

    R = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    good = {"video_id": "mug/1", "R": R, "t": [1, 2, 3], "extent": [0.1, 0.2, 0.3]}
    path = tmp_path / "annotations.jsonl"
    path.write_text(json.dumps(good) + "\n\n")
    truth = load_truth_file(path)
    gt = truth["mug/1"]
    # in the loaders' frame: it composes with a loaded camera as the data's own ground truth would
    from every9d.geometry import Camera

    cam = Camera.from_Rt(np.diag([100.0, 100.0, 1.0]), np.eye(3), np.zeros(3), 64, 64)
    assert np.allclose(gt.pose_in(cam).R, R) and np.allclose(gt.pose_in(cam).t, [1, 2, 3])
    assert np.allclose(gt.world_from_obj.R, R) and np.allclose(gt.world_from_obj.t, [1, 2, 3])
    assert np.allclose(gt.extent, [0.1, 0.2, 0.3])
    path.write_text(json.dumps(good) + "\n" + json.dumps({**good, "t": [1, 2]}) + "\n")
    with pytest.raises(InputError, match=r"annotations.jsonl:2: expected \{video_id, R, t, extent\}"):
        load_truth_file(path)
    with pytest.raises(InputError, match="cannot read the ground truth"):
        load_truth_file(tmp_path / "missing.jsonl")


def test_per_frame_ground_truth_of_data_without_cameras_is_read_and_checked(tmp_path):
    """The evaluator's records as truth: the object's frame is the truth's world, each frame's cam_from_obj its
    camera, so the pose composed back is the record's."""
    import json

    from every9d.geometry import random_rotations
    from every9d.pipeline.simulation import load_truth_file

    Rs = random_rotations(3, 7)
    recs = [
        {
            "image_id": f"mug/IMG_1/{f}",
            "category": "mug",
            "R": Rs[i].tolist(),
            "t": [0.1 * i, 0, 1],
            "extent": [1, 2, 3],
        }
        for i, f in enumerate((0, 5, 10))
    ]
    path = tmp_path / "frames.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in recs))
    gt = load_truth_file(path)["mug/IMG_1"]  # the video id keeps its folders; the frame number is the last part
    assert sorted(gt.cameras_by_frame) == [0, 5, 10]
    assert np.allclose(gt.world_from_obj.R, np.eye(3)) and np.allclose(gt.extent, [1, 2, 3])
    cam = gt.cameras_by_frame[5]
    pose = cam @ gt.world_from_obj
    assert np.allclose(pose.R, Rs[1]) and np.allclose(pose.t, [0.1, 0, 1])
    path.write_text(json.dumps(recs[0]) + "\n" + json.dumps({**recs[1], "extent": [1, 2, 4]}) + "\n")
    with pytest.raises(InputError, match=r"frames.jsonl:2: video 'mug/IMG_1': extent differs"):
        load_truth_file(path)
    path.write_text(json.dumps({**recs[0], "image_id": "mug/IMG_1/first"}) + "\n")
    with pytest.raises(InputError, match=r"frames.jsonl:1: image_id must be <video_id>/<frame number>"):
        load_truth_file(path)
    path.write_text(json.dumps({k: v for k, v in recs[0].items() if k not in ("t", "extent")}) + "\n")
    with pytest.raises(InputError, match=r"frames.jsonl:1: the simulation needs t and extent"):
        load_truth_file(path)


def test_ground_truth_by_video_with_a_scaled_rotation_block_is_read_and_checked(tmp_path):
    import json

    from every9d.geometry import random_rotations
    from every9d.pipeline.simulation import load_truth_file

    R, s = random_rotations(1, 3)[0], 0.8
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = s * R, [0.1, 0.2, 0.3]
    good = {"category": "duck", "world_from_obj": M.tolist(), "scale": s, "extent": [0.4, 0.5, 0.6], "upright": True}
    path = tmp_path / "sequences.json"
    path.write_text(json.dumps({"duck/1": good}))
    gt = load_truth_file(path)["duck/1"]
    assert np.allclose(gt.world_from_obj.R, R) and gt.world_from_obj.scale == 1.0  # the scale is in the extent
    assert np.allclose(gt.world_from_obj.t, [0.1, 0.2, 0.3]) and np.allclose(gt.extent, [0.4, 0.5, 0.6])
    path.write_text(json.dumps({"duck/1": {**good, "scale": 0.5}}))  # the block is then no rotation
    with pytest.raises(InputError, match=r"sequences.json: video 'duck/1': expected .*not a rotation"):
        load_truth_file(path)
