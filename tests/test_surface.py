"""Alpha-shape surface: closed, ~target vertices, close to the true surface, normals outward."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.errors import InputError
from every9d.reconstruction import SurfaceConfig, alpha_shape, build_surface
from every9d.reconstruction.alpha_shape import circumradii

SHAPES = {
    "sphere": lambda: trimesh.creation.icosphere(4, radius=0.5),
    "torus": lambda: trimesh.creation.torus(0.5, 0.18),
    "box": lambda: trimesh.creation.box((0.6, 0.4, 0.25)),
}


def sampled(mesh, n=3000, noise=0.002, seed=0):
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return pts + np.random.default_rng(seed).normal(scale=noise, size=pts.shape)


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_surface_of_sampled_shape(name):
    truth = SHAPES[name]()
    surf = build_surface(sampled(truth), SurfaceConfig(target_vertices=300))
    mesh = trimesh.Trimesh(surf.vertices, surf.faces, process=False)
    assert not surf.meta["fallback"]
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.body_count == 1
    assert 270 <= len(surf.vertices) <= 310
    size = np.linalg.norm(truth.extents)
    # Hausdorff-like in both directions: mesh vertices near the truth, truth samples near the mesh.
    _, d_mesh_to_truth, _ = trimesh.proximity.closest_point(truth, surf.vertices)
    probe, _ = trimesh.sample.sample_surface(truth, 1500, seed=5)
    _, d_truth_to_mesh, _ = trimesh.proximity.closest_point(mesh, probe)
    assert d_mesh_to_truth.max() < 0.03 * size
    assert d_truth_to_mesh.max() < 0.05 * size
    # Outward normals: positive volume close to the true one (a torus keeps its hole).
    assert mesh.volume == pytest.approx(truth.volume, rel=0.08)
    centroid_dirs = mesh.triangles_center - truth.centroid
    if name != "torus":  # star-shaped: face normals point away from the centre
        assert (np.einsum("ij,ij->i", mesh.face_normals, centroid_dirs) > 0).mean() > 0.98


def test_torus_hole_survives():
    truth = SHAPES["torus"]()
    surf = build_surface(sampled(truth, 4000), SurfaceConfig(target_vertices=400))
    mesh = trimesh.Trimesh(surf.vertices, surf.faces)
    assert mesh.euler_number == 0  # genus 1
    assert not mesh.contains([[0.0, 0.0, 0.0]])[0]  # the centre of the hole is outside


def test_enclosed_cavity_is_filled_so_only_the_outer_boundary_remains():
    # Points filling a thick spherical shell (0.4 < r < 0.5): small tetrahedra inside the shell are
    # solid, the hollow centre is an enclosed cavity whose boundary would be an inward-facing sphere.
    rng = np.random.default_rng(4)
    d = rng.normal(size=(6000, 3))
    pts = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.4, 0.5, (6000, 1))
    outward = lambda m: np.einsum("ij,ij->i", m.face_normals, m.triangles_center) > 0
    V, F = alpha_shape(pts, alpha=0.08, fill_cavities=False)
    hollow = trimesh.Trimesh(V, F, process=False)
    assert (~outward(hollow)).mean() > 0.2  # the inner boundary, normals towards the centre
    V, F = alpha_shape(pts, alpha=0.08)
    filled = trimesh.Trimesh(V, F, process=False)
    assert outward(filled).mean() > 0.97  # a jagged outer boundary tilts a few faces
    assert np.linalg.norm(filled.vertices, axis=1).min() > 0.42  # no vertex of the inner sphere (r = 0.4)


def test_huge_alpha_is_the_convex_hull():
    pts = np.random.default_rng(2).uniform(-1, 1, (400, 3))
    V, F = alpha_shape(pts, alpha=1e6)
    hull = trimesh.convex.convex_hull(pts)
    mesh = trimesh.Trimesh(V, F)
    assert mesh.volume == pytest.approx(hull.volume, rel=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_circumradius_is_equidistant_from_the_four_vertices(seed):
    rng = np.random.default_rng(seed)
    tet = rng.normal(size=(1, 4, 3))
    r = circumradii(tet)[0]
    a = tet[0, 0]
    A = 2 * (tet[0, 1:] - a)
    b = np.sum(tet[0, 1:] ** 2, 1) - np.sum(a**2)
    c = np.linalg.solve(A, b)
    assert r == pytest.approx(np.linalg.norm(tet[0] - c, axis=1).max(), rel=1e-6)


def test_flat_tetrahedron_has_infinite_radius():
    tet = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]], dtype=float)
    assert np.isinf(circumradii(tet)[0])


def test_bad_inputs():
    with pytest.raises(InputError, match="at least 4"):
        build_surface(np.zeros((3, 3)))
    with pytest.raises(InputError, match="degenerate"):
        build_surface(np.c_[np.random.default_rng(0).uniform(size=(50, 2)), np.zeros(50)])
    with pytest.raises(InputError, match="fixed"):
        SurfaceConfig(alpha_policy="fixed")


def test_fixed_alpha_too_small_falls_back_to_hull_or_errors():
    pts = sampled(SHAPES["box"](), 800)
    surf = build_surface(pts, SurfaceConfig(alpha_policy="fixed", alpha=1e-4, target_vertices=100))
    assert surf.meta["fallback"] and trimesh.Trimesh(surf.vertices, surf.faces).is_watertight
    with pytest.raises(InputError, match="no alpha"):
        build_surface(pts, SurfaceConfig(alpha_policy="fixed", alpha=1e-4, fallback="error"))


@pytest.mark.parametrize("seed", [0, 1])
def test_main_component_is_trimesh_splits_largest_part(seed):
    """The speck filter builds only the largest component; trimesh's own split of every component
    (with its hole repair) is the reference: the same mesh and the same count of big components."""
    from every9d.reconstruction.alpha_shape import _main_component

    rng = np.random.default_rng(seed)
    # a noisy sphere shell plus scattered outliers: a small alpha leaves many one-face components
    d = rng.normal(size=(1500, 3))
    P = np.concatenate([d / np.linalg.norm(d, axis=1, keepdims=True), rng.uniform(-1.5, 1.5, (300, 3))])
    P += rng.normal(0, 0.01, P.shape)
    V, F = alpha_shape(P, 0.12)
    main, n_big = _main_component(V, F, 0.05)
    parts = trimesh.Trimesh(V, F, process=False).split(only_watertight=False)
    sizes = np.array([len(p.faces) for p in parts])
    assert len(parts) > 10  # the case the shortcut is for
    ref = parts[int(np.argmax(sizes))]
    assert np.array_equal(main.vertices, ref.vertices) and np.array_equal(main.faces, ref.faces)
    assert n_big == int(np.sum(sizes >= 0.05 * sizes.max()))
