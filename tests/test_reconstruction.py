"""Per-video reconstruction: multi-view masking, filters, the dataset backend and `reconstruct`,
on analytic scenes (a box on a ground plane, rendered exactly by ray casting)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.cache import config_key
from every9d.data.sequence import CallableSource, GroundTruth, Sequence
from every9d.errors import InputError
from every9d.geometry import Camera, Similarity
from every9d.reconstruction import (
    ColmapConfig,
    ReconstructionConfig,
    ReconstructionFailed,
    available_backends,
    get_backend,
    reconstruct,
)
from every9d.reconstruction.colmap_backend import pair_list
from every9d.reconstruction.masking import (
    multiview_mask,
    multiview_votes,
    sample_mask,
    statistical_outlier_mask,
    unproject_depth,
    voxel_downsample,
)
from every9d.reconstruction.mono_depth import fit_scale

# ---------------------------------------------------------------- analytic scene

BOX_EXTENT = np.array([0.4, 0.3, 0.2])
GROUND_Z = -BOX_EXTENT[2] / 2


def orbit_cameras(n: int, radius=1.2, height=0.6, width=160, height_px=120, f=150.0, jitter=0.0, seed=0):
    """n cameras on a circle around the origin, looking at it (world +z up)."""
    rng = np.random.default_rng(seed)
    K = np.array([[f, 0, width / 2], [0, f, height_px / 2], [0, 0, 1.0]])
    cams = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        eye = np.array([radius * np.cos(a), radius * np.sin(a), height]) + jitter * rng.normal(size=3)
        cams.append(Camera.look_at(eye, [0, 0, 0], [0, 0, 1], K, width, height_px))
    return cams


def pixel_rays(cam: Camera):
    """Ray origins (3,) and unit directions (H*W, 3) through pixel centres, row-major."""
    xs, ys = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    uv = np.stack([xs.ravel(), ys.ravel()], 1)
    d = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(cam.K).T @ cam.R  # world dirs
    return cam.center, d / np.linalg.norm(d, axis=1, keepdims=True)


def render_box_scene(cam: Camera, extent=BOX_EXTENT, ground=True):
    """Exact z-depth (H, W) and object mask (H, W) of an axis-aligned box at the origin on a ground plane."""
    o, d = pixel_rays(cam)
    half = extent / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / d
        t2 = (half - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    hit_box = (tmax >= tmin) & (tmax > 0)
    t_box = np.where(hit_box, tmin, np.inf)
    t_ground = np.full(len(d), np.inf)
    if ground:
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = (GROUND_Z - o[2]) / d[:, 2]
        pg = o + tg[:, None] * d
        ok = (tg > 0) & (np.abs(pg[:, 0]) < 2) & (np.abs(pg[:, 1]) < 2)
        t_ground = np.where(ok, tg, np.inf)
    t = np.minimum(t_box, t_ground)
    obj = hit_box & (t_box <= t_ground)
    zdir = d @ cam.R[2]  # z-depth = ray length * cos(angle to the optical axis)
    depth = np.where(np.isfinite(t), t * zdir, 0.0)
    return depth.reshape(cam.height, cam.width).astype(np.float32), obj.reshape(cam.height, cam.width).astype(
        np.float32
    )


def dilate(mask: np.ndarray, r: int) -> np.ndarray:
    out = mask.copy()
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out = np.maximum(out, np.roll(np.roll(mask, dy, 0), dx, 1))
    return out


def box_scene_sequence(n=12, with_depth=True, with_points=False, mask_dilation=0, seed=0) -> Sequence:
    cams = orbit_cameras(n, seed=seed)
    rendered = [render_box_scene(c) for c in cams]
    depths = [r[0] for r in rendered]
    masks = [dilate(r[1], mask_dilation) if mask_dilation else r[1] for r in rendered]
    images = [np.dstack([(m * 200 + 30).astype(np.uint8)] * 3) for m in masks]
    pts = None
    if with_points:  # a scene cloud: the box surface plus ground points
        rng = np.random.default_rng(seed)
        box = rng.uniform(-0.5, 0.5, size=(4000, 3)) * BOX_EXTENT
        ax = rng.integers(0, 3, 4000)
        box[np.arange(4000), ax] = np.sign(box[np.arange(4000), ax]) * BOX_EXTENT[ax] / 2
        ground = np.c_[rng.uniform(-1, 1, (3000, 2)), np.full(3000, GROUND_Z)]
        pts = np.concatenate([box, ground])
    return Sequence(
        video_id="analytic/box",
        category="box",
        frame_numbers=np.arange(n) * 3,
        images=CallableSource(n, lambda i: images[i]),
        cameras=cams,
        masks=CallableSource(n, lambda i: masks[i]),
        depths=CallableSource(n, lambda i: depths[i]) if with_depth else None,
        points=pts,
        gt=GroundTruth(Similarity(), BOX_EXTENT),
    )


def distance_to_box_surface(points, extent=BOX_EXTENT):
    """Unsigned distance of points (N, 3) to the surface of the axis-aligned box at the origin."""
    q = np.abs(points) - extent / 2
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    inside = np.minimum(q.max(axis=1), 0)
    return np.abs(outside + inside)


# ---------------------------------------------------------------- multi-view masking


def test_votes_on_box_scene_separate_object_and_ground():
    seq = box_scene_sequence(8)
    masks = [seq.mask(i) for i in range(8)]
    rng = np.random.default_rng(1)
    inside_pts = rng.uniform(-0.45, 0.45, (500, 3)) * BOX_EXTENT  # strictly inside the box
    ground_pts = np.c_[rng.uniform(0.6, 1.0, (500, 2)) * rng.choice([-1, 1], (500, 2)), np.full(500, GROUND_Z)]
    ins, vis = multiview_votes(inside_pts, seq.cameras, masks)
    assert np.all(vis == 8) and np.all(ins == vis)  # a point inside the box is inside every silhouette
    ins_g, vis_g = multiview_votes(ground_pts, seq.cameras, masks)
    assert np.all(ins_g <= vis_g)
    assert (ins_g / np.maximum(vis_g, 1)).mean() < 0.2
    keep = multiview_mask(np.concatenate([inside_pts, ground_pts]), seq.cameras, masks, fraction=0.6)
    assert keep[:500].all() and keep[500:].mean() < 0.05


@settings(max_examples=30, deadline=None)
@given(k=st.integers(0, 6), fraction=st.floats(0.05, 1.0))
def test_fraction_rule_matches_counting(k, fraction):
    """With masks all-ones in k of 6 views and all-zeros in the others, a visible point is kept iff k/6 >= fraction."""
    cams = orbit_cameras(6)
    masks = [np.full((120, 160), 1.0 if i < k else 0.0, np.float32) for i in range(6)]
    keep = multiview_mask(np.zeros((1, 3)), cams, masks, fraction=fraction)
    assert bool(keep[0]) == (k / 6 >= fraction - 1e-12)


def test_points_behind_or_outside_are_not_votes():
    cam = orbit_cameras(1)[0]
    behind = cam.center + 0.5 * (cam.center - np.zeros(3))  # behind the camera
    far_side = cam.unproject(np.array([[-50.0, 60.0]]), np.array([1.0]))[0]  # left of the image
    ins, vis = multiview_votes(np.stack([behind, far_side, np.zeros(3)]), [cam], [np.ones((120, 160))])
    assert vis.tolist() == [0, 0, 1] and ins.tolist() == [0, 0, 1]


def test_sample_mask_scales_to_mask_resolution():
    cam = orbit_cameras(1)[0]  # 160 x 120 image
    small = np.zeros((60, 80), np.float32)
    small[10, 20] = 1.0  # covers image pixels [40, 42) x [20, 22)
    vals = sample_mask(small, cam, np.array([[40.5, 20.5], [41.9, 21.9], [42.1, 20.5], [39.9, 20.5]]))
    assert vals.tolist() == [1.0, 1.0, 0.0, 0.0]


def test_statistical_outliers_match_bruteforce_reference():
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.normal(size=(300, 3)) * 0.1, rng.uniform(2, 3, size=(8, 3))])
    keep = statistical_outlier_mask(pts, k=8, std_ratio=2.0)
    D = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    mean_d = np.sort(D, axis=1)[:, 1:9].mean(axis=1)
    ref = mean_d <= mean_d.mean() + 2.0 * mean_d.std()
    assert np.array_equal(keep, ref)
    assert not keep[300:].any() and keep[:300].mean() > 0.95


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 1000), voxel=st.floats(0.05, 0.5))
def test_voxel_downsample_matches_dictionary_reference(seed, voxel):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-1, 1, (200, 3))
    cols = rng.integers(0, 256, (200, 3)).astype(np.uint8)
    out, oc = voxel_downsample(pts, voxel, cols)
    groups: dict = {}
    lo = pts.min(0)
    for p, c in zip(pts, cols):
        groups.setdefault(tuple(np.floor((p - lo) / voxel).astype(int)), []).append((p, c))
    ref = {tuple(np.round(np.mean([g[0] for g in v], 0), 9)) for v in groups.values()}
    assert len(out) == len(groups)
    assert {tuple(np.round(p, 9)) for p in out} == ref
    assert oc.dtype == np.uint8 and oc.shape == out.shape


def test_unproject_depth_roundtrips_through_projection():
    cam = orbit_cameras(4)[1]
    depth, mask = render_box_scene(cam)
    pts, _ = unproject_depth(depth, cam, stride=3, mask=mask)
    assert len(pts) > 50
    assert distance_to_box_surface(pts).max() < 1e-6  # exact depth: points on the box surface
    uv, z = cam.project(pts)
    assert np.all(z > 0) and np.all(mask[np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)] > 0.5)


# ---------------------------------------------------------------- reconstruct, dataset backend


def test_registry_knows_the_builtin_backends():
    assert {"dataset", "colmap", "vggsfm", "vggt"} <= set(available_backends())
    with pytest.raises(InputError, match="unknown reconstruction backend 'nope'"):
        get_backend("nope")


def test_dataset_backend_object_cloud_lies_on_the_box():
    seq = box_scene_sequence(12)
    rec = reconstruct(seq, ReconstructionConfig(sample_frames=8, depth_stride=2))
    assert rec.backend == "dataset" and len(rec.cameras) == 8
    assert rec.frame_numbers.tolist() == seq.frame_numbers[[0, 2, 3, 5, 6, 8, 9, 11]].tolist()
    d = distance_to_box_surface(rec.object_points)
    assert len(rec.object_points) > 500
    assert np.quantile(d, 0.99) < 0.01  # voxel centroids on flat faces stay on them
    lo, hi = rec.object_points.min(0), rec.object_points.max(0)
    np.testing.assert_allclose(hi - lo, BOX_EXTENT, atol=0.03)  # the whole box is covered
    assert len(rec.points) > len(rec.object_points)  # the scene includes the ground
    assert rec.stats["seconds"]["backend"] >= 0


def test_multiview_masking_removes_background_leaking_through_dilated_masks():
    seq = box_scene_sequence(12, mask_dilation=4)
    loose = reconstruct(seq, ReconstructionConfig(sample_frames=12, mask_fraction=1e-6, min_views=1, outlier_std=50))
    strict = reconstruct(seq, ReconstructionConfig(sample_frames=12))
    # A 4-pixel dilation is ~3.5 cm at the box (f = 150 px, ~1.3 m away): ground points closer than
    # that to the box's base fall inside the dilated silhouette from most views, farther ones do not.
    bad_loose = (distance_to_box_surface(loose.object_points) > 0.06).mean()
    bad_strict = (distance_to_box_surface(strict.object_points) > 0.06).mean()
    assert bad_loose > 0.1  # the dilated masks let ground points in
    assert bad_strict < 0.01


def test_dataset_backend_without_depth_uses_the_sequence_cloud():
    seq = box_scene_sequence(10, with_depth=False, with_points=True)
    rec = reconstruct(seq, ReconstructionConfig(sample_frames=10))
    assert rec.stats["points_from"] == "sequence point cloud"
    assert len(rec.points) == 7000
    # ground points far from the box are removed; box points are kept
    assert (distance_to_box_surface(rec.object_points) < 0.02).mean() > 0.95
    assert len(rec.object_points) > 2000


def test_clear_errors():
    seq = box_scene_sequence(4)
    seq.cameras = None
    with pytest.raises(ReconstructionFailed, match="needs cameras"):
        reconstruct(seq)
    seq = box_scene_sequence(4, with_depth=False)
    with pytest.raises(ReconstructionFailed, match="depth maps or a point cloud"):
        reconstruct(seq)
    seq = box_scene_sequence(4)
    seq.masks = None  # no masks and no model asked for: the orbit finds the object (test_orbit_masks.py)
    assert reconstruct(seq).stats["mask_source"] == "orbit"
    from every9d.reconstruction.masks import dataset_masks

    with pytest.raises(InputError, match="has no masks"):  # asked for by name, the data's masks must exist
        dataset_masks(seq)
    with pytest.raises(InputError, match="mask_fraction"):
        ReconstructionConfig(mask_fraction=0)


def test_config_key_ignores_device_but_not_fraction():
    a = ReconstructionConfig()
    assert config_key(a) == config_key(ReconstructionConfig(device="cuda"))
    assert config_key(a) != config_key(ReconstructionConfig(mask_fraction=0.7))


def test_reconstruction_roundtrips_through_save(tmp_path):
    rec = reconstruct(box_scene_sequence(6), ReconstructionConfig(sample_frames=6))
    rec.save(tmp_path / "r.npz")
    from every9d.reconstruction import ObjectReconstruction

    back = ObjectReconstruction.load(tmp_path / "r.npz")
    np.testing.assert_allclose(back.object_points, rec.object_points)
    assert back.stats["object_points"] == len(rec.object_points)


# ---------------------------------------------------------------- colmap backend


def test_pair_list_has_sequential_overlap_and_loop_pairs():
    pairs = pair_list(10, overlap=2, loop_frames=2)
    assert (0, 1) in pairs and (0, 2) in pairs and (0, 3) not in pairs
    assert {(0, 8), (0, 9), (1, 8), (1, 9)} <= set(pairs)  # last frames with the first ones
    assert all(i < j for i, j in pairs) and len(set(pairs)) == len(pairs)


def test_robust_scale_fit_ignores_outliers():
    rng = np.random.default_rng(0)
    x = rng.uniform(0.5, 3, 300)
    y = 2.5 * x * np.exp(rng.normal(scale=0.01, size=300))
    y[:60] = rng.uniform(0.1, 20, 60)  # 20% wrong (occluded / mismatched) points
    assert fit_scale(x, y) == pytest.approx(2.5, rel=0.01)
    assert np.median(y / x) != pytest.approx(2.5, rel=0.001)  # the plain median is biased


def rotation_errors_after_similarity(rec, seq):
    """Per-camera rotation error (degrees) after aligning camera centres to the truth (Umeyama)."""
    from every9d.geometry import umeyama
    from every9d.geometry.rotations import geodesic_angle

    pos = [int(np.nonzero(seq.frame_numbers == f)[0][0]) for f in rec.frame_numbers]
    src = np.stack([c.center for c in rec.cameras])
    dst = np.stack([seq.cameras[p].center for p in pos])
    R, t, s = umeyama(src, dst)
    # world_rec = R^T (x_gt - t) / s  =>  R_cam_gt = R_cam_rec @ R^T
    errs = np.degrees([geodesic_angle(c.R @ R.T, seq.cameras[p].R) for c, p in zip(rec.cameras, pos)])
    return errs, (R, t, s)


def test_colmap_too_few_registered_frames_is_a_clear_error():
    rng = np.random.default_rng(0)
    noise = [rng.integers(0, 255, (96, 128, 3), dtype=np.uint8) for _ in range(4)]  # nothing to match
    seq = Sequence(
        "noise/x",
        "",
        np.arange(4),
        CallableSource(4, lambda i: noise[i]),
        masks=CallableSource(4, lambda i: np.ones((96, 128), np.float32)),
    )
    with pytest.raises(ReconstructionFailed, match="COLMAP registered"):
        reconstruct(seq, ReconstructionConfig(backend="colmap", sample_frames=4, colmap=ColmapConfig(num_threads=2)))


# ---------------------------------------------------------------- the synthetic world


@pytest.fixture(scope="module")
def synthetic_mug(tmp_path_factory):
    """One 24-frame synthetic video (textured mug on a table, clutter, hand-held orbit)."""
    from every9d.data.synthetic import SynthConfig, generate_world, layout

    root = tmp_path_factory.mktemp("synth")
    generate_world(root, SynthConfig(categories=("mug",), videos_per_category=1, frames=24, n_bad=0, progress=False))
    return layout.load_sequence(root, layout.list_sequences(root)[0])


def precision_against_mesh(seq, points_world, rel_threshold):
    """Fraction of points within rel_threshold * (mesh diagonal) of the GT mesh placed by gt.world_from_obj."""
    import trimesh

    mesh = trimesh.load(seq.meta["object_mesh"], force="mesh")
    local = seq.gt.world_from_obj.inverse().apply(points_world)
    _, d, _ = trimesh.proximity.closest_point(mesh, local)
    return float((d < rel_threshold * np.linalg.norm(mesh.extents)).mean())


def test_dataset_backend_on_synthetic_video_is_precise(synthetic_mug):
    rec = reconstruct(synthetic_mug, ReconstructionConfig(sample_frames=24))
    assert len(rec.object_points) > 1000
    assert precision_against_mesh(synthetic_mug, rec.object_points, 0.01) >= 0.95


@pytest.mark.slow
def test_colmap_on_synthetic_video_recovers_cameras_and_object(synthetic_mug):
    rec = reconstruct(
        synthetic_mug, ReconstructionConfig(backend="colmap", sample_frames=24, colmap=ColmapConfig(num_threads=2))
    )
    assert rec.stats["registered"] >= 22
    errs, (R, t, s) = rotation_errors_after_similarity(rec, synthetic_mug)
    assert errs.max() < 2.0
    # one shared camera, focal close to the truth
    assert len({round(c.K[0, 0], 6) for c in rec.cameras}) == 1
    assert rec.cameras[0].K[0, 0] == pytest.approx(synthetic_mug.cameras[0].K[0, 0], rel=0.03)
    # the sensor-depth scale fit undoes the similarity: SfM units = depth units * scale
    assert rec.stats["depth_scale"] == pytest.approx(1.0 / s, rel=0.02)
    assert rec.stats["dataset_from_recon"]["scale"] == pytest.approx(s, rel=1e-6)
    obj = s * rec.object_points @ R.T + t
    assert precision_against_mesh(synthetic_mug, obj, 0.02) >= 0.95


def test_frames_enlarged_for_sift_give_cameras_in_their_own_pixels():
    from every9d.reconstruction.colmap_backend import from_enlarged, sift_factor

    assert [sift_factor(192, 192, m) for m in (0, 100, 192, 193, 384, 385)] == [1, 1, 1, 2, 2, 3]
    assert sift_factor(144, 96, 384) == 3 and sift_factor(1080, 1920, 384) == 1  # the longer side decides
    K = np.array([[200.0, 0.5, 96.0], [0.0, 210.0, 90.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(0)
    X = rng.normal(size=(20, 3)) + [0, 0, 5]
    for f in (2, 3):
        # what the enlarged frame sees at f * x, the frame itself sees at x
        K_up = K * np.array([[f], [f], [1.0]])
        up = X @ K_up.T
        own = X @ from_enlarged(K_up, f).T
        np.testing.assert_allclose(own[:, :2] / own[:, 2:], up[:, :2] / up[:, 2:] / f, atol=1e-12)
        np.testing.assert_allclose(from_enlarged(K_up, f), K, atol=1e-12)
    with pytest.raises(InputError, match="sift_min_size"):
        ColmapConfig(sift_min_size=-1)
    with pytest.raises(InputError, match="init_min_num_inliers"):
        ColmapConfig(init_min_num_inliers=2)
    # models made before these options (COLMAP's thresholds, frames as they are) keep their keys; the defaults
    # since, and any other value, are new keys
    old = dict(min_num_matches=15, init_min_num_inliers=100, abs_pose_min_num_inliers=30, init_min_tri_angle=16.0)
    from every9d.cache import key_form

    assert not {"sift_min_size", *old} & set(key_form(ColmapConfig(sift_min_size=0, **old)))
    assert config_key(ReconstructionConfig(backend="colmap")) != config_key(
        ReconstructionConfig(backend="colmap", colmap=ColmapConfig(**old))
    )
    assert config_key(ReconstructionConfig(backend="colmap", colmap=ColmapConfig(sift_min_size=384))) != config_key(
        ReconstructionConfig(backend="colmap")
    )


@pytest.mark.slow
def test_colmap_on_frames_enlarged_for_sift_recovers_the_cameras_in_the_frames_pixels(synthetic_mug):
    cfg = ColmapConfig(num_threads=1, sift_min_size=384, register_every=2)
    rec = reconstruct(synthetic_mug, ReconstructionConfig(backend="colmap", sample_frames=12, colmap=cfg))
    assert rec.stats["sift_factor"] == 2 and rec.stats["registered"] >= 11
    errs, (R, t, s) = rotation_errors_after_similarity(rec, synthetic_mug)
    assert errs.max() < 2.0
    truth = synthetic_mug.cameras[0]
    for cam in [*rec.cameras, *rec.extra_cameras]:  # the sample's cameras and the registered frames'
        assert (cam.width, cam.height) == (truth.width, truth.height)
        assert cam.K[0, 0] == pytest.approx(truth.K[0, 0], rel=0.03)
        assert cam.K[:2, 2] == pytest.approx(truth.K[:2, 2], abs=3.0)
    assert len(rec.extra_cameras) >= 4
    # the sensor depth's scale fit reads the keypoints in the frames' own pixels
    assert rec.stats["depth_scale"] == pytest.approx(1.0 / s, rel=0.02)
    obj = s * rec.object_points @ R.T + t
    assert precision_against_mesh(synthetic_mug, obj, 0.02) >= 0.95


@pytest.mark.slow
def test_a_clip_sfm_cannot_map_is_mapped_again_on_frames_enlarged_for_sift(synthetic_mug):
    """At 64 px SIFT finds too few features and the model maps 2 of 24 frames; the second run on frames enlarged
    to 384 px (`retry_sift_min_size`) maps the clip, and its cameras are in the frames' own pixels."""
    from PIL import Image

    def small(im, mode=Image.Resampling.BILINEAR):
        return np.asarray(Image.fromarray(im).resize((64, 64), mode))

    frames = [small(np.asarray(synthetic_mug.image(i))[..., :3]) for i in range(24)]
    masks = [small((np.asarray(synthetic_mug.mask(i)) > 0.5).astype(np.uint8) * 255) / 255.0 for i in range(24)]
    seq = Sequence(
        "small/mug",
        "mug",
        np.arange(24),
        CallableSource(24, lambda i: frames[i]),
        masks=CallableSource(24, lambda i: masks[i].astype(np.float32)),
    )

    def run(retry):
        cfg = ColmapConfig(num_threads=1, retry_sift_min_size=retry)
        return reconstruct(seq, ReconstructionConfig(backend="colmap", sample_frames=24, colmap=cfg))

    with pytest.raises(ReconstructionFailed, match="COLMAP registered [0-9] of 24"):
        run(0)
    rec = run(384)
    assert rec.stats["sift_retry"]["registered_before"] < 12 and rec.stats["registered"] >= 20
    assert rec.stats["sift_retry"]["registered"] == rec.stats["registered"] and rec.stats["sift_factor"] == 6
    assert all((c.width, c.height) == (64, 64) for c in rec.cameras)
    truth = synthetic_mug.cameras[0]
    assert rec.cameras[0].K[0, 0] == pytest.approx(truth.K[0, 0] * 64 / truth.width, rel=0.05)
    # a clip that maps at once is not run again
    assert (
        "sift_retry"
        not in reconstruct(
            synthetic_mug, ReconstructionConfig(backend="colmap", sample_frames=12, colmap=ColmapConfig(num_threads=1))
        ).stats
    )
    with pytest.raises(InputError, match="retry_sift_min_size"):
        ColmapConfig(retry_sift_min_size=-1)


@pytest.mark.slow
def test_sfm_without_depth_takes_the_hull_of_the_data_masks_as_the_object(synthetic_mug):
    """SfM leaves few points on the object; without depth, the visual hull of the masks gives a dense object
    cloud (`mask_hull`), on the object, where the SfM points inside the masks alone are sparse."""
    from dataclasses import replace

    seq = replace(synthetic_mug, depths=None)
    runs = {}
    for hull in ("off", "auto"):
        cfg = ReconstructionConfig(
            backend="colmap", sample_frames=24, mask_hull=hull, colmap=ColmapConfig(num_threads=1)
        )
        runs[hull] = reconstruct(seq, cfg)
    off, auto = runs["off"], runs["auto"]
    assert "mask_hull" not in off.stats and auto.stats["mask_hull"] > 500
    assert len(auto.object_points) > 3 * len(off.object_points)
    _, (R, t, s) = rotation_errors_after_similarity(auto, synthetic_mug)
    obj = s * auto.object_points @ R.T + t
    assert precision_against_mesh(synthetic_mug, obj, 0.05) >= 0.8  # a hull: the cup's inside is filled
    # its extent is the mug's, not the table's: within 40 % of the mesh's box per axis, in the object's frame
    # (a hull carved by cameras that look down is loose along TOP: 0.137 against 0.105 here)
    import trimesh

    local = synthetic_mug.gt.world_from_obj.inverse().apply(obj)
    mesh = trimesh.load(synthetic_mug.meta["object_mesh"], force="mesh")
    got = np.percentile(local, 99, axis=0) - np.percentile(local, 1, axis=0)
    np.testing.assert_allclose(got, mesh.extents, rtol=0.4)
    keys = {config_key(ReconstructionConfig(backend="colmap", mask_hull=h)) for h in ("off", "auto")}
    assert len(keys) == 2  # the hull changes SfM clouds' keys ...
    from every9d.cache import key_form

    assert "mask_hull" not in json.dumps(key_form(ReconstructionConfig()))  # ... not the dataset backend's


# ---------------------------------------------------------------- the other frames, registered afterwards


def test_extra_frames_are_saved_and_posed_in_frame_order(tmp_path):
    from every9d.cache import load_arrays, save_arrays
    from every9d.reconstruction import ObjectReconstruction

    seq = box_scene_sequence(8)
    rec = reconstruct(seq, ReconstructionConfig(sample_frames=4))
    others = [i for i in range(len(seq)) if seq.frame_numbers[i] not in set(rec.frame_numbers.tolist())]
    rec.extra_frame_numbers = seq.frame_numbers[others]
    rec.extra_cameras = [seq.cameras[i] for i in others]
    rec.__post_init__()
    rec.save(tmp_path / "r.npz")
    numbers, cams = ObjectReconstruction.load_cameras(tmp_path / "r.npz")
    assert numbers.tolist() == sorted(seq.frame_numbers.tolist())  # every frame, in frame order
    for f, c in zip(numbers, cams):
        truth = seq.cameras[int(np.nonzero(seq.frame_numbers == f)[0][0])]
        np.testing.assert_allclose(c.R, truth.R, atol=1e-12)
        np.testing.assert_allclose(c.t, truth.t, atol=1e-12)
        assert c.world == rec.world
    back = ObjectReconstruction.load(tmp_path / "r.npz")
    assert back.extra_frame_numbers.tolist() == seq.frame_numbers[others].tolist()
    assert [f for f, _ in zip(*back.posed())] == numbers.tolist()
    # a version-1 file (before extra frames) loads with none
    d, meta = load_arrays(tmp_path / "r.npz", "every9d.reconstruction", (2,))
    old = {k: v for k, v in d.items() if not k.startswith("extra_")}
    save_arrays(
        tmp_path / "v1.npz", "every9d.reconstruction", 1, old, {k: meta[k] for k in ("video_id", "backend", "stats")}
    )
    assert ObjectReconstruction.load_cameras(tmp_path / "v1.npz")[0].tolist() == rec.frame_numbers.tolist()
    assert len(ObjectReconstruction.load(tmp_path / "v1.npz").extra_cameras) == 0
    with pytest.raises(ValueError, match="both reconstructed and registered"):
        ObjectReconstruction(
            rec.video_id,
            rec.frame_numbers,
            rec.cameras,
            rec.points,
            rec.object_points,
            extra_frame_numbers=rec.frame_numbers[:1],
            extra_cameras=rec.cameras[:1],
        )


def test_registration_options_key_only_the_backend_that_registers():
    base, other, third = (
        ColmapConfig(),
        ColmapConfig(register_every=4),
        ColmapConfig(register_every=4, register_neighbours=1),
    )
    assert config_key(ReconstructionConfig(colmap=base)) == config_key(ReconstructionConfig(colmap=other))
    keys = {config_key(ReconstructionConfig(backend="colmap", colmap=c)) for c in (base, other, third)}
    assert len(keys) == 3
    with pytest.raises(InputError, match="register_every"):
        ColmapConfig(register_every=-1)
    with pytest.raises(InputError, match="register_min_inliers"):
        ColmapConfig(register_min_inliers=3)


def test_nearest_sampled_frames_by_frame_number():
    from every9d.reconstruction.colmap_backend import nearest_sampled

    frames = np.array([0, 10, 20, 30])
    assert nearest_sampled(12, frames, 2).tolist() == [1, 2]
    assert nearest_sampled(15, frames, 1).tolist() == [1]  # a tie goes to the earlier frame
    assert nearest_sampled(99, frames, 3).tolist() == [3, 2, 1]


@pytest.fixture(scope="module")
def synthetic_mug_36(tmp_path_factory):
    """A 36-frame synthetic mug video, one frame replaced by noise (nothing in it matches the model)."""
    from dataclasses import replace

    from every9d.data.synthetic import SynthConfig, generate_world, layout

    root = tmp_path_factory.mktemp("synth36")
    generate_world(root, SynthConfig(categories=("mug",), videos_per_category=1, frames=36, n_bad=0, progress=False))
    seq = layout.load_sequence(root, layout.list_sequences(root)[0])
    noise = np.random.default_rng(0).integers(0, 255, seq.image(0).shape, dtype=np.uint8)
    images = seq.images
    return replace(seq, images=CallableSource(len(seq), lambda i: noise if i == 7 else images.read(i)))


@pytest.mark.slow
def test_colmap_registers_the_other_frames_to_its_model(synthetic_mug_36, tmp_path):
    from dataclasses import replace

    from every9d.geometry import umeyama
    from every9d.geometry.rotations import geodesic_angle
    from every9d.reconstruction import ObjectReconstruction

    seq = synthetic_mug_36
    cfg = ReconstructionConfig(backend="colmap", sample_frames=12, colmap=ColmapConfig(num_threads=2, register_every=1))
    rec = reconstruct(seq, cfg)
    sampled = set(rec.frame_numbers.tolist())
    assert 7 not in sampled and len(sampled) >= 11  # the noise frame is one of the others
    other = rec.stats["other_frames"]
    assert other["tried"] == 36 - 12
    assert other["without_camera"] == [int(seq.frame_numbers[7])]  # reported, never guessed
    assert other["registered"] == 36 - 12 - 1 and len(rec.extra_cameras) == other["registered"]
    assert int(seq.frame_numbers[7]) not in rec.extra_frame_numbers.tolist()
    # the registered cameras agree with the truth as well as the mapped ones, after the sample's similarity
    pos = {int(f): i for i, f in enumerate(seq.frame_numbers)}
    centres = np.stack([seq.cameras[pos[int(f)]].center for f in rec.frame_numbers])
    R, t, s = umeyama(np.stack([c.center for c in rec.cameras]), centres)
    radius = np.linalg.norm(centres - centres.mean(0), axis=1).mean()
    for f, c in zip(rec.extra_frame_numbers, rec.extra_cameras):
        truth = seq.cameras[pos[int(f)]]
        assert np.degrees(geodesic_angle(c.R @ R.T, truth.R)) < 1.0
        assert np.linalg.norm(s * R @ c.center + t - truth.center) < 0.01 * radius
        np.testing.assert_allclose(c.K, rec.cameras[0].K)  # the model's intrinsics
    rec.save(tmp_path / "r.npz")
    numbers, _ = ObjectReconstruction.load_cameras(tmp_path / "r.npz")
    assert numbers.tolist() == [int(f) for i, f in enumerate(seq.frame_numbers) if i != 7]
    # every third of the other frames only
    thin = reconstruct(seq, replace(cfg, colmap=replace(cfg.colmap, register_every=3)))
    assert thin.stats["other_frames"]["tried"] == 8 and len(thin.extra_cameras) >= 7
