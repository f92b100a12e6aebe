"""Where a video's cameras saw (`reconstruction.seen_volume`) and how alignment scores with it."""

import numpy as np
import pytest

from every9d.errors import InputError
from every9d.geometry import Camera

K = np.array([[120.0, 0, 64], [0, 120.0, 48], [0, 0, 1]])


def sphere_cloud(n=4000, r=0.5, seed=0):
    """Points on the upper part of a sphere centred at the origin (what an orbit looking down sees)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return r * d[d[:, 2] > -0.3]


def orbit(n=12, radius=3.0, elevation_deg=35.0):
    el = np.radians(elevation_deg)
    cams = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        eye = radius * np.array([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)])
        cams.append(Camera.look_at(eye, np.zeros(3), (0, 0, 1), K, 128, 96))
    return cams


def node(volume, lo, hi, p):
    """The volume's value at the node nearest to p."""
    G = volume.shape[0]
    i = np.rint((np.asarray(p) - lo) / (hi - lo) * (G - 1)).astype(int)
    return bool(volume[tuple(i)])


def test_seen_volume_separates_free_space_surface_and_hidden_places():
    from every9d.reconstruction.seen_volume import seen_volume

    lo, hi = np.full(3, -1.0), np.full(3, 1.0)
    vol = seen_volume(orbit(), sphere_cloud(), lo, hi, resolution=21, tolerance=0.02)
    assert vol.shape == (21, 21, 21) and vol.dtype == bool
    assert node(vol, lo, hi, (0, 0, 0.9))  # above the object: free space
    assert node(vol, lo, hi, (0.9, 0, 0))  # beside it
    assert node(vol, lo, hi, (0, 0, 0.5))  # on its observed top
    assert not node(vol, lo, hi, (0, 0, 0))  # inside: behind the surface in every view
    assert not node(vol, lo, hi, (0, 0, -0.6))  # under it: every ray passes through the object first
    # inside and under are a minority of the box; nothing is seen without cameras
    assert 0.6 < vol.mean() < 0.99
    assert not seen_volume([], sphere_cloud(), lo, hi, resolution=5).any()


def test_seen_field_reads_the_volume_in_normalised_coordinates():
    from every9d.alignment.distances import SeenField, _torch

    torch = _torch()
    vol = np.zeros((3, 3, 3), bool)
    vol[2, 1, 1] = True  # the node at world (2, 1, 1) of the box [0, 2]^3
    centroid, diameter = np.array([1.0, 1.0, 1.0]), 2.0
    f = SeenField(vol, np.array([[0.0, 0, 0], [2.0, 2, 2]]), centroid, diameter)
    q = (np.array([[2.0, 1, 1], [1.0, 1, 1], [1.5, 1, 1], [5.0, 1, 1]]) - centroid) / diameter
    v = f(torch.as_tensor(q, dtype=torch.float32)[None])[0].numpy()
    np.testing.assert_allclose(v, [1.0, 0.0, 0.5, 1.0], atol=1e-6)  # node, node, halfway, outside the box


def _surfaces_with_seen(seen_value):
    from every9d.features.featured_surface import FeaturedSurface

    rng = np.random.default_rng(3)
    V = rng.normal(size=(80, 3)).astype(np.float32)
    feats = rng.normal(size=(80, 2, 8)).astype(np.float32)
    box = np.stack([V.min(0) - 1.0, V.max(0) + 1.0])
    out = []
    for vid, pts in (("a", V), ("b", V[:40])):  # b saw only half of a's surface
        vol = np.full((8, 8, 8), seen_value, bool)
        out.append(
            FeaturedSurface(
                vid,
                pts,
                np.zeros((0, 3), np.int64),
                feats[: len(pts)],
                np.ones((len(pts), 2), bool),
                pts,
                seen=vol,
                seen_box=box,
            )
        )
    return out


def test_visibility_truncates_only_what_the_other_video_never_saw():
    """The half of a that b lacks costs its full Chamfer distance where b saw everything, and at most
    unseen_cap where b saw nothing; without `visibility` the volumes change nothing."""
    from every9d.alignment import AlignConfig
    from every9d.alignment.align import place_rotations

    eye = [np.eye(3)]
    scores = {}
    for seen in (True, False):
        a, b = _surfaces_with_seen(seen)
        for vis in (False, True):
            cfg = AlignConfig(visibility=vis, unseen_cap=0.01, refine_steps=0, appearance_weight=0.0)
            scores[seen, vis] = place_rotations(a, b, eye, cfg)[0].geo
    assert scores[True, False] == pytest.approx(scores[False, False])
    assert scores[True, True] == pytest.approx(scores[True, False], rel=1e-5)  # all seen: as before
    assert scores[False, True] < 0.5 * scores[False, False]  # nothing seen: every distance capped
    assert scores[False, True] <= 0.01 + 1e-6


def test_surface_file_keeps_the_seen_volume(tmp_path):
    from every9d.features.featured_surface import FeaturedSurface

    a, _ = _surfaces_with_seen(True)
    a.seen[0, 0, 0] = False
    a.save(tmp_path / "s.npz")
    b = FeaturedSurface.load(tmp_path / "s.npz")
    np.testing.assert_array_equal(b.seen, a.seen)
    np.testing.assert_allclose(b.seen_box, a.seen_box)
    a.seen, a.seen_box = None, None
    a.save(tmp_path / "t.npz")
    assert FeaturedSurface.load(tmp_path / "t.npz").seen is None
    with pytest.raises(InputError, match="come together"):
        FeaturedSurface("x", a.vertices, a.faces, a.features, a.valid, a.object_points, seen=np.ones((2, 2, 2), bool))


def test_visibility_needs_seen_volumes_in_the_config():
    from every9d.pipeline.config import PipelineConfig

    with pytest.raises(InputError, match="surface.seen_resolution"):
        PipelineConfig.from_dict({"alignment": {"visibility": True}})
    cfg = PipelineConfig.from_dict({"alignment": {"visibility": True}, "surface": {"seen_resolution": 16}})
    assert cfg.surface.seen_resolution == 16
