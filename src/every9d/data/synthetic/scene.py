"""Scenes of the synthetic world: an object on textured ground with clutter, and hand-held orbits.

World frame: +z up, the ground is the plane z = 0, the (first) object stands near the origin.
Every instance has a mesh in its own local frame and a world-from-local pose per frame (the same
pose for every frame unless it moves), so textures, evaluated in local coordinates, stick to it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from every9d.data.synthetic.families import ObjectModel, _hsv, _rand_color, _seed, _u
from every9d.data.synthetic.shapes import Material, box, cylinder, ellipsoid, rot
from every9d.geometry import Camera


@dataclass
class Instance:
    """One rigid thing in the scene.

    Attributes:
        name: "object", "object2", "ground" or "clutter<k>".
        mesh: trimesh.Trimesh in the local frame (metres).
        face_material: (F,) index into `materials`.
        materials: materials evaluated at local-frame points.
        grain: default grain period (metres) for materials without their own.
        in_mask: whether the instance belongs to the rendered object mask.
        poses: (F, 4, 4) world_from_local per frame, or (4, 4) when static.
    """

    name: str
    mesh: object
    face_material: np.ndarray
    materials: list[Material]
    grain: float
    in_mask: bool
    poses: np.ndarray

    def pose(self, frame: int) -> np.ndarray:
        return self.poses if self.poses.ndim == 2 else self.poses[frame]

    @property
    def moving(self) -> bool:
        return self.poses.ndim == 3 and not np.allclose(self.poses, self.poses[:1])


@dataclass
class Scene:
    """Instances plus lighting: a directional light `light_dir` (3,) (toward the light), ambient
    level, and a vertical background gradient (top, bottom colours) where rays hit nothing."""

    instances: list[Instance]
    light_dir: np.ndarray
    ambient: float
    light_color: np.ndarray
    background: tuple[tuple[float, float, float], tuple[float, float, float]]
    shadows: bool = True
    _cache: dict = field(default_factory=dict, repr=False)


def pose_matrix(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def resting_pose(obj: ObjectModel, yaw: float, xy=(0.0, 0.0)) -> np.ndarray:
    """world_from_obj (4, 4) putting `obj` on the ground (lowest vertex at z = 0), turned by `yaw`."""
    R = rot("z", np.degrees(yaw)) @ obj.rest_rotation
    v = obj.mesh.vertices @ R.T
    return pose_matrix(R, (xy[0], xy[1], -v[:, 2].min()))


def footprint_radius(obj: ObjectModel, pose: np.ndarray) -> float:
    v = obj.mesh.vertices @ pose[:3, :3].T
    return float(np.linalg.norm(v[:, :2], axis=1).max())


def make_ground(rng, size: float, half: float) -> Instance:
    """A textured square of half-width `half`; `size` (metres) is the object's size, which sets the
    pattern scale (table top, parquet, tiles or cloth)."""
    style = str(rng.choice(["wood", "tiles", "cloth", "stone"]))
    if style == "wood":
        c = _hsv(_u(rng, 0.05, 0.11), _u(rng, 0.3, 0.7), _u(rng, 0.35, 0.75))
        m = Material(
            c,
            "wood",
            tuple(0.6 * x for x in c),
            scale=size * _u(rng, 0.08, 0.2),
            axis=(1.0, 0.0, 0.0),
            contrast=0.25,
            seed=_seed(rng),
        )
    elif style == "tiles":
        c = _hsv(rng.uniform(), _u(rng, 0.0, 0.4), _u(rng, 0.5, 0.9))
        m = Material(
            c, "grid", tuple(0.45 * x for x in c), scale=size * _u(rng, 0.3, 0.7), contrast=0.3, seed=_seed(rng)
        )
    elif style == "cloth":
        c = _rand_color(rng, v=(0.4, 0.9))
        m = Material(
            c, "checker", tuple(0.7 * x for x in c), scale=size * _u(rng, 0.08, 0.2), contrast=0.3, seed=_seed(rng)
        )
    else:
        c = _hsv(_u(rng, 0.0, 0.15), _u(rng, 0.0, 0.3), _u(rng, 0.35, 0.75))
        m = Material(c, "noise", scale=size * _u(rng, 0.1, 0.3), contrast=0.35, seed=_seed(rng))
    import trimesh

    v = np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]])
    mesh = trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)
    return Instance("ground", mesh, np.zeros(len(mesh.faces), dtype=np.int32), [m], size / 45.0, False, np.eye(4))


def make_clutter(rng, k: int, size: float, height_cap: float, keep_out: float, others: list) -> Instance | None:
    """A small primitive on the ground at distance > keep_out from the origin, clear of `others`
    ((x, y, r) discs), or None if no free spot was found."""
    s = size * _u(rng, 0.12, 0.3)
    h = min(s * _u(rng, 0.6, 2.0), height_cap)
    kind = str(rng.choice(["box", "cylinder", "sphere"]))
    if kind == "box":
        mesh = box((s, s * _u(rng, 0.5, 1.0), h), (0, 0, h / 2))
    elif kind == "cylinder":
        mesh = cylinder(s / 2, (0, 0, 0), (0, 0, h), sections=18)
    else:
        r = min(s, h) / 2
        mesh = ellipsoid((r, r, r), (0, 0, r), subdivisions=2)
    rad = float(np.linalg.norm(mesh.vertices[:, :2], axis=1).max())
    c = _rand_color(rng)
    m = Material(
        c,
        str(rng.choice(["noise", "stripes", "checker", "speckle", "dots"])),
        tuple(0.5 * x for x in c),
        scale=s * _u(rng, 0.15, 0.4),
        axis=(0.0, 0.0, 1.0),
        contrast=0.3,
        seed=_seed(rng),
    )
    for _ in range(20):
        rho = keep_out + rad + size * _u(rng, 0.05, 0.6)
        th = rng.uniform(0, 2 * np.pi)
        x, y = rho * np.cos(th), rho * np.sin(th)
        if all(np.hypot(x - ox, y - oy) > rad + orad for ox, oy, orad in others):
            others.append((x, y, rad))
            pose = pose_matrix(rot("z", _u(rng, 0, 360)), (x, y, 0.0))
            return Instance(f"clutter{k}", mesh, np.zeros(len(mesh.faces), dtype=np.int32), [m], s / 30.0, False, pose)
    return None


def object_instance(obj: ObjectModel, name: str, poses: np.ndarray) -> Instance:
    grain = float(obj.extent.max() / 45.0)
    return Instance(name, obj.mesh, obj.face_material, obj.materials, grain, True, poses)


@dataclass(frozen=True)
class OrbitConfig:
    """Hand-held orbit parameters (angles in degrees, fractions of the image)."""

    elevation: tuple[float, float] = (10.0, 60.0)
    elevation_wobble: float = 8.0
    coverage_full: tuple[float, float] = (340.0, 380.0)
    coverage_partial: tuple[float, float] = (180.0, 270.0)
    partial_probability: float = 0.25
    fill: tuple[float, float] = (0.5, 0.75)  # object diameter / image size
    focal: tuple[float, float] = (1.0, 1.4)  # focal length / image size
    roll_jitter: float = 3.0
    position_jitter: float = 0.025  # fraction of the camera distance
    target_jitter: float = 0.04  # fraction of the object radius


def _smooth_noise(rng, n: int, dims: int, n_waves: int = 3) -> np.ndarray:
    """(n, dims) smooth zero-mean noise of unit-ish amplitude: a few random low-frequency sinusoids."""
    t = np.linspace(0, 1, n)[:, None]
    out = np.zeros((n, dims))
    for _ in range(n_waves):
        f = rng.uniform(0.5, 3.0, size=dims)
        ph = rng.uniform(0, 2 * np.pi, size=dims)
        out += np.sin(2 * np.pi * f * t + ph) / n_waves
    return out


def orbit_cameras(
    rng, center, radius: float, n_frames: int, width: int, height: int, cfg: OrbitConfig = OrbitConfig()
) -> tuple[list[Camera], dict]:
    """Cameras of a hand-held orbit around `center` (3,) for an object of bounding radius `radius`.

    Returns the cameras (OpenCV cam_from_world) and a summary (coverage, elevation, distance).
    """
    center = np.asarray(center, dtype=np.float64)
    f = max(width, height) * _u(rng, *cfg.focal)
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    fill = _u(rng, *cfg.fill)
    half_angle = np.arctan(fill * 0.5 * min(width, height) / f)
    dist0 = radius / np.sin(half_angle)
    partial = bool(rng.uniform() < cfg.partial_probability)
    span = np.radians(_u(rng, *(cfg.coverage_partial if partial else cfg.coverage_full)))
    direction = 1.0 if rng.uniform() < 0.5 else -1.0
    az0 = rng.uniform(0, 2 * np.pi)
    el0 = np.radians(_u(rng, *cfg.elevation))
    t = np.arange(n_frames) / max(n_frames - 1, 1)
    speed_wobble = _u(rng, 0.0, 0.08)
    az = az0 + direction * span * (t + speed_wobble * np.sin(2 * np.pi * t))
    noise = _smooth_noise(rng, n_frames, 8)
    el = np.clip(el0 + np.radians(cfg.elevation_wobble) * noise[:, 0], np.radians(5.0), np.radians(75.0))
    dist = dist0 * (1.0 + 0.1 * noise[:, 1])
    cams = []
    for i in range(n_frames):
        eye = center + dist[i] * np.array([np.cos(el[i]) * np.cos(az[i]), np.cos(el[i]) * np.sin(az[i]), np.sin(el[i])])
        eye = eye + cfg.position_jitter * dist[i] * noise[i, 2:5]
        eye[2] = max(eye[2], 0.02 * radius + 1e-3)
        target = center + cfg.target_jitter * radius * np.array([noise[i, 5], noise[i, 6], noise[i, 5] * noise[i, 6]])
        cam = Camera.look_at(eye, target, (0.0, 0.0, 1.0), K, width, height)
        roll = np.radians(cfg.roll_jitter) * noise[i, 7]
        Rr = rot("z", np.degrees(roll))  # about the optical axis (camera z)
        cams.append(Camera.from_Rt(K, Rr @ cam.R, Rr @ cam.t, width, height))
    summary = {
        "coverage_deg": float(np.degrees(span)),
        "partial": partial,
        "elevation_deg": float(np.degrees(el0)),
        "distance": float(dist0),
        "focal": float(f),
    }
    return cams, summary


def make_scene(rng, objects: list[Instance], size: float, height: float, keep_out: float) -> Scene:
    """Ground + clutter around `objects`. `size`: object size (m); `height`: object height (m);
    `keep_out`: radius around the origin that clutter must avoid."""
    ground = make_ground(rng, size, half=max(12.0 * size, 3.0))
    others: list = []
    clutter = []
    for k in range(int(rng.integers(2, 5))):
        inst = make_clutter(rng, k, size, height_cap=max(0.55 * height, 0.2 * size), keep_out=keep_out, others=others)
        if inst is not None:
            clutter.append(inst)
    el, az = np.radians(_u(rng, 35, 75)), rng.uniform(0, 2 * np.pi)
    light = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    warm = _u(rng, -0.08, 0.08)
    top = _hsv(_u(rng, 0.5, 0.65), _u(rng, 0.05, 0.3), _u(rng, 0.7, 0.95))
    bottom = tuple(0.8 * c for c in top)
    return Scene(
        instances=objects + [ground] + clutter,
        light_dir=light,
        ambient=_u(rng, 0.35, 0.5),
        light_color=np.array([1.0 + warm, 1.0, 1.0 - warm]),
        background=(top, bottom),
    )
