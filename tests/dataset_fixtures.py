"""Tiny datasets written in the exact on-disk layouts of CO3Dv2, uCO3D and plain videos.

The cameras start as known OpenCV cameras and are written in PyTorch3D's convention with a
derivation from PyTorch3D's own definitions (independent of every9d.formats):

    camera coordinates   X_p3d = X_world @ R + T, with +x left, +y up, +z forward, so
                         X_p3d = diag(-1, -1, 1) @ X_cv  =>  R = R_cv.T @ F,  T = F @ t_cv;
    NDC projection       x_ndc = f_x * X_p3d / Z + p_x,   y_ndc = f_y * Y_p3d / Z + p_y;
    NDC -> pixels        u = W/2 - x_ndc * s_x,   v = H/2 - y_ndc * s_y   (pixel corners at integers),
                         s_x = s_y = min(W, H)/2 ("ndc_isotropic"), s = (W/2, H/2) ("ndc_norm_image_bounds").

Every frame shows a bright 3x3 dot where the known world point `DOT_WORLD` projects (computed
with the PyTorch3D formulas above), so a sign or transpose error in a loader moves the projection
away from the dot.
"""

from __future__ import annotations

import gzip
import json
import sqlite3
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

F = np.diag([-1.0, -1.0, 1.0])
W, H = 64, 48
DOT_WORLD = np.array([0.25, -0.15, 0.2])
K_CV = np.array([[52.0, 0.0, 27.5], [0.0, 55.0, 21.0], [0.0, 0.0, 1.0]])


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV R, t (X_cam = R X + t) of a camera at `eye` looking at `target`, `up` up in the image."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def orbit_cameras(
    n: int, radius: float = 1.6, height: float = 0.5, phase: float = 0.0
) -> list[tuple[np.ndarray, np.ndarray]]:
    angles = phase + np.linspace(0, 1.2, n)
    return [look_at((radius * np.cos(a), radius * np.sin(a), height)) for a in angles]


def to_pytorch3d(R_cv, t_cv, K, width, height, intrinsics_format="ndc_isotropic") -> dict:
    """PyTorch3D R, T, focal_length, principal_point of an OpenCV camera (see the module docstring)."""
    R = R_cv.T @ F
    T = F @ t_cv
    s = (
        np.full(2, min(width, height) / 2.0)
        if intrinsics_format == "ndc_isotropic"
        else np.array([width / 2.0, height / 2.0])
    )
    # u = W/2 - (f_x X_p/Z + p_x) s_x with X_p = -X_cv  =>  f_x = fx_px / s_x, p_x = (W/2 - cx) / s_x
    focal = np.array([K[0, 0], K[1, 1]]) / s
    pp = (np.array([width / 2.0, height / 2.0]) - K[:2, 2]) / s
    return {"R": R, "T": T, "focal_length": focal, "principal_point": pp, "intrinsics_format": intrinsics_format}


def project_pytorch3d(p3d: dict, X: np.ndarray, width: int, height: int) -> tuple[np.ndarray, float]:
    """Pixel (u, v) and camera depth of world point X with PyTorch3D's definitions only."""
    Xp = X @ p3d["R"] + p3d["T"]
    ndc = p3d["focal_length"] * Xp[:2] / Xp[2] + p3d["principal_point"]
    if p3d["intrinsics_format"] == "ndc_isotropic":
        s = np.full(2, min(width, height) / 2.0)
    else:
        s = np.array([width / 2.0, height / 2.0])
    return np.array([width / 2.0, height / 2.0]) - ndc * s, float(Xp[2])


def draw_frame(uv: np.ndarray, shade: int, width: int = W, height: int = H) -> np.ndarray:
    """A dark frame (background `shade`) with a white 3x3 dot centred on the pixel containing uv."""
    img = np.full((height, width, 3), shade, np.uint8)
    img[..., 1] = 40
    c, r = int(np.floor(uv[0])), int(np.floor(uv[1]))
    img[max(r - 1, 0) : r + 2, max(c - 1, 0) : c + 2] = 255
    return img


def dot_centre(img: np.ndarray) -> np.ndarray:
    """(u, v) centroid (pixel-corner convention) of the bright dot in a decoded frame."""
    g = img.astype(float).mean(axis=2) if img.ndim == 3 else img.astype(float)
    rows, cols = np.nonzero(g > 180)
    return np.array([cols.mean() + 0.5, rows.mean() + 0.5])


def mask_image(seed: int, width: int = W, height: int = H) -> np.ndarray:
    """uint8 P(fg) * 255 with many distinct values (0, 255 and gradations)."""
    yy, xx = np.mgrid[0:height, 0:width]
    m = np.clip(255 - 6 * np.hypot(xx - width / 2 - seed, yy - height / 2), 0, 255)
    return np.round(m).astype(np.uint8)


def depth_image(z_dot: float, uv: np.ndarray, seed: int, width: int = W, height: int = H) -> np.ndarray:
    """float32 depth: smooth background, the dot's pixels at the dot's camera depth."""
    rng = np.random.default_rng(seed)
    d = (1.0 + 0.5 * rng.random((height, width))).astype(np.float32)
    c, r = int(np.floor(uv[0])), int(np.floor(uv[1]))
    d[r, c] = z_dot
    d[0, 0] = 0.0  # unknown depth
    return d


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray, binary: bool = True) -> None:
    """A vertex-only PLY with x, y, z float and red, green, blue uchar."""
    header = (
        "ply\nformat {} 1.0\ncomment every9d test fixture\nelement vertex {}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    ).format("binary_little_endian" if binary else "ascii", len(points))
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        for p, c in zip(points, colors):
            if binary:
                f.write(struct.pack("<fffBBB", *map(float, p), *map(int, c)))
            else:
                f.write(("%.7g %.7g %.7g %d %d %d\n" % (*p, *c)).encode("ascii"))


def write_video(
    path: Path,
    frames: list[np.ndarray],
    fps=10,
    codec: str = "libx264",
    lossless: bool = False,
    gop: int = 4,
    pts=None,
    time_base=None,
    rotation: int | None = None,
    bframes: int | None = None,
) -> None:
    """Encode RGB frames with PyAV; lossless=True uses FFV1 with an RGB pixel format (for masks).

    `pts` (with `time_base`, a Fraction) gives each frame its own timestamp (variable frame rate);
    `rotation` writes a display-matrix rotation tag (counter-clockwise degrees, as phones do);
    `bframes` sets x264's B-frame count (None: x264's default)."""
    import fractions

    import av

    h, w = frames[0].shape[:2]
    container = av.open(str(path), mode="w")
    if lossless:
        stream = container.add_stream("ffv1", rate=fps)
        stream.pix_fmt = "bgr0"
    else:
        options = {"crf": "12"} if codec == "libx264" else {}
        if bframes is not None and codec == "libx264":
            options["bf"] = str(bframes)
        stream = container.add_stream(codec, rate=fps, options=options)
        stream.pix_fmt = "yuv420p"
    stream.width, stream.height = w, h
    stream.codec_context.gop_size = gop
    if pts is not None:
        tb = time_base or fractions.Fraction(1, 90000)
        stream.codec_context.time_base = tb
        stream.time_base = tb
    if rotation is not None:
        stream.set_display_rotation(rotation)
    for k, img in enumerate(frames):
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
        if pts is not None:
            frame.pts = int(pts[k])
            frame.time_base = tb
        for packet in stream.encode(frame):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
    container.close()


def pattern_frame(k: int, width: int = W, height: int = H) -> np.ndarray:
    """A textured frame unlike its neighbours: noise seeded by k plus a bar whose position encodes k
    (frames one apart differ by far more than codec noise)."""
    rng = np.random.default_rng(1000 + k)
    img = (rng.integers(0, 80, (height, width, 3)) + np.array([(37 * k) % 120, 60, 90])).astype(np.uint8)
    c = (5 * k) % (width - 6)
    img[4 : height - 4, c : c + 6] = 250
    return img


def _jgz(path: Path, obj) -> None:
    with gzip.open(path, "wb") as f:
        f.write(json.dumps(obj).encode("utf8"))


@dataclass
class FixtureSequence:
    video_id: str
    cameras_cv: list  # [(R, t)]
    p3d: list  # [dict]
    dot_uv: list  # [(u, v)] from the PyTorch3D formulas
    dot_z: list
    masks: list = field(default_factory=list)  # uint8
    depths: list = field(default_factory=list)  # float32 (what the loader must return)
    points: np.ndarray | None = None
    frame_numbers: list = field(default_factory=list)


def write_co3d(root: Path, n_frames: int = 5, spec=None) -> dict[str, FixtureSequence]:
    """A CO3Dv2 tree. `spec` maps category -> [(sequence_name, intrinsics_format), ...]."""
    spec = spec or {"hydrant": [("101_1_1", "ndc_isotropic"), ("102_2_2", "ndc_norm_image_bounds")]}
    out = {}
    for ci, (category, seqs) in enumerate(spec.items()):
        cat_dir = root / category
        cat_dir.mkdir(parents=True, exist_ok=True)
        frame_anns, seq_anns = [], []
        for si, (name, fmt) in enumerate(seqs):
            sdir = cat_dir / name
            for sub in ("images", "masks", "depths", "depth_masks"):
                (sdir / sub).mkdir(parents=True, exist_ok=True)
            cams = orbit_cameras(n_frames, phase=0.7 * si + ci)
            fs = FixtureSequence(f"{category}/{name}", cams, [], [], [])
            for k, (R, t) in enumerate(cams):
                fn = k + 1  # CO3Dv2 numbers frames from 1 in file names; any integers work
                p3d = to_pytorch3d(R, t, K_CV, W, H, fmt)
                uv, z = project_pytorch3d(p3d, DOT_WORLD, W, H)
                img = draw_frame(uv, shade=20 + 10 * k)
                rel = f"{category}/{name}"
                Image.fromarray(img).save(root / rel / "images" / f"frame{fn:06d}.jpg", quality=95)
                m = mask_image(k)
                Image.fromarray(m).save(root / rel / "masks" / f"frame{fn:06d}.png")
                scale_adj = 0.5 + 0.25 * k
                d = depth_image(z, uv, seed=100 * si + k)
                stored = (d / scale_adj).astype(np.float16)
                Image.fromarray(stored.view(np.uint16)).save(root / rel / "depths" / f"frame{fn:06d}.jpg.geometric.png")
                dm = (d > 0).astype(np.uint8) * 255
                dm[1, :] = 0  # a row the depth mask rejects
                Image.fromarray(dm).save(root / rel / "depth_masks" / f"frame{fn:06d}.png")
                fs.p3d.append(p3d)
                fs.dot_uv.append(uv)
                fs.dot_z.append(z)
                fs.masks.append(m)
                fs.depths.append(stored.astype(np.float32) * np.float32(scale_adj))
                fs.frame_numbers.append(fn)
                frame_anns.append(
                    {
                        "sequence_name": name,
                        "frame_number": fn,
                        "frame_timestamp": k / 10.0,
                        "image": {"path": f"{rel}/images/frame{fn:06d}.jpg", "size": [H, W]},
                        "depth": {
                            "path": f"{rel}/depths/frame{fn:06d}.jpg.geometric.png",
                            "scale_adjustment": scale_adj,
                            "mask_path": f"{rel}/depth_masks/frame{fn:06d}.png",
                        },
                        "mask": {"path": f"{rel}/masks/frame{fn:06d}.png", "mass": float(m.sum()) / 255.0},
                        "viewpoint": {
                            "R": p3d["R"].tolist(),
                            "T": p3d["T"].tolist(),
                            "focal_length": p3d["focal_length"].tolist(),
                            "principal_point": p3d["principal_point"].tolist(),
                            "intrinsics_format": fmt,
                        },
                        "meta": {},
                    }
                )
            pts = np.vstack([DOT_WORLD, np.random.default_rng(si).normal(size=(20, 3)) * 0.2]).astype(np.float32)
            cols = np.random.default_rng(si + 7).integers(0, 256, (len(pts), 3))
            write_ply(sdir / "pointcloud.ply", pts, cols, binary=True)
            fs.points = pts.astype(np.float64)
            seq_anns.append(
                {
                    "sequence_name": name,
                    "category": category,
                    "video": {"path": f"{category}/{name}/video.mp4", "length": 1.0},
                    "point_cloud": {
                        "path": f"{category}/{name}/pointcloud.ply",
                        "quality_score": 1.5,
                        "n_points": len(pts),
                    },
                    "viewpoint_quality_score": 2.5,
                }
            )
            out[fs.video_id] = fs
        _jgz(cat_dir / "frame_annotations.jgz", frame_anns)
        _jgz(cat_dir / "sequence_annotations.jgz", seq_anns)
    return out


# ------------------------------------------------------------------------------------------
# uCO3D

FRAME_COLUMNS = [
    "sequence_name TEXT",
    "frame_number INTEGER",
    "frame_timestamp FLOAT",
    "_image_path TEXT",
    "_image_size BLOB",
    "_depth_path TEXT",
    "_depth_scale_adjustment FLOAT",
    "_depth_mask_path TEXT",
    "_mask_path TEXT",
    "_mask_mass FLOAT",
    "_mask_bounding_box_xywh BLOB",
    "_viewpoint_R BLOB",
    "_viewpoint_T BLOB",
    "_viewpoint_focal_length BLOB",
    "_viewpoint_principal_point BLOB",
    "_viewpoint_colmap_distortion_coeffs BLOB",
    "_viewpoint_intrinsics_format TEXT",
]
SEQUENCE_COLUMNS = [
    "sequence_name TEXT",
    "category TEXT",
    "super_category TEXT",
    "_video_path TEXT",
    "_video_length FLOAT",
    "_mask_video_path TEXT",
    "_mask_video_length FLOAT",
    "_depth_video_path TEXT",
    "_depth_video_length FLOAT",
    "_sparse_point_cloud_path TEXT",
    "_sparse_point_cloud_n_points INTEGER",
    "_point_cloud_path TEXT",
    "_point_cloud_n_points INTEGER",
    "_segmented_point_cloud_path TEXT",
    "_segmented_point_cloud_n_points INTEGER",
    "_alignment_R BLOB",
    "_alignment_T BLOB",
    "_alignment_scale FLOAT",
]


def distort_pixel(uv: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Where a pinhole pixel `uv` of K lands with OpenCV's radial/tangential/thin-prism model
    (written out here, independent of every9d.data.undistort)."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = dist
    x, y = (uv[0] - K[0, 2]) / K[0, 0], (uv[1] - K[1, 2]) / K[1, 1]
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r2**2
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r2**2
    return np.array([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]])


def pack(values, code="f") -> bytes:
    """TupleTypeFactory's storage: the flattened values packed as float32 ('f') / int32 ('i')."""
    flat = np.asarray(values).reshape(-1)
    return struct.pack(f"<{len(flat)}{code}", *(float(v) if code == "f" else int(v) for v in flat))


def rotation_xyz(a, b, c) -> np.ndarray:
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    Rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    Rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


@dataclass
class UCO3DFixture(FixtureSequence):
    video_frames: list = field(default_factory=list)
    annotated_positions: list = field(default_factory=list)
    align_R: np.ndarray | None = None
    align_T: np.ndarray | None = None
    align_s: float = 1.0


def write_uco3d(
    root: Path,
    names=(("teddy_bear", "toy", "1-234-567"), ("car_(automobile)", "vehicle", "9-876-543")),
    n_video: int = 12,
    positions=(0, 3, 6, 8, 11),
    fps: int = 10,
    distortion=None,
    size: tuple[int, int] = (W, H),
    K=None,
    dot=DOT_WORLD,
) -> dict[str, UCO3DFixture]:
    """A uCO3D tree: metadata.sqlite, per-sequence rgb_video.mp4 / mask_video.mkv / depth_maps.h5 / plys.
    Only the video frames at `positions` are annotated; the others show a dot elsewhere.

    `distortion` (12 OpenCV coefficients) is stored as COLMAP's and applied to the dot: it is drawn
    where the distorted camera sees DOT_WORLD (OpenCV's model on K's numbers, as uCO3D treats them)."""
    import h5py

    root.mkdir(parents=True, exist_ok=True)
    con = sqlite3.connect(root / "metadata.sqlite")
    con.execute(f"CREATE TABLE frame_annots ({', '.join(FRAME_COLUMNS)}, PRIMARY KEY (sequence_name, frame_number))")
    con.execute(f"CREATE TABLE sequence_annots ({', '.join(SEQUENCE_COLUMNS)}, PRIMARY KEY (sequence_name))")
    out = {}
    for si, (category, super_category, name) in enumerate(names):
        rel = f"{super_category}/{category}/{name}"
        sdir = root / rel
        sdir.mkdir(parents=True)
        cams = orbit_cameras(len(positions), phase=0.5 + si)
        fs = UCO3DFixture(f"{category}/{name}", cams, [], [], [])
        fs.align_R = rotation_xyz(0.3, -0.2, 0.9 + si)
        fs.align_T = np.array([0.5, -0.25, 1.0])
        fs.align_s = 2.0
        w_img, h_img = size
        K_img = K_CV if K is None else np.asarray(K, float)
        dist = np.zeros(12) if distortion is None else np.asarray(distortion, float)
        video = [draw_frame(np.array([5.5, 5.5]), shade=90, width=w_img, height=h_img) for _ in range(n_video)]
        masks_video = [np.zeros((h_img, w_img, 3), np.uint8) for _ in range(n_video)]
        with h5py.File(sdir / "depth_maps.h5", "w") as h5:
            for k, (pos, (R, t)) in enumerate(zip(positions, cams)):
                p3d = to_pytorch3d(R, t, K_img, w_img, h_img, "ndc_isotropic")
                uv, z = project_pytorch3d(p3d, np.asarray(dot, float), w_img, h_img)
                video[pos] = draw_frame(distort_pixel(uv, K_img, dist), shade=20 + 8 * k, width=w_img, height=h_img)
                m = mask_image(k, w_img, h_img)
                masks_video[pos] = np.stack([m, 255 - m, np.full_like(m, 7)], axis=-1)  # the mask is channel 0
                adj = 0.5 + 0.1 * k
                d = depth_image(z, uv, seed=50 * si + k, width=w_img, height=h_img)
                h5.create_dataset(str(k + 1), data=(d / adj).astype(np.float32))
                fs.p3d.append(p3d)
                fs.dot_uv.append(uv)
                fs.dot_z.append(z)
                fs.masks.append(m)
                fs.depths.append((d / adj).astype(np.float32) * np.float32(adj))
                fs.frame_numbers.append(k)
                con.execute(
                    f"INSERT INTO frame_annots VALUES ({', '.join('?' * len(FRAME_COLUMNS))})",
                    (
                        name,
                        k,
                        pos / fps,
                        f"{rel}/frames/frame{k + 1:06d}.jpg",
                        pack([h_img, w_img], "i"),
                        f"{rel}/depths/frame{k + 1:06d}.png",
                        adj,
                        None,
                        f"{rel}/masks/frame{k + 1:06d}.png",
                        float(m.sum()) / 255,
                        pack([10, 10, 20, 20]),
                        pack(p3d["R"]),
                        pack(p3d["T"]),
                        pack(p3d["focal_length"]),
                        pack(p3d["principal_point"]),
                        pack(dist),
                        "ndc_isotropic",
                    ),
                )
        fs.video_frames = video
        fs.annotated_positions = list(positions)
        write_video(sdir / "rgb_video.mp4", video, fps=fps)
        write_video(sdir / "mask_video.mkv", masks_video, fps=fps, lossless=True)
        pts = np.vstack([DOT_WORLD, np.random.default_rng(si).normal(size=(15, 3)) * 0.2]).astype(np.float32)
        cols = np.random.default_rng(si + 3).integers(0, 256, (len(pts), 3))
        write_ply(sdir / "point_cloud.ply", pts, cols, binary=False)
        write_ply(sdir / "segmented_point_cloud.ply", pts[:5], cols[:5], binary=True)
        write_ply(sdir / "sparse_point_cloud.ply", pts[:3], cols[:3], binary=True)
        fs.points = pts.astype(np.float64)
        con.execute(
            f"INSERT INTO sequence_annots VALUES ({', '.join('?' * len(SEQUENCE_COLUMNS))})",
            (
                name,
                category,
                super_category,
                f"{rel}/rgb_video.mp4",
                n_video / fps,
                f"{rel}/mask_video.mkv",
                n_video / fps,
                f"{rel}/depth_maps.h5",
                n_video / fps,
                f"{rel}/sparse_point_cloud.ply",
                3,
                f"{rel}/point_cloud.ply",
                len(pts),
                f"{rel}/segmented_point_cloud.ply",
                5,
                pack(fs.align_R),
                pack(fs.align_T),
                fs.align_s,
            ),
        )
        out[fs.video_id] = fs
    con.commit()
    con.close()
    return out
