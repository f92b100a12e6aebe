"""Masks without a model (mask_source "orbit", issue 31 deliverable 2): the look-at point of an orbit, the
support plane, the orbited object's points and their masks, on an analytic box scene and on a
synthetic world's video, against the true masks."""

import numpy as np
import pytest
from test_reconstruction import box_scene_sequence, distance_to_box_surface
from worlds import quick_world

from every9d.data.loaders import load_sequence
from every9d.errors import InputError
from every9d.reconstruction.config import ReconstructionConfig
from every9d.reconstruction.dataset_backend import dataset_backend
from every9d.reconstruction.orbit_masks import look_at_point, orbit_object, project_masks, support_plane
from every9d.reconstruction.run import reconstruct


def test_the_look_at_point_is_where_the_rays_meet():
    rng = np.random.default_rng(0)
    target = np.array([0.3, -0.2, 0.5])
    centers = rng.normal(size=(9, 3)) * 3
    directions = target - centers  # every ray passes through the target
    np.testing.assert_allclose(look_at_point(centers, directions), target, atol=1e-9)
    noisy = directions + rng.normal(scale=0.01, size=directions.shape)
    assert np.linalg.norm(look_at_point(centers, noisy) - target) < 0.1
    with pytest.raises(InputError, match="parallel"):
        look_at_point(centers, np.tile([0.0, 0, 1], (9, 1)))


def test_the_support_plane_is_the_one_with_most_points():
    rng = np.random.default_rng(1)
    n = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    basis = np.linalg.svd(n[None])[2][1:]  # two directions in the plane
    plane = rng.uniform(-2, 2, (800, 2)) @ basis + 0.7 * n
    clutter = rng.uniform(-2, 2, (300, 3))
    got_n, got_o, inl = support_plane(np.vstack([plane, clutter]), threshold=0.01)
    assert abs(abs(got_n @ n) - 1) < 1e-6 and abs(abs(got_o) - 0.7) < 1e-6
    assert inl[:800].all() and inl[800:].mean() < 0.02


def _iou(a, b):
    return (a & b).sum() / max(1, (a | b).sum())


def test_on_the_box_scene_the_orbit_gives_what_the_true_masks_give():
    seq = box_scene_sequence(12)
    ones = [np.ones(seq.image(0).shape[:2], np.float32)] * len(seq)
    res = dataset_backend(seq, ones, ReconstructionConfig())
    on = orbit_object(res.candidates, res.cameras)
    assert np.quantile(distance_to_box_surface(res.candidates[on]), 0.99) < 1e-3  # the box, not the ground
    masks = project_masks(res.candidates[on], res.cameras, [(c.height, c.width) for c in res.cameras])
    ious = [_iou(masks[i] > 0.5, seq.mask(i) > 0.5) for i in range(len(seq))]
    assert min(ious) > 0.85, ious
    # the whole reconstruction without masks: the object cloud of the true masks
    no_masks = box_scene_sequence(12)
    no_masks.masks = None
    r = reconstruct(no_masks)
    assert r.stats["mask_source"] == "orbit" and "orbit_masks" in r.stats["seconds"]
    assert np.quantile(distance_to_box_surface(r.object_points), 0.99) < 1e-3
    assert abs(len(r.object_points) - len(reconstruct(box_scene_sequence(12)).object_points)) < 0.1 * len(
        r.object_points
    )


def test_on_a_synthetic_worlds_videos_the_masks_match_the_true_ones(tmp_path):
    ids = quick_world(tmp_path / "world", ("mug", "book", "bottle"), 1, 12, 96)
    ious = []
    for vid in ids:
        seq = load_sequence(tmp_path / "world", "synth", vid)
        ones = [np.ones(seq.image(0).shape[:2], np.float32)] * len(seq)
        res = dataset_backend(seq, ones, ReconstructionConfig())
        on = orbit_object(res.candidates, res.cameras)
        masks = project_masks(res.candidates[on], res.cameras, [seq.image(i).shape[:2] for i in range(len(seq))])
        ious.append(np.mean([_iou(masks[i] > 0.5, seq.mask(i) > 0.5) for i in range(len(seq))]))
    assert np.mean(ious) > 0.6, ious
