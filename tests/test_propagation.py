"""Pose propagation: the reference annotation carried through ref_from_src, box refit on the source."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.alignment import Alignment, propagate
from every9d.alignment.synthetic_surfaces import make_instance, true_ref_from_src
from every9d.errors import InputError
from every9d.geometry import Camera, FrameMismatchError, Similarity, geodesic_angle, random_rotations, world_frame
from every9d.geometry.rotations import rotation_about

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def orbit_cameras(center, radius, video_id, n=5):
    cams = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = center + radius * np.array([np.cos(a), np.sin(a), 0.5])
        cams.append(Camera.look_at(eye, center, [0, 0, 1], K, 640, 480).in_world(world_frame(video_id)))
    return cams


def _pair(seed):
    ref = make_instance("box", seed, geometry_noise=0.0)
    src = make_instance("box", seed + 1, geometry_noise=0.0, unit_range=(0.5, 2.0))
    return ref, src


def test_exact_alignment_propagates_the_ground_truth_pose_to_every_frame():
    ref, src = _pair(1)
    alignment = Alignment(ok=True, ref_from_src=true_ref_from_src(src, ref))
    cams = orbit_cameras(src.world_from_obj.t, 3.0 * np.linalg.norm(src.extent), src.surface.video_id)
    prop = propagate(src.surface, cams, alignment, ref.world_from_obj)
    assert len(prop.poses) == len(cams)
    np.testing.assert_allclose(prop.world_from_obj.R, src.world_from_obj.R, atol=1e-6)
    np.testing.assert_allclose(prop.extent, src.extent, rtol=2e-3)
    np.testing.assert_allclose(prop.world_from_obj.t, src.world_from_obj.t, atol=2e-3 * np.linalg.norm(src.extent))
    for cam, pose in zip(cams, prop.poses):
        gt = cam.cam_from_world @ src.world_from_obj
        np.testing.assert_allclose(pose.R, gt.R, atol=1e-6)
        np.testing.assert_allclose(pose.t, gt.t, atol=2e-3 * np.linalg.norm(src.extent))
        np.testing.assert_allclose(pose.extent, src.extent, rtol=2e-3)


def test_only_the_rotation_of_the_alignment_matters():
    """Box centre and extent come from the source's own cloud: a wrong scale/translation in
    ref_from_src leaves the propagated pose unchanged."""
    ref, src = _pair(3)
    T = true_ref_from_src(src, ref)
    off = Similarity(np.eye(3), [5.0, -1.0, 2.0], 3.0, dst=T.dst, src=T.dst) @ T
    cams = orbit_cameras(src.world_from_obj.t, 5.0, src.surface.video_id)
    p1 = propagate(src.surface, cams, Alignment(ok=True, ref_from_src=T), ref.world_from_obj)
    p2 = propagate(src.surface, cams, Alignment(ok=True, ref_from_src=off), ref.world_from_obj)
    np.testing.assert_allclose(p1.world_from_obj.matrix, p2.world_from_obj.matrix, atol=1e-9)
    np.testing.assert_allclose(p1.extent, p2.extent, atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_source_frame_is_the_reference_frame_seen_through_the_rotation(seed):
    rng = np.random.default_rng(seed)
    pts = (rng.normal(size=(300, 3)) * [3.0, 2.0, 1.0]).astype(np.float32).astype(np.float64)
    from every9d.features.featured_surface import FeaturedSurface

    surf = FeaturedSurface(
        "s",
        pts.astype(np.float32),
        np.zeros((0, 3), np.int64),
        np.zeros((300, 1, 2), np.float32),
        np.zeros((300, 1), bool),
        pts.astype(np.float32),
    )
    R_align, R_ref = random_rotations(2, rng)
    T = Similarity(R_align, rng.normal(size=3), float(rng.uniform(0.5, 2)), dst=world_frame("r"), src=world_frame("s"))
    ref_ann = Similarity(R_ref, rng.normal(size=3), 1.0, dst=world_frame("r"), src="obj")
    prop = propagate(surf, [], Alignment(ok=True, ref_from_src=T), ref_ann)
    np.testing.assert_allclose(prop.world_from_obj.R, R_align.T @ R_ref, atol=1e-9)
    # mapping the source frame forward gives the reference frame's axes
    assert geodesic_angle(T.R @ prop.world_from_obj.R, R_ref) < 1e-7
    assert prop.world_from_obj.name == "world:s_from_obj"
    # the box is tight: every axis of the fitted frame spans the cloud's robust extent
    local = (pts - prop.world_from_obj.t) @ prop.world_from_obj.R
    np.testing.assert_allclose(
        np.quantile(local, 0.98, axis=0) - np.quantile(local, 0.02, axis=0), prop.extent, rtol=1e-9
    )


def test_a_rotated_reference_annotation_rotates_the_source_pose_alike():
    ref, src = _pair(5)
    T = true_ref_from_src(src, ref)
    turn = rotation_about([0, 0, 1], np.pi / 2)  # annotate the reference with its frame turned by 90 deg about TOP
    ann = Similarity(ref.world_from_obj.R @ turn, ref.world_from_obj.t, 1.0, dst=ref.world_from_obj.dst, src="obj")
    prop = propagate(src.surface, [], Alignment(ok=True, ref_from_src=T), ann)
    np.testing.assert_allclose(prop.world_from_obj.R, src.world_from_obj.R @ turn, atol=1e-6)
    # the box follows the new axes: LEFT/BACK extents swap
    np.testing.assert_allclose(prop.extent, src.extent[[1, 0, 2]], rtol=2e-3)


def test_unusable_inputs_raise_clear_errors():
    ref, src = _pair(7)
    with pytest.raises(InputError, match="not usable"):
        propagate(src.surface, [], Alignment(ok=False, reason="too few vertices"), ref.world_from_obj)
    scaled = Similarity(ref.world_from_obj.R, ref.world_from_obj.t, 2.0)
    with pytest.raises(InputError, match="rigid"):
        propagate(src.surface, [], Alignment(ok=True, ref_from_src=true_ref_from_src(src, ref)), scaled)
    # an annotation of another video than the alignment's reference cannot be carried through it
    other = make_instance("box", 99, geometry_noise=0.0)
    with pytest.raises(FrameMismatchError, match=f"world:{other.surface.video_id}"):
        propagate(src.surface, [], Alignment(ok=True, ref_from_src=true_ref_from_src(src, ref)), other.world_from_obj)
