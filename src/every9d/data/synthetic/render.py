"""Ray-cast rendering of a `Scene` with trimesh + Embree: RGB, z-depth and the object mask.

One primary ray per pixel centre (plus optional jittered extra rays for anti-aliasing the RGB),
Lambert shading with ambient light and hard shadows from one directional light. Depth is the
camera-frame z of the first hit, recomputed in float64 from the hit triangle's plane (Embree works
in float32), so depth and mesh agree to ~1e-9 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from every9d.data.synthetic.scene import Scene
from every9d.data.synthetic.shapes import shade_material
from every9d.errors import require
from every9d.geometry import Camera


@dataclass
class Frame:
    """A rendered frame: rgb (H, W, 3) float in [0, 1], depth (H, W) float64 z in metres (0 = no
    hit), instance (H, W) int16 index into `scene.instances` (-1 = background), mask (H, W) bool."""

    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    mask: np.ndarray


@dataclass
class _WorldMesh:
    vertices: np.ndarray  # (V, 3) float64 world
    faces: np.ndarray  # (F, 3)
    normals: np.ndarray  # (F, 3) unit, world
    face_instance: np.ndarray  # (F,)
    face_material: np.ndarray  # (F,) local material index of its instance
    intersector: object


def _world_mesh(scene: Scene, frame: int) -> _WorldMesh:
    moving = any(inst.moving for inst in scene.instances)
    key = frame if moving else "static"
    if key in scene._cache:
        return scene._cache[key]
    if moving:
        scene._cache.clear()  # frames are rendered in order; keep one
    trimesh = require("trimesh", "render", "the synthetic world renderer")
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    verts, faces, finst, fmat = [], [], [], []
    off = 0
    for k, inst in enumerate(scene.instances):
        T = inst.pose(frame)
        v = np.asarray(inst.mesh.vertices, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
        verts.append(v)
        faces.append(np.asarray(inst.mesh.faces) + off)
        finst.append(np.full(len(inst.mesh.faces), k, dtype=np.int32))
        fmat.append(np.asarray(inst.face_material, dtype=np.int32))
        off += len(v)
    V, F = np.vstack(verts), np.vstack(faces)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = n / np.where(norm > 0, norm, 1.0)
    mesh = trimesh.Trimesh(V, F, process=False)
    wm = _WorldMesh(V, F, n, np.concatenate(finst), np.concatenate(fmat), RayMeshIntersector(mesh))
    scene._cache[key] = wm
    return wm


def _cast(wm: _WorldMesh, origins: np.ndarray, dirs: np.ndarray):
    """First hits: (tri (N,) -1 = none, t (N,) ray parameter with hit = o + t d)."""
    tri = np.full(len(dirs), -1, dtype=np.int64)
    t = np.zeros(len(dirs))
    idx_tri, idx_ray = wm.intersector.intersects_id(origins, dirs, multiple_hits=False, return_locations=False)
    idx_tri, idx_ray = np.asarray(idx_tri, dtype=np.int64), np.asarray(idx_ray, dtype=np.int64)
    tri[idx_ray] = idx_tri
    hit = idx_ray
    n = wm.normals[idx_tri]
    v0 = wm.vertices[wm.faces[idx_tri, 0]]
    denom = np.einsum("ij,ij->i", n, dirs[hit])
    t[hit] = np.einsum("ij,ij->i", n, v0 - origins[hit]) / np.where(np.abs(denom) > 1e-15, denom, 1e-15)
    return tri, t


def _shade(
    scene: Scene, wm: _WorldMesh, frame: int, points: np.ndarray, tri: np.ndarray, dirs: np.ndarray
) -> np.ndarray:
    """Colours (N, 3) of hits at world `points` on triangles `tri` seen along `dirs`."""
    # group hits by (instance, material) once: contiguous slices instead of many boolean masks
    key = wm.face_instance[tri].astype(np.int64) * 65536 + wm.face_material[tri]
    order = np.argsort(key, kind="stable")
    skey = key[order]
    starts = np.flatnonzero(np.r_[True, skey[1:] != skey[:-1]])
    ends = np.r_[starts[1:], len(skey)]
    pts = points[order]
    col = np.empty((len(tri), 3))
    for a, b in zip(starts, ends):
        k, m = divmod(int(skey[a]), 65536)
        inst = scene.instances[k]
        T = inst.pose(frame)
        local = (pts[a:b] - T[:3, 3]) @ T[:3, :3]
        col[a:b] = shade_material(inst.materials[m], local, inst.grain)
    albedo = np.empty_like(col)
    albedo[order] = col
    n = wm.normals[tri]
    n = np.where((np.einsum("ij,ij->i", n, dirs) > 0)[:, None], -n, n)  # two-sided: face the viewer
    lam = np.clip(n @ scene.light_dir, 0.0, None)
    if scene.shadows:
        lit = lam > 0
        if lit.any():
            eps = 1e-4 * (1.0 + float(np.abs(points).max()))  # above float32 ray precision
            o = points[lit] + n[lit] * eps
            d = np.broadcast_to(scene.light_dir, o.shape).copy()
            blocked = wm.intersector.intersects_any(o, d)
            lam_l = lam[lit]
            lam_l[blocked] = 0.0
            lam[lit] = lam_l
    shade = scene.ambient + (1.0 - scene.ambient) * lam
    return np.clip(albedo * shade[:, None] * scene.light_color, 0.0, 1.0)


def render(scene: Scene, camera: Camera, frame: int = 0, supersample: int = 1) -> Frame:
    """Render `scene` (instances posed for `frame`) with `camera`.

    supersample: s > 1 adds s*s - 1 jittered rays per pixel for the RGB (depth, instance and mask
    always come from the pixel-centre ray).
    """
    wm = _world_mesh(scene, frame)
    W, H = camera.width, camera.height
    Kinv = np.linalg.inv(camera.K)
    Rwc = camera.R.T  # world_from_cam rotation
    origin = camera.center

    def rays(du: float, dv: float):
        u, v = np.meshgrid(np.arange(W) + du, np.arange(H) + dv)
        pix = np.stack([u.ravel(), v.ravel(), np.ones(W * H)], axis=1)
        d_cam = pix @ Kinv.T  # z component 1: the ray parameter is the z-depth
        return d_cam @ Rwc.T

    top, bottom = (np.asarray(c) for c in scene.background)
    bg = top[None, :] * (1 - np.linspace(0, 1, H))[:, None] + bottom[None, :] * np.linspace(0, 1, H)[:, None]
    bg = np.repeat(bg[:, None, :], W, axis=1).reshape(-1, 3)

    offsets = [(0.5, 0.5)]
    if supersample > 1:
        g = (np.arange(supersample) + 0.5) / supersample
        offsets += [(a, b) for a in g for b in g if not (abs(a - 0.5) < 1e-9 and abs(b - 0.5) < 1e-9)][
            : supersample * supersample - 1
        ]
    rgb_acc = np.zeros((W * H, 3))
    depth = inst = None
    for j, (du, dv) in enumerate(offsets):
        d = rays(du, dv)
        o = np.broadcast_to(origin, d.shape).copy()
        tri, t = _cast(wm, o, d)
        hit = tri >= 0
        col = bg.copy()
        if hit.any():
            col[hit] = _shade(scene, wm, frame, o[hit] + t[hit, None] * d[hit], tri[hit], d[hit])
        rgb_acc += col
        if j == 0:
            depth = np.where(hit, t, 0.0)
            inst = np.where(hit, wm.face_instance[np.maximum(tri, 0)], -1).astype(np.int16)
    rgb = (rgb_acc / len(offsets)).reshape(H, W, 3)
    inst = inst.reshape(H, W)
    in_mask = np.array([i.in_mask for i in scene.instances] + [False])
    return Frame(rgb=rgb, depth=depth.reshape(H, W), instance=inst, mask=in_mask[inst])
