"""Z-buffer visibility against independent references (embree ray casting, analytic ray-plane depth)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from every9d.errors import InputError
from every9d.features.visibility import rasterize_depth, render_depth, visible_vertices
from every9d.geometry import Camera

trimesh = pytest.importorskip("trimesh")


def two_boxes():
    """A big box in front of a smaller one (self-occlusion from most viewpoints), finely subdivided."""
    a = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    b = trimesh.creation.box(extents=(0.6, 0.6, 0.6))
    b.apply_transform(trimesh.transformations.rotation_matrix(0.5, (0.3, 1.0, 0.2)))
    b.apply_translation((0.3, 0.2, -1.3))
    mesh = trimesh.util.concatenate([a, b])
    for _ in range(3):
        mesh = mesh.subdivide()
    return mesh


def ring_cameras(n, radius=4.0, size=(320, 240), seed=0):
    """Cameras around the scene at generic (random) positions, so that no ray runs exactly along a
    mesh edge (float32 ray casters miss such hits)."""
    rng = np.random.default_rng(seed)
    W, H = size
    K = np.array([[0.94 * W, 0, W / 2], [0, 0.94 * W, H / 2], [0, 0, 1]])
    cams = []
    for i in range(n):
        az = 2 * np.pi * (i + rng.uniform(0.1, 0.9)) / n
        el = rng.uniform(-0.6, 0.6)
        eye = radius * np.array([np.cos(el) * np.cos(az), np.sin(el), np.cos(el) * np.sin(az)]) + np.array([0, 0, -0.6])
        cams.append(Camera.look_at(eye, (0.1, 0.1, -0.6) + rng.normal(0, 0.05, 3), (0, 1, 0), K, W, H))
    return cams


def raycast_visible(mesh, cam, tol):
    """Reference: a vertex is visible if the first hit of the ray camera->vertex is not nearer than it (by tol)."""
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    ray = RayMeshIntersector(mesh)
    c = cam.center
    d = mesh.vertices - c
    dist = np.linalg.norm(d, axis=1)
    d = d / dist[:, None]
    loc, idx, _ = ray.intersects_location(np.repeat(c[None], len(d), 0), d, multiple_hits=False)
    first = np.full(len(d), np.inf)
    first[idx] = np.linalg.norm(loc - c, axis=1)
    uv, z = cam.project(mesh.vertices)
    return (first >= dist - tol) & (z > 0) & cam.in_image(uv)


def test_zbuffer_matches_raycast_with_self_occlusion():
    pytest.importorskip("embreex")
    mesh = two_boxes()
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    eps = 0.02 * np.linalg.norm(np.ptp(V, axis=0))
    agree, occluded_by_other = [], 0
    for cam in ring_cameras(24):
        ours, _, _ = visible_vertices(cam, V, F, size=192, eps=eps)  # buffer at 0.6x the image
        ref = raycast_visible(mesh, cam, tol=eps)
        agree.append(np.mean(ours == ref))
        # vertices of the back box that face the camera yet are hidden (by the front box)
        facing = np.sum((cam.center - V) * mesh.vertex_normals, axis=1) > 0.3
        back = V[:, 2] < -0.8
        occluded_by_other += int(np.sum(back & facing & ~ref & ~ours))
    assert np.mean(agree) > 0.98, agree
    # single views may dip where a box face is seen edge-on (visibility is ill-posed there)
    assert min(agree) > 0.9, agree
    assert occluded_by_other > 100  # the scene really exercises occlusion


def test_back_faces_of_a_box_are_hidden():
    box = trimesh.creation.box(extents=(1, 1, 1)).subdivide().subdivide()
    V, F = np.asarray(box.vertices), np.asarray(box.faces)
    K = np.array([[200.0, 0, 80], [0, 200.0, 80], [0, 0, 1]])
    cam = Camera.look_at((0, 0, 5), (0, 0, 0), (0, 1, 0), K, 160, 160)
    vis, _, _ = visible_vertices(cam, V, F, size=160, eps=0.02)
    assert vis[V[:, 2] > 0.49].all()  # the face towards the camera
    assert not vis[V[:, 2] < -0.49].any()  # the face away from it
    # side-face vertices strictly behind the front face's outline are hidden too
    assert not vis[(V[:, 2] < 0.2) & (np.abs(V[:, 0]) < 0.49) & (np.abs(V[:, 1]) < 0.49)].any()


def test_behind_camera_and_outside_image_are_not_visible():
    V = np.array([[0, 0, -5.0], [0, 0, 5.0], [100.0, 0, 5.0]])
    F = np.array([[0, 1, 2]])
    cam = Camera.from_Rt(np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]]), np.eye(3), np.zeros(3), 100, 100)
    vis, _, z = visible_vertices(cam, V, F, size=64)
    assert z[0] < 0 and not vis[0]
    assert vis[1] and not vis[2]  # vertex 2 projects far right of the image


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6),
    st.lists(st.floats(2.0, 6.0), min_size=3, max_size=3),
    st.floats(60.0, 200.0),
)
def test_rasterized_depth_is_the_ray_plane_depth(xy, zs, f):
    """Every covered pixel's depth equals the depth where its centre ray meets the triangle's plane,
    and every pixel centre well inside the projected triangle is covered."""
    W = H = 48
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    P = np.column_stack([np.array(xy).reshape(3, 2) * np.array(zs)[:, None] * 0.4, zs])  # camera frame
    uvw = P @ K.T
    uv = uvw[:, :2] / uvw[:, 2:]
    zbuf = rasterize_depth(uv, P[:, 2], np.array([[0, 1, 2]]), W, H)
    n = np.cross(P[1] - P[0], P[2] - P[0])
    if np.linalg.norm(n) < 1e-3:
        return
    ys, xs = np.mgrid[0:H, 0:W]
    rays = np.stack([xs + 0.5, ys + 0.5, np.ones_like(xs, float)], -1) @ np.linalg.inv(K).T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (n @ P[0]) / (rays @ n)
    covered = np.isfinite(zbuf)
    np.testing.assert_allclose(zbuf[covered], (t * rays[..., 2])[covered], rtol=1e-6)
    from matplotlib.path import Path

    pts = np.column_stack([xs.ravel() + 0.5, ys.ravel() + 0.5])
    e1, e2 = uv[1] - uv[0], uv[2] - uv[0]
    area = abs(e1[0] * e2[1] - e1[1] * e2[0]) / 2
    if area > 4:
        inner = Path(uv).contains_points(pts, radius=-0.05) | Path(uv[::-1]).contains_points(pts, radius=-0.05)
        strictly_inside = inner.reshape(H, W) & Path(uv).contains_points(pts).reshape(H, W)
        assert covered[strictly_inside].all()


def test_render_depth_of_a_fronto_parallel_square_is_constant():
    V = np.array([[-1, -1, 3.0], [1, -1, 3.0], [1, 1, 3.0], [-1, 1, 3.0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    cam = Camera.from_Rt(np.array([[50.0, 0, 50], [0, 50.0, 50], [0, 0, 1]]), np.eye(3), np.zeros(3), 100, 100)
    depth, s = render_depth(cam, V, F, size=50)
    assert depth.shape == (50, 50) and s == 0.5
    # the square spans pixels [50 - 50/3, 50 + 50/3] of the full image -> [~8.3, ~16.7] of the buffer... centred
    inside = np.isfinite(depth)
    assert np.allclose(depth[inside], 3.0)
    assert 14 <= inside.sum(axis=1).max() <= 18  # ~33.3 full-res px wide / 2


def test_bad_mesh_is_reported():
    cam = Camera.from_Rt(np.eye(3) * [1, 1, 1] + np.diag([9, 9, 0]), np.eye(3), np.zeros(3), 10, 10)
    with pytest.raises(InputError, match="face indices"):
        visible_vertices(cam, np.zeros((3, 3)), np.array([[0, 1, 5]]))
    with pytest.raises(InputError, match=r"\(V, 3\)"):
        visible_vertices(cam, np.zeros((3, 2)), np.array([[0, 1, 2]]))
