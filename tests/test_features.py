"""Multi-view projection onto the surface, video embedding, caching (on a self-rendered textured scene)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.data.sequence import CallableSource, Sequence
from every9d.errors import InputError
from every9d.features import (
    FeatureConfig,
    FeaturedSurface,
    featurize_video,
    get_extractor,
    project_features,
    video_embedding,
)
from every9d.features.embedding import mask_crop, pool_embedding
from every9d.features.projection import fixed_projection, spread_views
from every9d.features.visibility import visible_vertices
from every9d.geometry import Camera
from every9d.reconstruction.alpha_shape import SurfaceConfig
from every9d.reconstruction.types import ObjectReconstruction, SurfaceMesh

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("torch")

SIZE = 128
RGB = dict(backend="rgb", image_size=SIZE, backend_options={"stride": 4}, embedding="appearance")  # the appearance part


def texture(p):
    """A smooth but varied colour field on 3D points (N, 3) -> (N, 3) in [0, 1]."""
    A = np.array([[3.1, -1.7, 2.3], [-2.2, 2.9, 1.4], [1.3, 2.1, -3.3]])
    return 0.5 + 0.45 * np.sin(p @ A.T + np.array([0.3, 1.9, 4.1]))


def render_scene(n_views=10, seed=0):
    """A textured sphere seen along an orbit, ray-cast with trimesh; background is grey noise.
    Returns (images, masks, cameras, render mesh)."""
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    rng = np.random.default_rng(seed)
    K = np.array([[1.1 * SIZE, 0, SIZE / 2], [0, 1.1 * SIZE, SIZE / 2], [0, 0, 1]])
    ys, xs = np.mgrid[0:SIZE, 0:SIZE]
    pix = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5, np.ones(SIZE * SIZE)], 1)
    images, masks, cams = [], [], []
    for i in range(n_views):
        az, el = 2 * np.pi * i / n_views, 0.35 * np.sin(2 * np.pi * i / n_views)
        eye = 3.5 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        cam = Camera.look_at(eye, (0, 0, 0), (0, 0, 1), K, SIZE, SIZE)
        dirs = (pix @ np.linalg.inv(K).T) @ cam.R
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        loc, idx, _ = mesh.ray.intersects_location(np.repeat(cam.center[None], len(dirs), 0), dirs, multiple_hits=False)
        img = rng.uniform(0.3, 0.6, (SIZE * SIZE, 3))
        hit = np.zeros(SIZE * SIZE, bool)
        img[idx], hit[idx] = texture(loc), True
        images.append((img.reshape(SIZE, SIZE, 3) * 255).astype(np.uint8))
        masks.append(hit.reshape(SIZE, SIZE).astype(np.float32))
        cams.append(cam)
    return images, masks, cams, mesh


@pytest.fixture(scope="module")
def scene():
    images, masks, cams, _ = render_scene()
    n = len(images)
    frame_numbers = np.arange(n) * 10  # dataset frame numbers differ from positions
    seq = Sequence(
        video_id="cat/sphere 1",
        category="ball",
        frame_numbers=frame_numbers,
        images=CallableSource(n, lambda i: images[i]),
        masks=CallableSource(n, lambda i: masks[i]),
    )
    coarse = trimesh.creation.icosphere(subdivisions=2, radius=1.0)  # its vertices lie on the rendered sphere
    mesh = SurfaceMesh(np.asarray(coarse.vertices), np.asarray(coarse.faces))
    used = np.arange(n)[::-1]  # the reconstruction lists its frames in another order
    recon = ObjectReconstruction(
        video_id=seq.video_id,
        frame_numbers=frame_numbers[used],
        cameras=[cams[i] for i in used],
        points=mesh.vertices,
        object_points=mesh.vertices * 0.99,
    )
    return seq, recon, mesh, cams


def expected_counts(seq, recon, mesh, cfg):
    """Per vertex, the number of views whose z-buffer test passes and whose mask (bilinear, scipy) is on."""
    from scipy.ndimage import map_coordinates

    eps = cfg.depth_eps * np.linalg.norm(np.ptp(mesh.vertices, axis=0))
    expected = np.zeros(len(mesh.vertices), int)
    pos = {int(f): i for i, f in enumerate(seq.frame_numbers)}
    for fn, cam in zip(recon.frame_numbers, recon.cameras):
        vis, uv, _ = visible_vertices(cam, mesh.vertices, mesh.faces, cfg.zbuffer_size, eps)
        m = map_coordinates(seq.mask(pos[int(fn)]), [uv[:, 1] - 0.5, uv[:, 0] - 0.5], order=1, mode="constant")
        expected += vis & (m >= cfg.mask_threshold - 1e-6)
    return expected


def test_projection_keeps_per_view_sets_with_visibility_and_mask(scene):
    seq, recon, mesh, cams = scene
    cfg = FeatureConfig(**RGB, max_views=None)
    surf = project_features(seq, recon, mesh, cfg)
    V = len(mesh.vertices)
    assert isinstance(surf, FeaturedSurface) and surf.features.shape[0] == V and surf.feature_dim == 13
    assert surf.meta["frames"] == [int(f) for f in recon.frame_numbers]
    # each vertex has exactly one observation per view that sees it (z-buffer AND mask)
    expected = expected_counts(seq, recon, mesh, cfg)
    assert np.abs(surf.valid.sum(axis=1) - expected).max() == 0
    assert 0.3 < expected.mean() / len(cams) < 0.55  # a convex object: a bit under half is seen per view
    np.testing.assert_allclose(np.linalg.norm(surf.features[surf.valid], axis=1), 1.0, atol=1e-5)
    assert not surf.features[~surf.valid].any()


def test_projection_pools_over_rotations_when_asked(scene):
    """`rotation_pooling` reaches the projection: the same views and visibility, other descriptors."""
    seq, recon, mesh, cams = scene
    one = project_features(seq, recon, mesh, FeatureConfig(**RGB, max_views=None))
    four = project_features(seq, recon, mesh, FeatureConfig(**RGB, max_views=None, rotation_pooling=4))
    assert np.array_equal(one.valid, four.valid)
    assert np.abs(one.features - four.features).max() > 0.05
    both = project_features(
        seq, recon, mesh, FeatureConfig(**RGB, max_views=None, rotation_pooling=4, rotation_keep_plain=True)
    )
    assert both.feature_dim == 2 * one.feature_dim and np.array_equal(both.valid, one.valid)
    assert both.meta["channels"] == {"plain": [0, 13], "pooled": [13, 26]} and "channels" not in one.meta
    assert abs(np.linalg.norm(both.meta["up"]) - 1.0) < 1e-9  # the cameras' up, for the up-gated choice


def same_and_different(surf, vertices, seed=0):
    """Feature distances between two views of one vertex (all pairs) and between far-apart vertices."""
    same = []
    for v in range(len(surf.valid)):
        f = surf.features[v, surf.valid[v]]
        iu = np.triu_indices(len(f), 1)
        same.extend(np.linalg.norm(f[iu[0]] - f[iu[1]], axis=1))
    rows, cols = np.nonzero(surf.valid)
    rng = np.random.default_rng(seed)
    i, j = rng.integers(0, len(rows), (2, 4000))
    far = np.linalg.norm(vertices[rows[i]] - vertices[rows[j]], axis=1) > 0.8
    diff = np.linalg.norm(surf.features[rows[i], cols[i]] - surf.features[rows[j], cols[j]], axis=1)[far]
    return np.array(same), diff


def test_same_point_from_two_views_is_closer_than_different_points(scene):
    seq, recon, mesh, _ = scene
    surf = project_features(seq, recon, mesh, FeatureConfig(**RGB))
    two = np.flatnonzero(surf.valid.sum(axis=1) >= 2)
    assert len(two) > 100
    same, diff = same_and_different(surf, mesh.vertices)
    assert np.median(same) < 0.55 * np.median(diff), (np.median(same), np.median(diff))  # ~0.45; uv errors give >0.6
    # matching a vertex's second view to all first views (its farthest-apart views: FPS) by nearest feature
    # lands nearer than chance
    f0, f1 = surf.features[two, 0], surf.features[two, 1]
    d = np.linalg.norm(f1[:, None] - f0[None], axis=2)
    err = np.linalg.norm(mesh.vertices[two] - mesh.vertices[two[np.argmin(d, axis=1)]], axis=1)
    assert np.median(err) < 0.9, np.median(err)  # ~0.6; sphere radius 1, a random match is ~1.3 away


def test_projection_respects_the_mask(scene):
    seq, recon, mesh, _ = scene
    half = [
        np.where(np.arange(SIZE)[None, :] < SIZE // 2, 0.0, seq.mask(i)).astype(np.float32) for i in range(len(seq))
    ]
    seq_half = Sequence(
        seq.video_id, seq.category, seq.frame_numbers, seq.images, masks=CallableSource(len(seq), lambda i: half[i])
    )
    cfg = FeatureConfig(**RGB, max_views=None)
    full = project_features(seq, recon, mesh, cfg).valid.sum()
    cut = project_features(seq_half, recon, mesh, cfg)
    assert 0.3 * full < cut.valid.sum() < 0.7 * full
    # a vertex has no more observations than views that see it in the right (unmasked) half
    eps = cfg.depth_eps * np.linalg.norm(np.ptp(mesh.vertices, axis=0))
    right = np.zeros(len(mesh.vertices), int)
    for cam in recon.cameras:
        vis, uv, _ = visible_vertices(cam, mesh.vertices, mesh.faces, cfg.zbuffer_size, eps)
        right += vis & (uv[:, 0] > SIZE // 2 - 1)
    assert (cut.valid.sum(axis=1) <= right).all()
    assert (cut.valid.sum(axis=1) == expected_counts(seq_half, recon, mesh, cfg)).all()


def test_max_views_spreads_over_directions(scene):
    seq, recon, mesh, _ = scene
    surf = project_features(seq, recon, mesh, FeatureConfig(**RGB, max_views=2))
    assert surf.features.shape[1] == 2 and surf.valid.sum(axis=1).max() == 2


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 6), st.integers(0, 10_000))
def test_select_views_is_farthest_point_sampling(k, seed):
    rng = np.random.default_rng(seed)
    V, F = 5, 9
    dirs = rng.normal(size=(V, F, 3))
    dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
    valid = rng.uniform(size=(V, F)) < 0.7
    sel = spread_views(dirs, valid, k)
    assert not (sel & ~valid).any()
    assert (sel.sum(1) == np.minimum(valid.sum(1), k)).all()
    for v in range(V):  # greedy FPS reference, written out plainly
        cand = list(np.flatnonzero(valid[v]))
        if len(cand) <= k:
            continue
        chosen = [cand[0]]
        while len(chosen) < k:
            rest = [c for c in cand if c not in chosen]
            chosen.append(max(rest, key=lambda c: min(np.linalg.norm(dirs[v, c] - dirs[v, j]) for j in chosen)))
        assert set(np.flatnonzero(sel[v])) == set(chosen)


def test_pca_modes(scene):
    seq, recon, mesh, _ = scene
    base = project_features(seq, recon, mesh, FeatureConfig(**RGB))
    fixed = project_features(seq, recon, mesh, FeatureConfig(**RGB, pca_dim=6, pca_mode="fixed"))
    assert fixed.feature_dim == 6 and (fixed.valid == base.valid).all()
    P = fixed_projection(13, 6)
    np.testing.assert_allclose(P.T @ P, np.eye(6), atol=1e-5)
    ref = base.features[base.valid] @ P
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(fixed.features[fixed.valid], ref, atol=1e-4)
    vid = project_features(seq, recon, mesh, FeatureConfig(**RGB, pca_dim=6, pca_mode="video"))
    mean, basis = np.array(vid.meta["pca_mean"]), np.array(vid.meta["pca_basis"])
    back = vid.features[vid.valid] @ basis + mean
    orig = base.features[base.valid]
    # 6 of 13 components keep most of the variance of these correlated colour descriptors
    assert np.mean(np.sum((back - orig) ** 2, 1)) < 0.2 * np.mean(np.sum((orig - orig.mean(0)) ** 2, 1))


def test_projection_errors_name_the_problem(scene):
    seq, recon, mesh, _ = scene
    bad = ObjectReconstruction(recon.video_id, np.array([999]), recon.cameras[:1], recon.points, recon.object_points)
    with pytest.raises(InputError, match="999"):
        project_features(seq, bad, mesh, FeatureConfig(**RGB))
    with pytest.raises(InputError, match="max_views"):
        FeatureConfig(max_views=0)


def test_video_embedding_is_the_renormalised_mean(scene):
    seq, _, _, _ = scene
    cfg = FeatureConfig(**RGB, embedding_frames=4, embedding_crop=False)
    emb = video_embedding(seq, cfg)
    assert emb.shape == (70,) and abs(np.linalg.norm(emb) - 1) < 1e-5
    ext = get_extractor("rgb", **cfg.extractor_options())
    frames = [seq.image(i) for i in (0, 3, 6, 9)]  # 4 uniform of 10
    g = ext.global_features(np.stack(frames))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    ref = g.mean(0) / np.linalg.norm(g.mean(0))
    np.testing.assert_allclose(emb, ref, atol=1e-5)
    assert np.allclose(pool_embedding(np.array([[3.0, 0], [0, 1.0]])), [np.sqrt(0.5), np.sqrt(0.5)])


def test_mask_crop_frames_the_object():
    img = np.zeros((100, 160, 3), np.uint8)
    img[20:40, 100:130] = (255, 0, 0)
    mask = np.zeros((100, 160), np.float32)
    mask[20:40, 100:130] = 1
    crop = mask_crop(img, mask, margin=0.0, size=32)
    assert crop.shape == (32, 32, 3)
    assert (crop[..., 0] > 128).mean() > 0.6  # the 30x20 box fills 2/3 of its 30x30 square
    whole = mask_crop(img, None, margin=0.0, size=32)
    assert (whole[..., 0] > 128).mean() < 0.1


def test_featurize_video_caches_by_config_and_inputs(scene, tmp_path):
    seq, recon, mesh, _ = scene
    cfg = FeatureConfig(**RGB, embedding_frames=4)
    f1 = featurize_video(seq, recon, cfg, tmp_path, mesh=mesh)
    assert f1.hits == {"surface": False, "embedding": False}
    assert f1.surface_file.is_file() and f1.embedding_file.is_file()
    f2 = featurize_video(seq, recon, cfg, tmp_path, mesh=mesh)
    assert f2.hits == {"surface": True, "embedding": True} and f2.surface_file == f1.surface_file
    np.testing.assert_allclose(f2.surface.features, f1.surface.features, atol=2e-3)  # stored as float16
    assert (f2.surface.valid == f1.surface.valid).all() and np.allclose(f1.embedding, f2.embedding)
    # the device is not part of the key; max_views changes the surface, not the embedding
    f3 = featurize_video(
        seq, recon, FeatureConfig(**RGB, embedding_frames=4, device="cpu", batch_size=3), tmp_path, mesh=mesh
    )
    assert f3.hits == {"surface": True, "embedding": True}
    f4 = featurize_video(seq, recon, FeatureConfig(**RGB, embedding_frames=4, max_views=3), tmp_path, mesh=mesh)
    assert f4.hits == {"surface": False, "embedding": True} and f4.surface.features.shape[1] == 3
    # an upstream change (the mesh) recomputes the surface too
    moved = SurfaceMesh(mesh.vertices * 1.001, mesh.faces)
    assert featurize_video(seq, recon, cfg, tmp_path, mesh=moved).hits == {"surface": False, "embedding": True}
    # without a mesh, the surface is built from the masked cloud (keyed by the surface config)
    built = featurize_video(seq, recon, cfg, tmp_path, surface=SurfaceConfig(target_vertices=60))
    assert built.hits == {"surface": False, "embedding": True} and built.surface.n_vertices <= 60
    again = featurize_video(seq, recon, cfg, tmp_path, surface=SurfaceConfig(target_vertices=60))
    assert again.hits == {"surface": True, "embedding": True}
    # the seen volume is stored with the surface when asked for, and keyed (its absence keeps old keys)
    assert built.surface.seen is None
    seen = featurize_video(seq, recon, cfg, tmp_path, surface=SurfaceConfig(target_vertices=60, seen_resolution=12))
    assert seen.hits == {"surface": False, "embedding": True} and seen.surface.seen.shape == (12, 12, 12)
    assert 0.3 < seen.surface.seen.mean() < 1.0  # the inside of the object is never seen
    lo, hi = seen.surface.seen_box
    assert np.all(lo < seen.surface.vertices.min(0)) and np.all(hi > seen.surface.vertices.max(0))
    assert featurize_video(
        seq, recon, cfg, tmp_path, surface=SurfaceConfig(target_vertices=60, seen_resolution=12)
    ).hits["surface"]
    # no cache folder: computed, nothing written
    free = featurize_video(seq, recon, cfg, mesh=mesh)
    assert free.surface_file is None and np.allclose(free.embedding, f1.embedding, atol=1e-6)


def test_embedding_from_the_projection_pass(scene, tmp_path):
    seq, recon, mesh, _ = scene
    cfg = FeatureConfig(**RGB, embedding_source="projection", embedding_frames=32)
    surf, glob = project_features(seq, recon, mesh, cfg, with_global=True)
    assert glob.shape == (len(recon.cameras), 70)
    f1 = featurize_video(seq, recon, cfg, tmp_path, mesh=mesh)
    s1, e1 = f1.surface, f1.embedding
    assert f1.hits == {"surface": False, "embedding": False}
    np.testing.assert_allclose(e1, pool_embedding(glob), atol=1e-6)
    np.testing.assert_allclose(s1.features, surf.features, atol=1e-6)
    # close to the independent per-frame embedding (same frames, similar object crops)
    own = video_embedding(seq, FeatureConfig(**RGB, embedding_frames=32))
    assert float(own @ e1) > 0.9
    (tmp_path / next(p.name for p in tmp_path.iterdir() if p.name.startswith("embedding_"))).unlink()
    f2 = featurize_video(seq, recon, cfg, tmp_path, mesh=mesh)  # surface hit, embedding recomputed
    assert f2.hits == {"surface": True, "embedding": False} and np.allclose(f2.embedding, e1, atol=1e-6)


def test_fill_background_replaces_what_is_outside_the_mask():
    from every9d.features.projection import FILL_RGB, crop_mask, fill_background

    rng = np.random.default_rng(0)
    crop = rng.integers(0, 256, (40, 40, 3)).astype(np.uint8)
    m = np.zeros((40, 40), np.float32)
    m[10:30, 12:28] = 1.0
    out = fill_background(crop, m)
    np.testing.assert_array_equal(out[m == 1], crop[m == 1])
    assert np.all(out[m == 0] == np.array(FILL_RGB, np.uint8))
    grown = fill_background(crop, m, dilation=0.05)  # 2 px: the rim is kept
    np.testing.assert_array_equal(grown[8:32, 10:30], crop[8:32, 10:30])
    assert np.all(grown[0:5] == np.array(FILL_RGB, np.uint8))
    half = fill_background(np.full((4, 4, 3), 200, np.uint8), np.full((4, 4), 0.5, np.float32))
    np.testing.assert_array_equal(half[0, 0], np.rint(0.5 * 200 + 0.5 * np.array(FILL_RGB)).astype(np.uint8))
    # the mask is cropped like the image
    full = np.zeros((50, 60), np.float32)
    full[20:30, 30:40] = 1.0
    cm = crop_mask(full, (25, 15, 20), 20)
    assert cm[5:15, 5:15].min() > 0.99 and cm[:4].max() == 0.0


def test_background_fill_makes_the_embedding_ignore_the_background(scene):
    seq, _, _, _ = scene
    other_bg = Sequence(
        video_id=seq.video_id,
        category=seq.category,
        frame_numbers=seq.frame_numbers,
        masks=seq.masks,
        images=CallableSource(
            len(seq), lambda i: np.where(seq.mask(i)[..., None] >= 0.5, seq.image(i), 255).astype(np.uint8)
        ),
    )
    gap = {}
    for background in ("fill", "keep"):
        cfg = FeatureConfig(**RGB, embedding_frames=4, background=background, background_dilation=0.0)
        gap[background] = float(np.linalg.norm(video_embedding(seq, cfg) - video_embedding(other_bg, cfg)))
    # only the resampled rim pixels still mix in a little of the background
    assert gap["fill"] < 0.05 * gap["keep"], gap
