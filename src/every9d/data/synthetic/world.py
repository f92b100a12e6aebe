"""Generate a synthetic world: object-centric videos with exact ground-truth 9D poses.

`generate_world(out, SynthConfig)` writes the layout described in docs/data-layout.md and returns
the video ids. Each video is generated from its own seed, derived from (config.seed, video index),
so videos are independent: they can be generated in parallel processes and the bytes written for
a video depend only on the config.
"""

from __future__ import annotations

import io
import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from every9d.data.synthetic.families import CATEGORIES, ObjectModel, make_object
from every9d.data.synthetic.scene import (
    OrbitConfig,
    Scene,
    footprint_radius,
    make_scene,
    object_instance,
    orbit_cameras,
    pose_matrix,
    resting_pose,
)
from every9d.data.synthetic.shapes import rot
from every9d.errors import InputError
from every9d.geometry import Camera, Similarity

FORMAT_NAME = "every9d-synthetic"
FORMAT_VERSION = 1
BAD_KINDS = ("multiple_objects", "moving_object", "heavy_noise")
IMAGE_FORMATS = ("jpg", "png")


@dataclass(frozen=True)
class SynthConfig:
    """What to generate.

    Attributes:
        categories: LVIS category names (keys of `families.FAMILIES`), in output order.
        videos_per_category: videos per category (video ids `<category_slug>_<NNN>`).
        frames: frames per video.
        size: image width = height in pixels.
        seed: world seed; video i uses the seed sequence (seed, i).
        n_bad: number of deliberately bad videos (cycling over BAD_KINDS), chosen at random.
        workers: processes generating videos in parallel (1 = in this process).
        supersample: s > 1 anti-aliases the RGB with s*s rays per pixel.
        image_format: "jpg" (quality `jpeg_quality`) or "png".
        shadows: cast shadows from the directional light.
        clutter: put a few small objects around the object.
        orbit: camera orbit parameters.
        overwrite: replace an existing world in `out` (only if it holds a world.json).
        progress: show a tqdm progress bar.
    """

    categories: tuple[str, ...] = CATEGORIES
    videos_per_category: int = 2
    frames: int = 32
    size: int = 192
    seed: int = 0
    n_bad: int = 3
    workers: int = 1
    supersample: int = 1
    image_format: str = "jpg"
    jpeg_quality: int = 92
    shadows: bool = True
    clutter: bool = True
    orbit: OrbitConfig = field(default_factory=OrbitConfig)
    overwrite: bool = False
    progress: bool = True

    def validate(self) -> None:
        unknown = [c for c in self.categories if c not in CATEGORIES]
        if unknown:
            raise InputError(f"SynthConfig.categories: unknown {unknown}; expected names from {list(CATEGORIES)}")
        if len(set(self.categories)) != len(self.categories) or not self.categories:
            raise InputError(f"SynthConfig.categories: expected distinct names, got {list(self.categories)}")
        for name, lo in (("videos_per_category", 1), ("frames", 2), ("size", 16), ("workers", 1), ("supersample", 1)):
            if int(getattr(self, name)) < lo:
                raise InputError(f"SynthConfig.{name}: expected an integer >= {lo}, got {getattr(self, name)}")
        total = len(self.categories) * self.videos_per_category
        if not 0 <= self.n_bad <= total:
            raise InputError(f"SynthConfig.n_bad: expected 0..{total} (the number of videos), got {self.n_bad}")
        if self.image_format not in IMAGE_FORMATS:
            raise InputError(f"SynthConfig.image_format: expected one of {IMAGE_FORMATS}, got {self.image_format!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["categories"] = list(self.categories)
        for k in ("overwrite", "progress", "workers"):  # do not change the bytes of a world
            d.pop(k)
        return d


@dataclass(frozen=True)
class VideoSpec:
    index: int
    video_id: str
    category: str
    bad: str | None


def category_slug(category: str) -> str:
    return category.replace(" ", "_")


def plan_videos(config: SynthConfig) -> list[VideoSpec]:
    """Video ids, categories and bad flags, in output order (deterministic for the config)."""
    specs = [(c, k) for c in config.categories for k in range(config.videos_per_category)]
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 0xBAD]))
    bad_idx = sorted(rng.choice(len(specs), size=config.n_bad, replace=False).tolist()) if config.n_bad else []
    reason = {i: BAD_KINDS[j % len(BAD_KINDS)] for j, i in enumerate(bad_idx)}
    return [VideoSpec(i, f"{category_slug(c)}_{k:03d}", c, reason.get(i)) for i, (c, k) in enumerate(specs)]


def video_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, index]))


# ----------------------------------------------------------------------------------------------
# One video


def _moving_poses(rng, obj: ObjectModel, pose0: np.ndarray, n: int) -> np.ndarray:
    """(n, 4, 4) poses: still, then a slide + yaw turn over the middle third, then still."""
    r = footprint_radius(obj, pose0)
    ang = rng.uniform(0, 2 * np.pi)
    shift = rng.uniform(0.5, 0.9) * r * np.array([np.cos(ang), np.sin(ang), 0.0])
    dyaw = np.radians(rng.uniform(35, 90)) * rng.choice([-1, 1])
    t = np.clip((np.arange(n) / max(n - 1, 1) - 1 / 3) * 3, 0, 1)
    s = t * t * (3 - 2 * t)
    out = np.empty((n, 4, 4))
    for i in range(n):
        Rz = rot("z", np.degrees(dyaw * s[i]))
        out[i] = pose_matrix(Rz @ pose0[:3, :3], pose0[:3, 3] + s[i] * shift)
    return out


def _corrupt(rng, rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray):
    """Heavy noise: strong pixel noise and colour cast, noisy depth with dropouts, noisy mask."""
    H, W = mask.shape
    rgb = rgb + rng.normal(0, 0.2, rgb.shape) + rng.normal(0, 0.08, 3)
    depth = depth * (1 + rng.normal(0, 0.08, depth.shape))
    depth[rng.uniform(size=depth.shape) < 0.2] = 0.0
    m = mask.copy()
    flip = rng.uniform(size=m.shape) < 0.1
    m[flip] = ~m[flip]
    for _ in range(int(rng.integers(2, 5))):  # blobs added or cut out
        cy, cx, r = rng.integers(0, H), rng.integers(0, W), rng.integers(H // 20 + 1, H // 6 + 2)
        yy, xx = np.ogrid[:H, :W]
        m[(yy - cy) ** 2 + (xx - cx) ** 2 < r * r] = bool(rng.uniform() < 0.5)
    return np.clip(rgb, 0, 1), np.maximum(depth, 0.0), m


def _png_bytes(array: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def _image_bytes(rgb: np.ndarray, fmt: str, quality: int) -> bytes:
    from PIL import Image

    u8 = np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    if fmt == "png":
        return _png_bytes(u8)
    buf = io.BytesIO()
    Image.fromarray(u8).save(buf, format="JPEG", quality=quality, subsampling=0)
    return buf.getvalue()


def _depth_scale(cameras: list[Camera], scene: Scene) -> float:
    """Units per metre of the 16-bit depth PNGs: the largest power of ten that keeps the farthest
    visible ground point below 65535."""
    ground = next(i for i in scene.instances if i.name == "ground")
    half = float(np.abs(ground.mesh.vertices).max())
    far = max(np.linalg.norm(c.center) for c in cameras) + half * np.sqrt(2) + 1.0
    return float(10.0 ** np.floor(np.log10(65535.0 / far)))


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, face_material: np.ndarray | None = None) -> None:
    """Binary little-endian PLY with float64 vertices (exact ground truth, unlike float32 exporters)
    and, optionally, an int32 `material` per face."""
    V = np.ascontiguousarray(vertices, dtype="<f8")
    F = np.asarray(faces, dtype=np.int64)
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment every9d synthetic object, canonical frame (+x LEFT, +y BACK, +z TOP), metres",
        f"element vertex {len(V)}",
        "property double x",
        "property double y",
        "property double z",
        f"element face {len(F)}",
        "property list uchar int vertex_indices",
    ]
    fields = [("n", "u1"), ("idx", "<i4", (3,))]
    if face_material is not None:
        header.append("property int material")
        fields.append(("material", "<i4"))
    header.append("end_header")
    rec = np.zeros(len(F), dtype=fields)
    rec["n"], rec["idx"] = 3, F
    if face_material is not None:
        rec["material"] = face_material
    path.write_bytes(("\n".join(header) + "\n").encode() + V.tobytes() + rec.tobytes())


def _rigid(T: np.ndarray, dst="world", src="obj") -> Similarity:
    return Similarity(R=T[:3, :3], t=T[:3, 3], dst=dst, src=src)


def _round(x, nd: int = 9):
    return np.round(np.asarray(x, dtype=np.float64), nd).tolist()


def generate_video(
    out: Path, spec: VideoSpec, config: SynthConfig, obj: ObjectModel | None = None, pose0: np.ndarray | None = None
) -> tuple[dict, list[dict]]:
    """Render and write one video. Returns (its world.json entry, its ground-truth JSONL records).

    `obj` and `pose0` (world_from_obj on the ground) replace the category's procedural object and its
    resting pose: a set of real meshes is rendered by the same code (benchmarks/real_meshes.py).
    """
    from every9d.data.synthetic.render import render

    rng = video_rng(config.seed, spec.index)
    obj = make_object(spec.category, rng) if obj is None else obj
    yaw = rng.uniform(0, 2 * np.pi)  # drawn either way: the video's later draws stay where they were
    pose0 = resting_pose(obj, yaw) if pose0 is None else pose0
    n = config.frames
    poses = np.broadcast_to(pose0, (n, 4, 4)).copy()
    center, radius = pose0[:3, 3].copy(), 0.5 * float(np.linalg.norm(obj.extent))
    keep_out = footprint_radius(obj, pose0)
    extra: dict = {}
    instances = []
    if spec.bad == "multiple_objects":
        obj2 = make_object(spec.category, rng)
        r1, r2 = keep_out, footprint_radius(obj2, resting_pose(obj2, 0.0))
        ang = rng.uniform(0, 2 * np.pi)
        gap = (r1 + r2) * rng.uniform(1.25, 1.6)
        pose2 = resting_pose(obj2, rng.uniform(0, 2 * np.pi), xy=(gap * np.cos(ang), gap * np.sin(ang)))
        instances.append(object_instance(obj2, "object2", pose2))
        r2_full = 0.5 * float(np.linalg.norm(obj2.extent))
        center = 0.5 * (pose0[:3, 3] + pose2[:3, 3])
        radius = 0.5 * float(np.linalg.norm(pose2[:3, 3] - pose0[:3, 3])) + max(radius, r2_full)
        keep_out = gap + r2
        extra["second_object"] = {
            "category": spec.category,
            "world_from_obj": _rigid(pose2).to_dict(),
            "extent": _round(obj2.extent),
        }
    elif spec.bad == "moving_object":
        poses = _moving_poses(rng, obj, pose0, n)
        keep_out = keep_out * 2.0
    main = object_instance(obj, "object", poses if spec.bad == "moving_object" else pose0)
    size = float(np.linalg.norm(obj.extent))
    height = float(np.ptp((obj.mesh.vertices @ pose0[:3, :3].T)[:, 2]))
    scene = make_scene(rng, [main] + instances, size, height, keep_out)
    if not config.clutter:
        scene.instances = [i for i in scene.instances if not i.name.startswith("clutter")]
    scene.shadows = config.shadows
    cams, orbit = orbit_cameras(rng, center, radius, n, config.size, config.size, config.orbit)
    depth_scale = _depth_scale(cams, scene)

    vdir = out / spec.video_id
    for sub in ("images", "masks", "depth"):
        (vdir / sub).mkdir(parents=True, exist_ok=True)
    ext = config.image_format
    frames_json, gt = [], []
    for i, cam in enumerate(cams):
        fr = render(scene, cam, i, supersample=config.supersample)
        rgb, depth, mask = fr.rgb, fr.depth, fr.mask
        if spec.bad == "heavy_noise":
            rgb, depth, mask = _corrupt(rng, rgb, depth, mask)
        name = f"{i:06d}"
        (vdir / "images" / f"{name}.{ext}").write_bytes(_image_bytes(rgb, ext, config.jpeg_quality))
        (vdir / "masks" / f"{name}.png").write_bytes(_png_bytes(np.where(mask, 255, 0).astype(np.uint8)))
        d16 = np.round(depth * depth_scale)
        d16[(d16 > 65535) | (d16 < 0)] = 0
        (vdir / "depth" / f"{name}.png").write_bytes(_png_bytes(d16.astype(np.uint16)))
        frames_json.append(
            {
                "frame_number": i,
                "image": f"images/{name}.{ext}",
                "mask": f"masks/{name}.png",
                "depth": f"depth/{name}.png",
                "K": _round(cam.K),
                "R": _round(cam.R, 12),
                "t": _round(cam.t, 12),
            }
        )
        cam_from_obj = cam.cam_from_world @ _rigid(poses[i])
        gt.append(
            {
                "image_id": f"{spec.video_id}/{i}",
                "category": spec.category,
                "R": _round(cam_from_obj.R, 12),
                "t": _round(cam_from_obj.t, 12),
                "extent": _round(obj.extent, 12),
            }
        )
    cameras = {
        "video_id": spec.video_id,
        "width": config.size,
        "height": config.size,
        "depth_scale": depth_scale,
        "frames": frames_json,
    }
    obj_json = {
        "video_id": spec.video_id,
        "category": spec.category,
        "world_from_obj": {"R": _round(pose0[:3, :3], 12), "t": _round(pose0[:3, 3], 12)},
        "extent": _round(obj.extent, 12),
        "mesh": "object.ply",
        "params": {
            k: (_round(v, 6) if isinstance(v, (float, tuple, np.ndarray)) else v) for k, v in obj.params.items()
        },
        "orbit": {k: (_round(v, 6) if isinstance(v, float) else v) for k, v in orbit.items()},
        "clutter": sum(i.name.startswith("clutter") for i in scene.instances),
    }
    if spec.bad is not None:
        obj_json["bad"] = spec.bad
    if spec.bad == "moving_object":
        obj_json["world_from_obj_per_frame"] = [{"R": _round(p[:3, :3], 12), "t": _round(p[:3, 3], 12)} for p in poses]
    obj_json.update(extra)
    (vdir / "cameras.json").write_text(json.dumps(cameras, indent=1))
    (vdir / "object.json").write_text(json.dumps(obj_json, indent=1))
    write_ply(vdir / "object.ply", obj.mesh.vertices, obj.mesh.faces, obj.face_material)
    entry = {"video_id": spec.video_id, "category": spec.category, "n_frames": n}
    if spec.bad is not None:
        entry["bad"] = spec.bad
    return entry, gt


def _generate_one(args):
    out, spec, config = args
    return spec.index, generate_video(Path(out), spec, config)


def _prepare_out(out: Path, config: SynthConfig) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"synthetic world: output {out} exists and is not a folder")
    if out.exists() and any(out.iterdir()):
        if not config.overwrite:
            raise InputError(
                f"synthetic world: output folder {out} is not empty (pass overwrite=True / --overwrite to replace a world)"
            )
        if not (out / "world.json").is_file():
            raise InputError(
                f"synthetic world: refusing to overwrite {out}: it holds no world.json, so it is not a synthetic world"
            )
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def generate_world(out: Path, config: SynthConfig = SynthConfig()) -> list[str]:
    """Write a synthetic world to `out` (see docs/data-layout.md); returns the video ids in order."""
    from tqdm import tqdm

    config.validate()
    out = Path(out)
    _prepare_out(out, config)
    specs = plan_videos(config)
    results: dict[int, tuple[dict, list[dict]]] = {}
    bar = tqdm(total=len(specs), desc="synth", unit="video", disable=not config.progress)
    if config.workers > 1 and len(specs) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=min(config.workers, len(specs)), mp_context=mp.get_context("spawn")) as ex:
            futures = [ex.submit(_generate_one, (str(out), s, config)) for s in specs]
            for fut in as_completed(futures):
                idx, res = fut.result()
                results[idx] = res
                bar.update(1)
    else:
        for s in specs:
            results[s.index] = generate_video(out, s, config)
            bar.update(1)
    bar.close()
    write_world_index(out, config, [results[s.index] for s in specs])
    return [s.video_id for s in specs]


def write_world_index(out: Path, config: SynthConfig, videos: list[tuple[dict, list[dict]]]) -> None:
    """world.json and gt.jsonl of the videos `generate_video` wrote to `out`, in output order."""
    with open(out / "gt.jsonl", "w") as f:
        for _, records in videos:
            for rec in records:
                f.write(json.dumps(rec) + "\n")
    world = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "config": config.to_dict(),
        "conventions": "OpenCV cam_from_world; object frame +x LEFT, +y BACK, +z TOP, origin at the box centre; metres",
        "videos": [entry for entry, _ in videos],
    }
    (out / "world.json").write_text(json.dumps(world, indent=1))
