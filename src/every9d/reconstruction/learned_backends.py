"""Learned SfM backends: `vggsfm` (the paper's choice) and `vggt`, used when installed with weights.

Neither package is on PyPI in a form we can install here, and their weights cannot be downloaded, so
each backend checks for its package and weights first and otherwise fails with one sentence naming
what to install and where to put the weights. With them present:

- `vggt`: frames resized to 518 px wide (height a multiple of 14), one forward pass; cameras from
  `pose_encoding_to_extri_intri` (OpenCV cam_from_world, intrinsics of the resized frames, rescaled
  here to the original size); object candidates are the predicted depth maps unprojected inside the
  masks where the depth confidence is above its median.
- `vggsfm`: VGGSfM's own runner on a temporary scene folder (as its demo does); its output is a
  pycolmap Reconstruction at the original resolution, converted like the colmap backend's.
"""

from __future__ import annotations

import importlib.util
import tempfile
from pathlib import Path

import numpy as np

from every9d.data.sequence import Sequence
from every9d.errors import MissingDependencyError
from every9d.geometry import Camera
from every9d.reconstruction.backends import BackendResult
from every9d.reconstruction.config import ReconstructionConfig
from every9d.reconstruction.masking import unproject_depth

VGGT_DEFAULT = "facebook/VGGT-1B"


def _need(package: str, backend: str, how: str) -> None:
    if importlib.util.find_spec(package) is None:
        raise MissingDependencyError(
            f"backend '{backend}' needs the '{package}' package, which is not installed: {how}; "
            "or use backend='colmap'."
        )


def _vggt_model(name: str, device: str):
    from every9d.cache import shared_model

    return shared_model("vggt", {"name": name, "device": device}, lambda: _load_vggt(name, device))


def _load_vggt(name: str, device: str):
    from vggt.models.vggt import VGGT  # type: ignore[import-not-found]

    local = Path(name)
    try:
        model = VGGT.from_pretrained(str(local) if local.exists() else name, local_files_only=True)
    except (OSError, ValueError, TypeError) as exc:
        raise MissingDependencyError(
            f"backend 'vggt': weights '{name}' are not available locally (set ReconstructionConfig.learned_model "
            f"to a folder with the VGGT checkpoint; nothing is downloaded) ({type(exc).__name__})."
        ) from exc
    return model.to(device).eval()


def vggt_backend(
    seq: Sequence, masks: list[np.ndarray], config: ReconstructionConfig, rest: Sequence | None = None
) -> BackendResult:
    """Feed-forward cameras and depth with VGGT (see module docstring); `rest` is not registered."""
    _need("vggt", "vggt", "pip install git+https://github.com/facebookresearch/vggt")
    import torch
    import torch.nn.functional as F
    from vggt.utils.pose_enc import pose_encoding_to_extri_intri  # type: ignore[import-not-found]

    model = _vggt_model(config.learned_model or VGGT_DEFAULT, config.device)
    frames = [np.asarray(seq.image(i))[..., :3] for i in range(len(seq))]
    H0, W0 = frames[0].shape[:2]
    W1 = 518
    H1 = max(14, int(round(H0 * W1 / W0 / 14)) * 14)
    x = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float() / 255.0
    x = F.interpolate(x, size=(H1, W1), mode="bilinear", align_corners=False).to(config.device)
    with torch.no_grad():
        pred = model(x)
        extr, intr = pose_encoding_to_extri_intri(pred["pose_enc"], x.shape[-2:])
    extr = extr[0].float().cpu().numpy()
    intr = intr[0].float().cpu().numpy()
    depth = pred["depth"][0, ..., 0].float().cpu().numpy()
    conf = pred["depth_conf"][0].float().cpu().numpy()
    to_orig = np.diag([W0 / W1, H0 / H1, 1.0])
    cams, pts, cols = [], [], []
    for i in range(len(seq)):
        K = to_orig @ intr[i]
        K[1, 0] = K[2, 0] = K[2, 1] = 0.0
        cam = Camera.from_Rt(K, extr[i, :, :3], extr[i, :, 3], W0, H0)
        cams.append(cam)
        d = np.where(conf[i] > np.median(conf[i]), depth[i], 0.0)
        q, c = unproject_depth(d, cam, config.depth_stride, masks[i], config.mask_threshold, image=frames[i])
        pts.append(q)
        cols.append(c)
    cand = np.concatenate(pts)
    return BackendResult(
        positions=np.arange(len(seq)),
        cameras=cams,
        points=cand,
        candidates=cand,
        candidate_colors=np.concatenate(cols),
        stats={"model": config.learned_model or VGGT_DEFAULT},
    )


def vggsfm_backend(
    seq: Sequence, masks: list[np.ndarray], config: ReconstructionConfig, rest: Sequence | None = None
) -> BackendResult:
    """VGGSfM's runner on the sampled frames (see module docstring); `rest` is not registered."""
    _need("vggsfm", "vggsfm", "install it from https://github.com/facebookresearch/vggsfm (with its weights)")
    from omegaconf import OmegaConf  # type: ignore[import-not-found]
    from PIL import Image
    from vggsfm.datasets.demo_loader import DemoLoader  # type: ignore[import-not-found]
    from vggsfm.runners.runner import VGGSfMRunner  # type: ignore[import-not-found]

    from every9d.reconstruction.colmap_backend import convert

    if not config.learned_model or not Path(config.learned_model).is_file():
        raise MissingDependencyError(
            "backend 'vggsfm': set ReconstructionConfig.learned_model to VGGSfM's demo config (YAML) whose "
            "resume_ckpt points at local weights; nothing is downloaded."
        )
    with tempfile.TemporaryDirectory(prefix="every9d_vggsfm_") as tmp:
        scene = Path(tmp)
        (scene / "images").mkdir()
        names = [f"{i:06d}.png" for i in range(len(seq))]
        for i, name in enumerate(names):
            Image.fromarray(np.asarray(seq.image(i))[..., :3]).save(scene / "images" / name)
        cfg = OmegaConf.load(config.learned_model)
        cfg.SCENE_DIR = str(scene)
        runner = VGGSfMRunner(cfg)
        loader = DemoLoader(SCENE_DIR=str(scene), img_size=cfg.img_size, normalize_cam=False, load_gt=False)
        batch, paths = loader.get_data(sequence_name=None, return_path=True)
        out = runner.run(
            batch["image"],
            masks=batch.get("masks"),
            original_images=batch["original_images"],
            image_paths=paths,
            crop_params=batch["crop_params"],
            seq_name="every9d",
            output_dir=str(scene / "out"),
        )
        rec = out["reconstruction"]
        names = [Path(p).name for p in paths]
    positions, cams, xyz, col, observations = convert(rec, names)
    from every9d.reconstruction.colmap_backend import densify

    cand, cand_col, stats = xyz, col, {"registered": int(len(positions)), "sfm_points": int(len(xyz))}
    if config.densify_with_depth:
        dense, dcol, dstats = densify(seq, positions, cams, masks, observations, config)
        stats.update(dstats)
        cand, cand_col = np.concatenate([xyz, dense]), np.concatenate([col, dcol])
    return BackendResult(
        positions=positions, cameras=cams, points=xyz, candidates=cand, candidate_colors=cand_col, stats=stats
    )
