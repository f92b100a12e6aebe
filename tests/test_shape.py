"""The shape descriptor: invariance to similarities, discrimination, and its building blocks."""

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.errors import InputError
from every9d.features.embedding import combine_embeddings
from every9d.features.shape import ShapeConfig, sample_surface, shape_descriptor, shape_parts, soft_histogram
from every9d.geometry.rotations import random_rotations


def _mesh(kind: str):
    if kind == "box":
        return trimesh.creation.box((0.4, 0.25, 0.1))
    if kind == "rod":
        return trimesh.creation.cylinder(radius=0.03, height=0.6, sections=24)
    if kind == "ball":
        return trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    return trimesh.creation.cone(radius=0.2, height=0.4, sections=24)


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.01, 100.0), st.sampled_from(["box", "rod", "cone"]))
def test_invariant_to_rotation_translation_and_scale(seed, scale, kind):
    m = _mesh(kind)
    rng = np.random.default_rng(seed)
    R = random_rotations(1, rng)[0]
    t = rng.normal(size=3) * 10
    V = np.asarray(m.vertices)
    a = shape_descriptor(V, m.faces)
    b = shape_descriptor(scale * V @ R.T + t, m.faces)
    np.testing.assert_allclose(a, b, atol=2e-5)
    assert np.linalg.norm(a) == pytest.approx(1.0, abs=1e-6)


def test_different_shapes_are_farther_apart_than_resamplings():
    descs = {k: shape_descriptor(_mesh(k).vertices, _mesh(k).faces) for k in ("box", "rod", "ball", "cone")}
    # the same shape with other random draws (another seed) stays close; other shapes do not
    cfg = ShapeConfig(seed=1)
    for k, d in descs.items():
        again = shape_descriptor(_mesh(k).vertices, _mesh(k).faces, cfg)
        same = float(d @ again)
        others = [float(d @ e) for j, e in descs.items() if j != k]
        assert same > 0.995, k
        assert same - max(others) > 0.01, (k, same, others)


def test_extent_ratios_of_a_box():
    m = trimesh.creation.box((0.4, 0.2, 0.1))
    pts = sample_surface(m.vertices, m.faces, 20000, np.random.default_rng(0))
    r = shape_parts(pts, ShapeConfig(n_points=20000))["extent_ratios"]
    # surface of a box: second moments are not the solid's, but the order and rough ratios hold
    assert r[0] > r[1] and 0.3 < r[0] < 0.7 and r[1] < 0.4


def test_sample_surface_is_uniform_by_area():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [10, 0, 0], [13, 0, 0], [10, 3, 0]], float)
    F = np.array([[0, 1, 2], [3, 4, 5]])  # areas 0.5 and 4.5
    P = sample_surface(V, F, 20000, np.random.default_rng(0))
    share_big = np.mean(P[:, 0] >= 10)
    assert share_big == pytest.approx(0.9, abs=0.01)
    # every point lies inside its triangle (barycentric coordinates >= 0)
    small = P[P[:, 0] < 10]
    assert np.all(small[:, 0] + small[:, 1] <= 1 + 1e-9) and np.all(small[:, :2] >= -1e-9)


def test_soft_histogram_is_continuous_and_normalised():
    h1 = soft_histogram(np.array([0.499]), 0, 1, 4)
    h2 = soft_histogram(np.array([0.501]), 0, 1, 4)
    # Lipschitz: |dh|_1 <= 2 bins |dx| / (hi - lo) = 0.016 here; a hard histogram would jump by 2
    assert np.abs(h1 - h2).sum() <= 2 * 4 * 0.002 + 1e-12
    assert h1.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(soft_histogram(np.array([0.125]), 0, 1, 4), [1, 0, 0, 0])  # a bin centre
    np.testing.assert_allclose(soft_histogram(np.array([0.25]), 0, 1, 4), [0.5, 0.5, 0, 0])


def test_bad_input_is_one_clear_error():
    with pytest.raises(InputError, match="N >= 4"):
        shape_descriptor(np.zeros((2, 3)))
    with pytest.raises(InputError, match="coincide"):
        shape_descriptor(np.ones((10, 3)))
    with pytest.raises(InputError, match="n_points"):
        ShapeConfig(n_points=3)


def test_combined_embedding_cosine_is_the_weighted_mix():
    rng = np.random.default_rng(0)
    a1, a2 = rng.normal(size=8), rng.normal(size=8)
    s1, s2 = rng.normal(size=5), rng.normal(size=5)
    w = 0.3
    e1, e2 = combine_embeddings(a1, s1, w), combine_embeddings(a2, s2, w)
    cos = lambda x, y: float(x @ y / np.linalg.norm(x) / np.linalg.norm(y))  # noqa: E731
    assert float(e1 @ e2) == pytest.approx((1 - w) * cos(a1, a2) + w * cos(s1, s2), abs=1e-6)
    np.testing.assert_allclose(combine_embeddings(a1, None, w), a1 / np.linalg.norm(a1), atol=1e-6)


def test_embed_video_combines_appearance_and_the_surface_shape():
    import dataclasses

    from every9d.data.sequence import CallableSource, Sequence
    from every9d.features import FeatureConfig, embed_video, video_embedding
    from every9d.features.shape import shape_descriptor
    from every9d.reconstruction.types import SurfaceMesh

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (32, 32, 3)).astype(np.uint8) for _ in range(3)]
    seq = Sequence("v", "ball", np.arange(3), CallableSource(3, lambda i: frames[i]))
    m = _mesh("cone")
    mesh = SurfaceMesh(np.asarray(m.vertices), np.asarray(m.faces))
    cfg = FeatureConfig(
        backend="rgb", image_size=32, backend_options={"stride": 4}, embedding_frames=3, embedding="appearance"
    )
    app = video_embedding(seq, cfg)
    np.testing.assert_allclose(embed_video(seq, mesh, cfg), app)
    both = dataclasses.replace(cfg, embedding="appearance+shape", shape_weight=0.25)
    e = embed_video(seq, mesh, both)
    shape = shape_descriptor(mesh.vertices, mesh.faces)
    np.testing.assert_allclose(e, combine_embeddings(app, shape, 0.25), atol=1e-6)
    assert embed_video(seq, mesh, dataclasses.replace(cfg, embedding="shape")).shape == shape.shape
    with pytest.raises(InputError, match="embed_video"):
        video_embedding(seq, both)  # the appearance part alone is never passed off as the combination
    with pytest.raises(InputError, match="surface"):
        embed_video(seq, None, both)
