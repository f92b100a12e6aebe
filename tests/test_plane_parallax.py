"""Silhouettes from the support plane's parallax and their visual hull (issue 31: masks and a dense object
cloud for SfM clips without depth), on an analytic scene: a textured box on a textured ground, ray-cast."""

import numpy as np
import pytest
from test_reconstruction import BOX_EXTENT, GROUND_Z, distance_to_box_surface, orbit_cameras, pixel_rays

from every9d.data.sequence import CallableSource, Sequence
from every9d.errors import InputError
from every9d.reconstruction.backends import ReconstructionFailed
from every9d.reconstruction.config import OrbitMaskConfig, ReconstructionConfig
from every9d.reconstruction.orbit_masks import SupportPlane
from every9d.reconstruction.plane_parallax import colour_refined, parallax_silhouettes, plane_residual, visual_hull
from every9d.reconstruction.run import reconstruct


def _texture(p: np.ndarray, phase: float) -> np.ndarray:
    """(N, 3) RGB in [0, 1] of a smooth pattern on the world points p (N, 3)."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    base = np.stack(
        [np.sin(23 * x + phase) * np.cos(19 * y), np.cos(17 * x - 29 * y + phase), np.sin(31 * (x + y + z))], 1
    )
    return 0.5 + 0.35 * base


def render(cam):
    """(image (H, W, 3) uint8, object mask (H, W) bool) of the textured box on the textured ground."""
    o, d = pixel_rays(cam)
    half = BOX_EXTENT / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / d, (half - o) / d
        tmin, tmax = np.nanmax(np.minimum(t1, t2), axis=1), np.nanmin(np.maximum(t1, t2), axis=1)
        tg = (GROUND_Z - o[2]) / d[:, 2]
    hit_box = (tmax >= tmin) & (tmax > 0)
    t_box = np.where(hit_box, tmin, np.inf)
    t_ground = np.where(tg > 0, tg, np.inf)
    obj = hit_box & (t_box <= t_ground)
    p = o + np.where(obj, t_box, t_ground)[:, None] * d
    rgb = np.where(obj[:, None], 0.6 * _texture(p * 0.7, 1.0) + np.array([0.3, 0.0, 0.0]), _texture(p, 0.0))
    rgb[~np.isfinite(p).all(1)] = 0.7  # sky
    img = (np.clip(rgb, 0, 1) * 255).astype(np.uint8).reshape(cam.height, cam.width, 3)
    return img, obj.reshape(cam.height, cam.width)


@pytest.fixture(scope="module")
def scene():
    cams = orbit_cameras(32)
    rendered = [render(c) for c in cams]
    reach = float(np.median([np.linalg.norm(c.center) for c in cams]))
    plane = SupportPlane(np.array([0.0, 0.0, 1.0]), GROUND_Z, np.zeros(3), reach)
    return cams, [r[0] for r in rendered], [r[1] for r in rendered], plane


def test_the_residual_is_small_on_the_plane_and_large_on_what_stands_on_it(scene):
    cams, images, masks, plane = scene
    rgb = [im.astype(np.float32) / 255 for im in images]
    r = plane_residual(rgb, cams, 5, plane, [-2, 2, -1, 1], agree=2)
    box = masks[5]
    from scipy import ndimage

    ground = ~ndimage.binary_dilation(box, iterations=6) & (r > 0)  # the plane away from the box's edge
    assert np.median(r[ground]) < 0.05
    assert np.median(r[box]) > 0.3
    # farther than `near` camera distances from the look-at point nothing is claimed
    assert plane_residual(rgb, cams, 5, plane, [-2, 2], near=0.1)[ground].max() == 0.0


def _ious(sil, masks) -> np.ndarray:
    return np.array([((s > 0.5) & m).sum() / max(1, ((s > 0.5) | m).sum()) for s, m in zip(sil, masks)])


def test_silhouettes_and_their_hull_are_the_box(scene):
    cams, images, masks, plane = scene
    raw = _ious(parallax_silhouettes(images, cams, plane, OrbitMaskConfig(refine_rounds=0)), masks)
    assert np.mean(raw) > 0.55 and np.median(raw) > 0.6, np.round(raw, 2)
    sil = parallax_silhouettes(images, cams, plane, OrbitMaskConfig())
    ious = _ious(sil, masks)
    # the colour refinement (0.64 -> 0.95 mean IoU here): the box's faces that the parallax alone misses
    assert np.mean(ious) > 0.9 and ious.min() > 0.8 and np.mean(ious) > np.mean(raw) + 0.2, np.round(ious, 2)
    X, colours = visual_hull(sil, cams, images, plane, OrbitMaskConfig())
    assert len(X) > 1000 and colours.shape == (len(X), 3) and colours.dtype == np.uint8
    diag = float(np.linalg.norm(BOX_EXTENT))
    assert np.quantile(distance_to_box_surface(X), 0.5) < 0.1 * diag
    assert np.quantile(distance_to_box_surface(X), 0.9) < 0.2 * diag
    span = X.max(0) - X.min(
        0
    )  # a hull: no smaller than the box, up to twice as large here (the cube it is carved from is 4x)
    assert (span > 0.9 * BOX_EXTENT).all() and (span < 2.0 * BOX_EXTENT).all(), span


def test_colour_refinement_recovers_what_the_silhouettes_miss_and_drops_what_they_add():
    """Frames of a reddish disc on a grey-green textured ground. Each frame's starting mask misses a third of the
    disc (a different third in each frame) and claims a patch of ground beside it; pooled over the frames, the
    disc's colours and the ground's tell the two apart."""
    rng = np.random.default_rng(3)
    H = W = 96
    v, u = np.mgrid[0:H, 0:W]
    images, truth, start = [], [], []
    for k in range(8):
        cx, cy = 48 + 6 * np.cos(k), 48 + 6 * np.sin(k)
        disc = (u - cx) ** 2 + (v - cy) ** 2 < 18**2
        ground = np.stack([0.45 + 0.1 * np.sin(u / 3.0 + k), 0.5 + 0.1 * np.cos(v / 4.0), 0.42 + 0 * u], -1)
        obj = np.stack([0.8 + 0 * u, 0.25 + 0.1 * np.sin((u + v) / 5.0), 0.2 + 0 * u], -1)
        img = np.where(disc[..., None], obj, ground) + rng.normal(0, 0.02, (H, W, 3))
        images.append((np.clip(img, 0, 1) * 255).astype(np.uint8))
        angle = np.arctan2(v - cy, u - cx)
        missed = np.abs(np.angle(np.exp(1j * (angle - k)))) < np.pi / 3
        patch = (u - cx - 24) ** 2 + (v - cy) ** 2 < 8**2  # ground next to the disc, touching it
        truth.append(disc)
        start.append(((disc & ~missed) | patch).astype(np.float32))
    start[5] = np.zeros((H, W), np.float32)  # a frame where nothing was found
    before = _ious(start, truth)
    once = _ious(colour_refined(images, start), truth)
    refined = colour_refined(images, colour_refined(images, start))  # the default's two rounds
    after = _ious(refined, truth)
    assert np.delete(before, 5).max() < 0.6
    # a round grows a mask by at most `refine_grow` x sqrt(area): the missed third comes back over two
    assert np.mean(np.delete(once, 5)) > 0.8 and np.delete(after, 5).min() > 0.93, (
        np.round(once, 2),
        np.round(after, 2),
    )
    assert not refined[5].any()  # an empty mask stays empty: nothing to seed it
    assert all(m.dtype == np.float32 and set(np.unique(m)) <= {0.0, 1.0} for m in refined)
    # the default rounds are this function applied to the parallax's own silhouettes
    assert OrbitMaskConfig().refine_rounds == 2


def test_silhouettes_are_the_parallax_refined_by_colour(scene):
    cams, images, _, plane = scene
    raw = parallax_silhouettes(images[:12], cams[:12], plane, OrbitMaskConfig(refine_rounds=0))
    twice = colour_refined(images[:12], colour_refined(images[:12], raw))
    assert all(np.array_equal(a, b) for a, b in zip(twice, parallax_silhouettes(images[:12], cams[:12], plane)))
    with pytest.raises(InputError, match="refine_bins"):
        OrbitMaskConfig(refine_bins=1)


def test_reconstruct_without_masks_or_depth_carves_the_object(scene):
    cams, images, _, _ = scene
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-1, 1, (3000, 2)), np.full(3000, GROUND_Z)]  # a sparse scene: the table's points
    seq = Sequence(
        "analytic/textured", "box", np.arange(32), CallableSource(32, lambda i: images[i]), cameras=cams, points=ground
    )
    cfg = ReconstructionConfig(mask_source="orbit", orbit_masks=OrbitMaskConfig(silhouettes="parallax"))
    rec = reconstruct(seq, cfg)
    assert rec.stats["orbit_silhouettes"] == "parallax"
    diag = float(np.linalg.norm(BOX_EXTENT))
    assert len(rec.object_points) > 500
    assert np.quantile(distance_to_box_surface(rec.object_points), 0.9) < 0.2 * diag
    # "points" on the same sparse scene finds nothing standing on the plane: the step parallax fills
    with pytest.raises(ReconstructionFailed, match="nothing stands on the support plane"):
        reconstruct(seq, ReconstructionConfig(mask_source="orbit", orbit_masks=OrbitMaskConfig(silhouettes="points")))


def test_auto_silhouettes_are_parallax_only_on_an_sfm_cloud_without_depth():
    from every9d.reconstruction.run import orbit_silhouettes

    sfm, data = ReconstructionConfig(backend="colmap", mask_source="orbit"), ReconstructionConfig(mask_source="orbit")
    assert orbit_silhouettes(sfm, {"registered": 30}) == "parallax"
    assert orbit_silhouettes(sfm, {"densified_from": "sequence depth"}) == "points"
    assert orbit_silhouettes(data, {}) == "points"
    chosen = ReconstructionConfig(backend="colmap", orbit_masks=OrbitMaskConfig(silhouettes="points"))
    assert orbit_silhouettes(chosen, {}) == "points"
    with pytest.raises(InputError, match="silhouettes"):
        OrbitMaskConfig(silhouettes="hull")


def given_cameras_backend(seq, masks, cfg, rest=None):
    """An SfM-like backend for the test: the sequence's cameras and points, as if structure from motion had
    found them (no depth densified them)."""
    from every9d.reconstruction.backends import BackendResult

    pts = np.asarray(seq.points, np.float64)
    return BackendResult(np.arange(len(seq)), list(seq.cameras), pts, pts, None, {"registered": len(seq)})


def test_auto_silhouettes_that_carve_nothing_fall_back_to_the_orbits_points(scene):
    """Frames without texture give no parallax, so the silhouettes carve nothing; with "auto" the orbit's points
    (here a dense box on the ground) still make the masks, and the video is reconstructed instead of failed."""
    from every9d.reconstruction.backends import BACKENDS

    cams, images, _, _ = scene
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-1, 1, (3000, 2)), np.full(3000, GROUND_Z)]
    u = rng.uniform(-0.5, 0.5, (3000, 3))
    u[np.arange(3000), rng.integers(0, 3, 3000)] = np.sign(rng.normal(size=3000)) * 0.5  # a point on a face
    box = u * BOX_EXTENT  # the box stands on the ground, centred at the origin
    flat = np.full_like(images[0], 128)
    seq = Sequence(
        "analytic/flat",
        "box",
        np.arange(32),
        CallableSource(32, lambda i: flat),
        cameras=cams,
        points=np.vstack([ground, box]),
    )
    BACKENDS.add("test-given-cameras", "test_plane_parallax:given_cameras_backend", "the sequence's cameras")
    try:
        with pytest.raises(ReconstructionFailed, match="silhouettes share no volume|nothing"):
            cfg = OrbitMaskConfig(silhouettes="parallax")
            reconstruct(seq, ReconstructionConfig(backend="test-given-cameras", mask_source="orbit", orbit_masks=cfg))
        rec = reconstruct(seq, ReconstructionConfig(backend="test-given-cameras", mask_source="orbit"))
    finally:
        BACKENDS._entries.pop("test-given-cameras")
    assert rec.stats["orbit_silhouettes"] == "points" and rec.stats["orbit_fallback"].startswith("points: ")
    diag = float(np.linalg.norm(BOX_EXTENT))
    assert len(rec.object_points) > 100
    assert np.quantile(distance_to_box_surface(rec.object_points), 0.9) < 0.1 * diag  # the box, not the ground
