"""Configuration of per-video reconstruction (stage 1). Every field has a working default.

The config is hashed by `every9d.cache.config_key` to key cached reconstructions; fields that do not
change results (the torch device, thread counts) carry `metadata={"cache": False}`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from every9d.choices import check_literals
from every9d.errors import InputError


@dataclass(frozen=True)
class ColmapConfig:
    """Options of the `colmap` backend (pycolmap: SIFT, matching, incremental mapping).

    Attributes:
        camera_model: COLMAP camera model when intrinsics are estimated; a pinhole model keeps the
            result representable by `every9d.geometry.Camera` (which has no distortion).
        use_known_intrinsics: when the sequence carries cameras, give COLMAP their K and keep it fixed.
        max_image_size: longest side SIFT sees (COLMAP rescales keypoints back to full resolution).
        max_num_features: SIFT features per image.
        exhaustive_max_frames: at most this many frames are matched exhaustively (all pairs);
            more are matched by the explicit pair list (sequential overlap + loop pairs).
        overlap: each frame is matched with the next `overlap` frames.
        loop_frames: the last `loop_frames` frames are matched with the first `loop_frames` (closes
            the orbit of an object-centric video; COLMAP's vocabulary-tree loop detection needs a
            vocabulary file, which we cannot ship).
        min_registered_fraction: fail with a clear error if fewer frames register (0.3: a model of a third of
            a short clip, the other frames then registered to it, reaches the verifier, who can skip or filter it;
            at 0.5, 8 of 36 real-mesh clips and 47 of 96 held-out clips failed, benchmarks/RESULTS.md "Silhouettes
            refined by colour").
        min_registered_frames: ... or fewer than this many.
        register_every: after mapping the sample, register every `register_every`-th of the video's other
            frames to the model (1 = all of them, 0 = none: the default, see benchmarks/RESULTS.md "The other
            frames of a clip"), so that the 9D pose reaches the whole clip as it does with a dataset's
            cameras: SIFT, matches with the `register_neighbours` nearest sampled frames in the model,
            and an absolute pose (LO-RANSAC + refinement, the model's intrinsics) from the 2D-3D matches.
            A frame with fewer than `register_min_inliers` inliers, or an inlier ratio under
            `register_min_inlier_ratio` (COLMAP's own registration thresholds), gets no camera and is
            counted in the stats, never guessed.
        num_threads: -1 = all cores; 1 gives the same cameras and cloud on every run (with more threads
            the cloud differs between runs in its last bits and order, which can change the loop's results).
        verbose: let COLMAP log at INFO level (else warnings and errors only).
        sift_min_size: frames whose longer side is shorter are enlarged (bicubic, by the smallest integer
            factor that reaches it) for SIFT, which finds few features in small frames; the cameras come back
            in the frames' own pixels. 0: as they are.
        retry_sift_min_size: where the model maps too few frames (`min_registered_fraction`), SfM runs once more
            with the frames enlarged for SIFT to this size (as `sift_min_size`) and the model that maps more frames
            is kept; only failing clips pay for it. 0: no second run.
        min_num_matches, init_min_num_inliers, abs_pose_min_num_inliers, init_min_tri_angle: COLMAP's
            incremental mapper thresholds: 10, 50, 15, 8 degrees, half of COLMAP's own (15, 100, 30, 16), which
            left 4-7 of 24 small phone-style clips with too few frames (benchmarks/RESULTS.md, "SfM on small
            frames").
    """

    camera_model: str = "SIMPLE_PINHOLE"
    use_known_intrinsics: bool = False
    max_image_size: int = 1600
    max_num_features: int = 4096
    exhaustive_max_frames: int = 40
    overlap: int = 5
    loop_frames: int = 4
    min_registered_fraction: float = 0.3
    min_registered_frames: int = 3
    # keyed by ReconstructionConfig.resolved_defaults, and there only where the backend registers frames,
    # so that adding them rebuilt no reconstruction of another backend
    register_every: int = field(default=0, metadata={"cache": False})
    register_neighbours: int = field(default=3, metadata={"cache": False})
    register_min_inliers: int = field(default=30, metadata={"cache": False})
    register_min_inlier_ratio: float = field(default=0.25, metadata={"cache": False})

    def registration(self) -> dict:
        """The options of the other frames' registration (what a registering backend's artifacts depend on)."""
        return {
            "register_every": self.register_every,
            "register_neighbours": self.register_neighbours,
            "register_min_inliers": self.register_min_inliers,
            "register_min_inlier_ratio": self.register_min_inlier_ratio,
        }

    num_threads: int = field(default=-1, metadata={"cache": False})
    verbose: bool = field(default=False, metadata={"cache": False})
    # added later: left out of the keys at the value every model before them was made with (COLMAP's own)
    sift_min_size: int = field(default=0, metadata={"omit_default": True, "omit_value": 0})
    # a second SfM run where the first maps too few frames; 0 (none) is how every model before it was made
    retry_sift_min_size: int = field(default=384, metadata={"omit_default": True, "omit_value": 0})
    # looser than COLMAP's for the few features of small clips (RESULTS, "SfM on small frames")
    min_num_matches: int = field(default=10, metadata={"omit_default": True, "omit_value": 15})
    init_min_num_inliers: int = field(default=50, metadata={"omit_default": True, "omit_value": 100})
    abs_pose_min_num_inliers: int = field(default=15, metadata={"omit_default": True, "omit_value": 30})
    init_min_tri_angle: float = field(default=8.0, metadata={"omit_default": True, "omit_value": 16.0})

    def __post_init__(self):
        if isinstance(self.register_every, bool) or not isinstance(self.register_every, int) or self.register_every < 0:
            raise InputError(
                f"ColmapConfig.register_every: expected an integer >= 0 (0 = no other frame), got {self.register_every!r}"
            )
        if self.register_neighbours < 1:
            raise InputError(f"ColmapConfig.register_neighbours: expected >= 1, got {self.register_neighbours}")
        if self.retry_sift_min_size < 0:
            raise InputError(
                f"ColmapConfig.retry_sift_min_size: expected pixels >= 0 (0 = no second run), got {self.retry_sift_min_size}"
            )
        if self.sift_min_size < 0:
            raise InputError(
                f"ColmapConfig.sift_min_size: expected pixels >= 0 (0 = as they are), got {self.sift_min_size}"
            )
        for name in ("min_num_matches", "init_min_num_inliers", "abs_pose_min_num_inliers"):
            if getattr(self, name) < 4:
                raise InputError(
                    f"ColmapConfig.{name}: expected at least 4 (a pose needs them), got {getattr(self, name)}"
                )
        if not 0.0 < self.init_min_tri_angle < 90.0:
            raise InputError(
                f"ColmapConfig.init_min_tri_angle: expected degrees in (0, 90), got {self.init_min_tri_angle}"
            )
        if self.register_min_inliers < 4:
            raise InputError(f"ColmapConfig.register_min_inliers: expected >= 4, got {self.register_min_inliers}")
        if not 0.0 <= self.register_min_inlier_ratio <= 1.0:
            raise InputError(
                f"ColmapConfig.register_min_inlier_ratio: expected a value in [0, 1], got {self.register_min_inlier_ratio}"
            )


@dataclass(frozen=True)
class TextMaskConfig:
    """Text-prompted segmentation (Grounding DINO boxes -> SAM masks, SAM2 video propagation).

    Model fields are local paths or Hugging Face ids resolved in the local cache only (no download).
    `prompt=None` uses the sequence's category.
    """

    prompt: str | None = None
    detector: str = "IDEA-Research/grounding-dino-tiny"
    segmenter: str = "facebook/sam-vit-base"
    video_segmenter: str | None = "facebook/sam2.1-hiera-tiny"
    box_threshold: float = 0.3
    text_threshold: float = 0.25
    redetect_every: int = 0


@dataclass(frozen=True)
class OrbitMaskConfig:
    """Masks without a model (mask_source="orbit", `every9d.reconstruction.orbit_masks`), as fractions of
    the cameras' median distance to their look-at point (scene units are arbitrary under SfM).

    radius_fraction: the object lies within this fraction of that distance of the look-at point.
    core_fraction: the object's component comes within this fraction of it (the largest such one wins).
    plane_fraction: support-plane inlier distance (and the height above it where the object starts).
    cluster_spacing: points closer than this many times their median spacing are one component.
    splat: projected points are disks of this many point spacings.
    silhouettes: how the masks are made. "points": the orbit's points projected (needs a dense cloud: the
        data's or aligned depth); "parallax": the support plane's parallax in the frames and the visual
        hull of those silhouettes as the object's points (`every9d.reconstruction.plane_parallax`: for
        SfM clouds, which have few points on the object); "auto": "parallax" where the backend had no
        depth to densify its cloud with, else "points".
    parallax_neighbours: a frame is compared with the mapped frames this many positions before and after it.
    parallax_agree: a pixel is plane where this many of those neighbours see the same colour at its plane point.
    parallax_threshold: a pixel is off the plane where that colour difference (the `parallax_agree`-th
        smallest, sum of |dRGB|, RGB in [0, 1]) exceeds this, after a `parallax_smooth`-pixel box filter, and `parallax_contrast` times
        the frame's median residual (the plane's own level).
    parallax_near: only pixels whose plane point lies within this many camera distances of the look-at point
        can be the object (the far table, seen at grazing angles, differs between frames by resampling).
    refine_rounds: rounds of the parallax silhouettes' colour refinement (`plane_parallax.colour_refined`;
        0: the parallax alone).
    refine_bins: colour histogram bins per RGB channel of that refinement.
    refine_grow: a refined silhouette stays within this many times the square root of its area of the one
        it refines.
    hull_resolution: voxels per side of the hull's two grids.
    hull_fraction: a voxel stays where it falls inside this fraction of the silhouettes it projects into.
    """

    radius_fraction: float = 0.6
    core_fraction: float = 0.15
    plane_fraction: float = 0.01
    cluster_spacing: float = 3.0
    splat: float = 1.5
    ransac_iterations: int = 256
    seed: int = 0
    silhouettes: Literal["auto", "points", "parallax"] = "auto"
    parallax_neighbours: tuple[int, ...] = (2, 4)
    parallax_agree: int = 2
    parallax_threshold: float = 0.06
    parallax_smooth: int = 5
    parallax_contrast: float = 2.0
    parallax_near: float = 1.0
    refine_rounds: int = 2
    refine_bins: int = 32
    refine_grow: float = 0.3
    hull_resolution: int = 64
    hull_fraction: float = 0.75

    def __post_init__(self):
        check_literals(self)
        object.__setattr__(self, "parallax_neighbours", tuple(int(d) for d in self.parallax_neighbours))
        if self.parallax_agree < 1:
            raise InputError(f"OrbitMaskConfig.parallax_agree: expected >= 1, got {self.parallax_agree}")
        if not self.parallax_neighbours or min(self.parallax_neighbours) < 1:
            raise InputError(
                f"OrbitMaskConfig.parallax_neighbours: expected positive frame offsets, got {self.parallax_neighbours}"
            )
        if self.refine_rounds < 0:
            raise InputError(f"OrbitMaskConfig.refine_rounds: expected >= 0, got {self.refine_rounds}")
        if not 2 <= self.refine_bins <= 256:
            raise InputError(f"OrbitMaskConfig.refine_bins: expected 2 to 256, got {self.refine_bins}")
        if self.refine_grow < 0:
            raise InputError(f"OrbitMaskConfig.refine_grow: expected >= 0, got {self.refine_grow}")
        if self.hull_resolution < 8:
            raise InputError(f"OrbitMaskConfig.hull_resolution: expected >= 8, got {self.hull_resolution}")
        if not 0.0 < self.hull_fraction <= 1.0:
            raise InputError(f"OrbitMaskConfig.hull_fraction: expected a value in (0, 1], got {self.hull_fraction}")


@dataclass(frozen=True)
class ReconstructionConfig:
    """What `reconstruct(seq, config)` does.

    Attributes:
        backend: a name of `every9d.reconstruction.backends.BACKENDS`: "dataset", "colmap";
            "vggsfm", "vggt" are experimental (written against their APIs, never run here).
        sample_frames: frames sampled uniformly over the video (None = all).
        mask_source: "dataset" (the sequence's masks), "text" (Grounding DINO + SAM), or "orbit" (no model:
            the object is what the cameras orbit, `every9d.reconstruction.orbit_masks`).
        mask_threshold: a pixel is object where mask > threshold.
        mask_fraction: multi-view masking keeps a point inside the mask in at least this fraction
            of the frames it projects into (UOP3D uses 0.6).
        min_views: a point must project into at least this many frames to be kept.
        outlier_k, outlier_std: statistical outlier removal (k-NN mean distance > mean + std * sd).
        densify_with_depth: add depth-unprojected object points to a sparse (SfM) cloud.
        depth_stride: unproject every `depth_stride`-th pixel in x and y.
        voxel_size: voxel for downsampling (world units); None = `voxel_fraction` of the object's
            robust bounding-box diagonal.
        voxel_fraction: see voxel_size.
        max_points: cap on the object cloud (random subset, seeded).
        mono_depth: predict monocular depth (Depth Anything) where the sequence has none and align it
            to the SfM points.
        mono_depth_model: local path or HF id (local cache only).
        colmap: options of the colmap backend.
        text_masks: options of mask_source="text".
        orbit_masks: options of mask_source="orbit".
        mask_hull: "auto": on an SfM cloud that no depth densified, the visual hull of the masks (the
            data's or a model's) adds dense object points, as the orbit's parallax silhouettes do
            (`plane_parallax.visual_hull`; benchmarks/RESULTS.md "SfM cameras with the data's masks"); "off":
            the SfM points inside the masks only (what there was before).
        learned_model: local path or id for the vggsfm / vggt backends.
        seed: random seed of subsampling.
        device: torch device of the neural models (not part of the cache key).
    """

    backend: str = "dataset"
    # the artifact keys keep the old name (`every9d.cache`): the rename does not invalidate them
    sample_frames: int | None = field(default=32, metadata={"key_name": "n_frames"})
    mask_source: Literal["dataset", "text", "orbit"] = "dataset"
    mask_threshold: float = 0.5
    mask_fraction: float = 0.6
    min_views: int = 2
    outlier_k: int = 16
    outlier_std: float = 2.0
    densify_with_depth: bool = True
    depth_stride: int = 4
    voxel_size: float | None = None
    voxel_fraction: float = 0.004
    max_points: int = 20000
    mono_depth: bool = False
    mono_depth_model: str = "depth-anything/Depth-Anything-V2-Small-hf"
    colmap: ColmapConfig = field(default_factory=ColmapConfig)
    text_masks: TextMaskConfig = field(default_factory=TextMaskConfig)
    orbit_masks: OrbitMaskConfig = field(default=OrbitMaskConfig(), metadata={"omit_default": True})
    mask_hull: Literal["auto", "off"] = field(default="auto", metadata={"omit_default": True})
    learned_model: str | None = None
    seed: int = 0
    device: str = field(default="cpu", metadata={"cache": False})

    def resolved_defaults(self) -> dict:
        """What the artifact keys add to the fields (`cache.key_form`): the colmap backend's registration of
        the other frames where it registers them (reconstructions made without it keep their keys), and
        what "auto" silhouettes resolve to where the backend may have no depth."""
        extra: dict = {}
        if self.backend == "colmap" and self.colmap.register_every > 0:
            extra["colmap_registration"] = self.colmap.registration()
        if self.backend != "dataset" and self.orbit_masks.silhouettes == "auto":
            # "auto" became parallax silhouettes on SfM clouds, then colour-refined ones: masks made before keep no stale key
            extra["orbit_silhouettes"] = "auto: parallax without depth, colour-refined"
        if self.backend != "dataset" and self.mask_hull == "auto" and self.mask_source != "orbit":
            # the hull of given masks on SfM without depth: SfM clouds made before it keep no stale key
            extra["mask_hull"] = "auto: the masks' hull without depth"
        return extra

    def __post_init__(self):
        check_literals(self)
        from every9d.reconstruction.backends import BACKENDS

        BACKENDS.entry(self.backend)  # an unknown backend fails here, naming the known ones
        if not 0.0 < self.mask_fraction <= 1.0:
            raise InputError(
                f"ReconstructionConfig.mask_fraction: expected a value in (0, 1], got {self.mask_fraction}"
            )
        if not 0.0 <= self.mask_threshold < 1.0:
            raise InputError(
                f"ReconstructionConfig.mask_threshold: expected a value in [0, 1), got {self.mask_threshold}"
            )
        if self.sample_frames is not None and self.sample_frames < 2:
            raise InputError(f"ReconstructionConfig.sample_frames: need at least 2 frames, got {self.sample_frames}")
        if self.depth_stride < 1:
            raise InputError(f"ReconstructionConfig.depth_stride: expected >= 1, got {self.depth_stride}")
        if self.outlier_k < 1 or self.outlier_std <= 0:
            raise InputError("ReconstructionConfig.outlier_k must be >= 1 and outlier_std > 0")
        if self.max_points < 4:
            raise InputError(f"ReconstructionConfig.max_points: expected >= 4, got {self.max_points}")
        if self.voxel_size is not None and self.voxel_size <= 0:
            raise InputError(
                f"ReconstructionConfig.voxel_size: expected a positive size or None, got {self.voxel_size}"
            )
