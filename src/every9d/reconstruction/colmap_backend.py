"""The `colmap` backend: SIFT + matching + incremental mapping with pycolmap, densified with depth.

Frames are written to a temporary folder in video order; features are matched exhaustively for
short videos, otherwise along an explicit pair list (each frame with the next `overlap` frames, and
the last `loop_frames` with the first ones to close the orbit). The largest model is converted to
every9d cameras: COLMAP's `cam_from_world` is already the OpenCV convention (x right, y down, z
forward; X_cam = R X_world + t) and its pixel origin is the top-left corner of the top-left pixel,
as ours. Object candidates are the triangulated points plus, when `densify_with_depth`, depth maps
(the sequence's, scaled to the SfM frame by a robust fit, or monocular depth aligned per frame)
unprojected inside the masks.

A clip whose model maps too few of its frames (`min_registered_fraction`) is mapped once more on frames
enlarged for SIFT (`retry_sift_min_size`), and the model that maps more frames is kept.

The video's other frames (`rest`, every `register_every`-th of them) are then registered to the finished
model, as COLMAP's mapper registers a next image but without changing the model: their SIFT features
are matched with the nearest sampled frames in the model, the matched keypoints that carry a 3D point
give 2D-3D correspondences, and an absolute pose is estimated (LO-RANSAC, then refined with the model's
intrinsics fixed). They pose the frames only; the cloud, masks and features stay the sample's.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from every9d.data.sequence import Sequence
from every9d.errors import require
from every9d.geometry import Camera
from every9d.reconstruction.backends import BackendResult, ReconstructionFailed
from every9d.reconstruction.config import ColmapConfig, ReconstructionConfig
from every9d.reconstruction.masking import unproject_depth


def pair_list(n: int, overlap: int, loop_frames: int) -> list[tuple[int, int]]:
    """Frame pairs (i < j): sequential neighbours within `overlap` plus last-vs-first loop pairs."""
    pairs = {(i, j) for i in range(n) for j in range(i + 1, min(n, i + overlap + 1))}
    L = min(loop_frames, n // 2)
    pairs |= {(j, i) if j < i else (i, j) for i in range(n - L, n) for j in range(L) if i != j}
    return sorted(pairs)


def _shared_intrinsics(seq: Sequence) -> bool:
    if seq.cameras is None:
        return True  # one video, one camera
    K0 = seq.cameras[0].K
    return all(
        np.allclose(c.K, K0) and (c.width, c.height) == (seq.cameras[0].width, seq.cameras[0].height)
        for c in seq.cameras
    )


@dataclass(frozen=True)
class Registered:
    """Frames of `rest` registered to a finished model: positions into `rest`, their cameras, and what
    the attempt found (JSON-serialisable: tried, registered, the frame numbers left without a camera,
    the median inlier count)."""

    positions: np.ndarray
    cameras: list[Camera]
    stats: dict


def run_colmap(seq: Sequence, cfg: ColmapConfig, seed: int = 0, rest: Sequence | None = None):
    """pycolmap SfM on the frames of `seq`, then `rest` registered to it (`ColmapConfig.register_every`);
    returns (largest pycolmap.Reconstruction, image names, Registered or None, the frames' SIFT enlargement
    `sift_factor`: the model's cameras and keypoints are in the enlarged frames' pixels)."""
    pycolmap = require("pycolmap", "sfm", "the colmap reconstruction backend")
    level = pycolmap.logging.minloglevel
    if not cfg.verbose:
        pycolmap.logging.minloglevel = 1  # glog WARNING
    try:
        return _run_colmap(pycolmap, seq, cfg, seed, rest)
    finally:
        pycolmap.logging.minloglevel = level


def sift_factor(height: int, width: int, min_size: int) -> int:
    """The integer factor frames are enlarged by for SIFT: the smallest that brings the longer side to at
    least `min_size` (1: as they are)."""
    side = max(int(height), int(width))
    return max(1, -(-int(min_size) // side)) if min_size > side else 1


def from_enlarged(K: np.ndarray, factor: int) -> np.ndarray:
    """Intrinsics of the frames as they are from those of the frames enlarged by `factor`. Enlarging maps a
    point at continuous pixel coordinates x (origin at the top-left corner, as COLMAP's and ours) to factor * x,
    so fx, fy, cx, cy and the skew all divide by it."""
    out = np.asarray(K, dtype=np.float64).copy()
    out[:2] /= factor
    return out


def _write_frames(seq: Sequence, names: list[str], positions, img_dir: Path, factor: int = 1) -> None:
    from PIL import Image

    for name, i in zip(names, positions):
        im = Image.fromarray(np.asarray(seq.image(int(i)))[..., :3])
        if factor > 1:
            im = im.resize((im.width * factor, im.height * factor), Image.Resampling.BICUBIC)
        im.save(img_dir / name)


def _extract(pycolmap, db: Path, img_dir: Path, names: list[str], options) -> None:
    """SIFT of the named images into the database, on the CPU (`options`: reader, extraction, camera mode)."""
    reader, extraction, mode = options
    pycolmap.extract_features(
        db,
        img_dir,
        image_names=names,
        camera_mode=mode,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )


def _run_colmap(pycolmap, seq: Sequence, cfg: ColmapConfig, seed: int, rest: Sequence | None):
    with tempfile.TemporaryDirectory(prefix="every9d_colmap_") as tmp:
        tmp = Path(tmp)
        img_dir = tmp / "images"
        img_dir.mkdir()
        names = [f"{i:06d}.png" for i in range(len(seq))]
        h0, w0 = np.asarray(seq.image(0)).shape[:2]
        factor = sift_factor(h0, w0, cfg.sift_min_size)
        _write_frames(seq, names, range(len(seq)), img_dir, factor)
        db = tmp / "database.db"

        reader = pycolmap.ImageReaderOptions()
        shared = _shared_intrinsics(seq)
        known = cfg.use_known_intrinsics and seq.cameras is not None
        if known:
            K = seq.cameras[0].K * np.array([[factor], [factor], [1.0]])  # in the enlarged frames' pixels
            reader.camera_model = "PINHOLE"
            reader.camera_params = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
        else:
            reader.camera_model = cfg.camera_model
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.max_image_size = cfg.max_image_size
        extraction.num_threads = cfg.num_threads
        extraction.use_gpu = False
        extraction.sift.max_num_features = cfg.max_num_features
        mode = pycolmap.CameraMode.SINGLE if shared else pycolmap.CameraMode.PER_IMAGE
        _extract(pycolmap, db, img_dir, names, (reader, extraction, mode))

        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = cfg.num_threads
        matching.use_gpu = False
        if len(seq) <= cfg.exhaustive_max_frames:
            pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
        else:
            pairs_file = tmp / "pairs.txt"
            pairs_file.write_text(
                "".join(f"{names[i]} {names[j]}\n" for i, j in pair_list(len(seq), cfg.overlap, cfg.loop_frames))
            )
            pairing = pycolmap.ImportedPairingOptions()
            pairing.match_list_path = str(pairs_file)
            pycolmap.match_image_pairs(
                db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
            )

        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = cfg.num_threads
        opts.random_seed = seed
        opts.min_num_matches = cfg.min_num_matches
        opts.mapper.init_min_num_inliers = cfg.init_min_num_inliers
        opts.mapper.abs_pose_min_num_inliers = cfg.abs_pose_min_num_inliers
        opts.mapper.init_min_tri_angle = cfg.init_min_tri_angle
        if known:
            opts.ba_refine_focal_length = False
            opts.ba_refine_principal_point = False
            opts.ba_refine_extra_params = False
        out_dir = tmp / "sparse"
        out_dir.mkdir()
        models = pycolmap.incremental_mapping(db, img_dir, out_dir, options=opts)
        if not models:
            raise ReconstructionFailed(f"sequence {seq.video_id}: COLMAP registered no images (too few matches)")
        best = max(models.values(), key=lambda r: r.num_reg_images())
        registered = None
        if rest is not None and len(rest) and cfg.register_every > 0:
            feature_options = (reader, extraction, mode, matching)
            registered = _register_rest(
                pycolmap, best, seq, names, rest, cfg, db, img_dir, tmp, feature_options, factor
            )
    return best, names, registered, factor


def nearest_sampled(frame: int, sampled_frames: np.ndarray, k: int) -> np.ndarray:
    """Indices into `sampled_frames` of the `k` frame numbers nearest to `frame` (ties: the earlier)."""
    gap = np.abs(np.asarray(sampled_frames, np.int64) - int(frame))
    return np.argsort(gap, kind="stable")[:k]


def _register_rest(
    pycolmap, rec, seq, names, rest, cfg: ColmapConfig, db_path, img_dir, tmp, feature_options, factor: int = 1
):
    """Register every `register_every`-th frame of `rest` to `rec` (see the module docstring)."""
    reader, extraction, mode, matching = feature_options
    started = time.perf_counter()
    todo = np.arange(0, len(rest), cfg.register_every)
    rest_names = [f"x{int(j):06d}.png" for j in todo]
    _write_frames(rest, rest_names, todo, img_dir, factor)
    _extract(pycolmap, db_path, img_dir, rest_names, (reader, extraction, mode))
    in_model = {im.name: im for im in rec.images.values() if im.has_pose}
    model_names = [n for n in names if n in in_model]
    model_frames = np.array([int(seq.frame_numbers[int(n[:6])]) for n in model_names], np.int64)
    partners = {
        name: [
            model_names[int(k)]
            for k in nearest_sampled(int(rest.frame_numbers[j]), model_frames, cfg.register_neighbours)
        ]
        for name, j in zip(rest_names, todo)
    }
    pairs_file = tmp / "register_pairs.txt"
    pairs_file.write_text("".join(f"{a} {b}\n" for a, bs in partners.items() for b in bs))
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pairs_file)
    pycolmap.match_image_pairs(db_path, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)

    refine = pycolmap.AbsolutePoseRefinementOptions()
    refine.refine_focal_length = False
    refine.refine_extra_params = False
    positions, cameras, missing, inliers = [], [], [], []
    db = pycolmap.Database.open(db_path)
    try:
        for name, j in zip(rest_names, todo):
            image_id = db.read_image_with_name(name).image_id
            keypoints = db.read_keypoints(image_id)
            xyz_of: dict[int, np.ndarray] = {}  # keypoint of the new frame -> a 3D point of the model
            for partner in partners[name]:
                model_image = in_model[partner]
                matches = db.read_two_view_geometry(image_id, model_image.image_id).inlier_matches
                for a, b in np.asarray(matches, np.int64).reshape(-1, 2):
                    p2 = model_image.points2D[int(b)]
                    if int(a) not in xyz_of and p2.has_point3D():
                        xyz_of[int(a)] = rec.points3D[p2.point3D_id].xyz
            camera = rec.cameras[in_model[partners[name][0]].camera_id]
            pose = None
            if len(xyz_of) >= cfg.register_min_inliers:
                uv = np.asarray(keypoints, np.float64)[list(xyz_of), :2]
                pose = pycolmap.estimate_and_refine_absolute_pose(
                    uv, np.stack(list(xyz_of.values())), camera, refinement_options=refine
                )
            n_in = 0 if pose is None else int(pose["num_inliers"])
            if pose is None or n_in < cfg.register_min_inliers or n_in < cfg.register_min_inlier_ratio * len(xyz_of):
                missing.append(int(rest.frame_numbers[j]))
                continue
            cfw = pose["cam_from_world"]
            K = from_enlarged(np.asarray(camera.calibration_matrix(), dtype=np.float64), factor)
            cameras.append(
                Camera.from_Rt(
                    K,
                    np.asarray(cfw.rotation.matrix()),
                    np.asarray(cfw.translation),
                    camera.width // factor,
                    camera.height // factor,
                )
            )
            positions.append(int(j))
            inliers.append(n_in)
    finally:
        db.close()
    stats = {
        "tried": len(todo),
        "registered": len(positions),
        "without_camera": missing,
        "median_inliers": float(np.median(inliers)) if inliers else 0.0,
        "seconds": round(time.perf_counter() - started, 4),
    }
    return Registered(np.asarray(positions, np.int64), cameras, stats)


def convert(rec, names: list[str], factor: int = 1) -> tuple[np.ndarray, list[Camera], np.ndarray, np.ndarray, dict]:
    """COLMAP model -> (positions (F',), cameras, points (N, 3), colours (N, 3) uint8, observations).

    observations maps a position to (uv (k, 2), point xyz (k, 3)) of its triangulated keypoints. `factor`:
    the frames were enlarged by it for SIFT (`sift_factor`); cameras and keypoints come back in the frames'
    own pixels.
    """
    pos_of = {n: i for i, n in enumerate(names)}
    items = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cfw = image.cam_from_world()
        cam = rec.cameras[image.camera_id]
        K = from_enlarged(np.asarray(cam.calibration_matrix(), dtype=np.float64), factor)
        camera = Camera.from_Rt(
            K, np.asarray(cfw.rotation.matrix()), np.asarray(cfw.translation), cam.width // factor, cam.height // factor
        )
        uv, xyz = [], []
        for p2 in image.points2D:
            if p2.has_point3D():
                uv.append(p2.xy)
                xyz.append(rec.points3D[p2.point3D_id].xyz)
        obs = (
            np.asarray(uv, dtype=np.float64).reshape(-1, 2) / factor,
            np.asarray(xyz, dtype=np.float64).reshape(-1, 3),
        )
        items.append((pos_of[image.name], camera, obs))
    items.sort(key=lambda x: x[0])
    positions = np.array([p for p, _, _ in items], dtype=np.int64)
    cameras = [c for _, c, _ in items]
    observations = {p: o for p, _, o in items}
    pts = rec.points3D
    xyz = np.array([p.xyz for p in pts.values()], dtype=np.float64).reshape(-1, 3)
    col = np.array([p.color for p in pts.values()], dtype=np.uint8).reshape(-1, 3)
    return positions, cameras, xyz, col, observations


def densify(
    seq: Sequence,
    positions: np.ndarray,
    cameras: list[Camera],
    masks: list[np.ndarray],
    observations: dict,
    config: ReconstructionConfig,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Depth-unprojected object candidates in the SfM frame (see module docstring)."""
    stats: dict = {}
    pts, cols = [], []
    if seq.depths is not None:
        # one global scale: sensor depth is metric and consistent across the frames of a video
        x, y = [], []
        for p, cam in zip(positions, cameras):
            uv, xyz = observations[int(p)]
            if len(uv) == 0:
                continue
            d = np.asarray(seq.depth(int(p)), dtype=np.float64)
            h, w = d.shape
            ix = np.clip((uv[:, 0] * w / cam.width).astype(int), 0, w - 1)
            iy = np.clip((uv[:, 1] * h / cam.height).astype(int), 0, h - 1)
            x.append(d[iy, ix])
            y.append(cam.cam_from_world.apply(xyz)[:, 2])
        from every9d.reconstruction.mono_depth import fit_scale

        scale = fit_scale(np.concatenate(x), np.concatenate(y))
        stats["depth_scale"] = scale
        stats["densified_from"] = "sequence depth"
        for p, cam in zip(positions, cameras):
            q, c = unproject_depth(
                seq.depth(int(p)),
                cam,
                config.depth_stride,
                masks[int(p)],
                config.mask_threshold,
                image=seq.image(int(p)),
                scale=scale,
            )
            pts.append(q)
            cols.append(c)
    elif config.mono_depth:
        from every9d.reconstruction.mono_depth import MonoDepth, align_depth

        model = MonoDepth.from_pretrained(config.mono_depth_model, device=config.device)
        stats["densified_from"] = f"monocular depth ({model.kind})"
        for p, cam in zip(positions, cameras):
            uv, xyz = observations[int(p)]
            if len(uv) < 10:
                continue
            image = seq.image(int(p))
            depth = align_depth(
                model.predict(image), uv, cam.cam_from_world.apply(xyz)[:, 2], kind=model.kind, seed=config.seed
            )
            q, c = unproject_depth(depth, cam, config.depth_stride, masks[int(p)], config.mask_threshold, image=image)
            pts.append(q)
            cols.append(c)
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), stats
    return np.concatenate(pts), np.concatenate(cols), stats


def _mapped(seq: Sequence, cfg: ColmapConfig, seed: int, rest: Sequence | None, need: int):
    """(run_colmap's result, what the retry did or None). A model that maps fewer than `need` frames (or none)
    is tried once more with the frames enlarged for SIFT (`ColmapConfig.retry_sift_min_size`), where that
    enlarges them more than `sift_min_size` does; the model that maps more frames is kept."""
    first, error, mapped = None, None, 0
    try:
        first = run_colmap(seq, cfg, seed=seed, rest=rest)
        mapped = int(first[0].num_reg_images())
    except ReconstructionFailed as exc:  # nothing registered at all
        error = exc
    h, w = np.asarray(seq.image(0)).shape[:2]
    larger = sift_factor(h, w, cfg.retry_sift_min_size) > sift_factor(h, w, cfg.sift_min_size)
    retry, second = None, None
    if mapped < need and cfg.retry_sift_min_size > 0 and larger:
        again = 0
        try:
            second = run_colmap(seq, replace(cfg, sift_min_size=cfg.retry_sift_min_size), seed=seed, rest=rest)
            again = int(second[0].num_reg_images())
        except ReconstructionFailed:
            second = None
        retry = {"sift_min_size": cfg.retry_sift_min_size, "registered_before": mapped, "registered": again}
        if second is not None and again > mapped:
            return second, retry
    if first is None:
        raise error
    return first, retry


def colmap_backend(
    seq: Sequence, masks: list[np.ndarray], config: ReconstructionConfig, rest: Sequence | None = None
) -> BackendResult:
    """SfM cameras and points with pycolmap, `rest` registered to them; see the module docstring."""
    cfg = config.colmap
    if len(seq) < max(2, cfg.min_registered_frames):
        raise ReconstructionFailed(
            f"sequence {seq.video_id}: {len(seq)} frame(s); structure from motion needs at least "
            f"{max(2, cfg.min_registered_frames)} views of the object (ColmapConfig.min_registered_frames)"
        )
    need = max(cfg.min_registered_frames, int(np.ceil(cfg.min_registered_fraction * len(seq))))
    (rec, names, registered, factor), retry = _mapped(seq, cfg, config.seed, rest, need)
    positions, cameras, xyz, col, observations = convert(rec, names, factor)
    if len(positions) < need:
        raise ReconstructionFailed(
            f"sequence {seq.video_id}: COLMAP registered {len(positions)} of {len(seq)} frames, "
            f"fewer than the {need} required (ColmapConfig.min_registered_fraction/min_registered_frames)"
        )
    stats = {
        "registered": int(len(positions)),
        "sfm_points": int(len(xyz)),
        "mean_reprojection_error": float(rec.compute_mean_reprojection_error()),
    }
    if factor > 1:
        stats["sift_factor"] = factor
    if retry is not None:
        stats["sift_retry"] = retry
    if registered is not None:
        stats["other_frames"] = registered.stats
    cand, cand_col = xyz, col
    if config.densify_with_depth:
        dense, dense_col, dstats = densify(seq, positions, cameras, masks, observations, config)
        stats.update(dstats)
        stats["densified_points"] = int(len(dense))
        cand = np.concatenate([xyz, dense])
        cand_col = np.concatenate([col, dense_col])
    return BackendResult(
        positions=positions,
        cameras=cameras,
        points=xyz,
        candidates=cand,
        candidate_colors=cand_col,
        stats=stats,
        extra_positions=registered.positions if registered is not None else np.zeros(0, np.int64),
        extra_cameras=registered.cameras if registered is not None else [],
    )
