"""Configuration of the feature stage: backend, projection onto the surface, video embedding."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from every9d.choices import check_literals
from every9d.errors import InputError
from every9d.features.shape import ShapeConfig


@dataclass(frozen=True)
class FeatureConfig:
    """How image features are extracted, projected onto a video's surface and pooled per video.

    Backend:
        backend: a name of `every9d.features.backends.BACKENDS`: "efficientnet-lite0" (default,
            ImageNet weights shipped on PyPI), "rgb" (no network); "dinov2", "dinov3" (transformers,
            local weights; experimental: run here only with tiny random configs). DINO is the paper's
            choice and the documented one wherever real weights are present.
        backend_options: extra keyword options of the backend (e.g. {"dense_stride": 16} for
            efficientnet-lite0, {"path": "/models/dinov3-vits16"} for the DINO backends).
        image_size: network input resolution in pixels (longer side; the crops used here are square).
        device: torch device; not part of the cache key (results do not depend on it).
        batch_size: frames per forward pass; not part of the cache key.

    What the network sees (projection crops and embedding crops alike):
        background: "fill" (default): outside the object mask every crop is the ImageNet mean
            colour (the zero input after normalisation), so that features describe the object and
            not the ground, table or clutter around it; "keep": the crop as it is. Without masks
            the crop is always kept. Measured in benchmarks/RESULTS.md ("Video embeddings").
        background_dilation: the mask is grown by this fraction of the crop side before filling,
            so a slightly too tight mask keeps the object's rim.

    Projection (`project_features`):
        projection_frames: at most this many of the reconstruction's frames are used (uniformly spread);
            None = all of them.
        crop_margin: each frame is cropped to a square around the mesh's projection, enlarged by
            this fraction on every side, so that the object fills the network input (the features
            are sampled from the crop; the cameras stay those of the full frame).
        zbuffer_size: longer side in pixels of the depth buffer used for the visibility test.
        depth_eps: a vertex is visible if its depth <= z-buffer + depth_eps * (mesh bounding-box
            diagonal), i.e. the tolerance is relative to the object's size.
        mask_threshold: a vertex observation counts only where the object mask (bilinearly sampled
            at the vertex's projection) is >= this; ignored when the video has no masks.
        max_views: at most this many observations per vertex, chosen by farthest-point sampling of
            the viewing directions (so they spread over the views, not clump in a slow part of the
            video); None = all visible views.
        normalize: L2-normalise each observation f_i^k (distances then do not depend on the
            backend's feature scale).
        pca_dim: reduce the feature dimension to this (None = keep the backend's D).
        pca_mode: "fixed" = a seeded random orthonormal projection shared by every video (features
            of different videos stay comparable; distances are preserved approximately,
            Johnson-Lindenstrauss); "video" = PCA fitted on this video's observations; its mean and
            basis are stored in `FeaturedSurface.meta["pca_mean"]`, `meta["pca_basis"]` (lists),
            and features of two videos are only comparable after mapping back with them.
        rotation_pooling: 1 (one pass), 2 or 4: every crop's dense map is averaged over the crop turned
            by that many equal steps in the image plane (each map turned back), so a surface point gets
            the same descriptor whether its object stands or lies in the frame; a CNN's features are
            not rotation invariant, and without it an upright and a lying video of one object match
            "up" with "up" (benchmarks/RESULTS.md, "Rotation pooling"). Costs that many network passes.
        rotation_keep_plain: with rotation pooling, keep the one-pass map beside the pooled one (the
            observations have twice the backend's channels): both the in-plane cue of two videos in the
            same pose and the pooled one of two in different poses enter every feature distance.

    Video embedding (`video_embedding`):
        embedding_frames: frames sampled uniformly for the embedding (the paper uses 32; 64 was
            only 1.5 points better).
        embedding_crop: crop every frame to its mask's bounding box (enlarged by crop_margin, made
            square) when the video has masks (default True: the embedding then describes the
            object, not the background); frames whose mask is empty are used whole.
        embedding_source: "frames" (default): `video_embedding`'s own pass over the sampled frames;
            "projection": `featurize_video` pools the global descriptors of the projection's
            crops (the reconstruction's uniformly sampled frames, cropped to the object) from the
            same forward pass as the dense maps: one network pass per video instead of two, and
            the embedding then depends on the reconstruction. It clusters worse: -4.3 points with
            random references, -0.9 with medoids on three demo worlds (benchmarks/RESULTS.md, "The
            shared pass").
        embedding: what the video embedding holds (`embed_video`, called by `featurize_video`):
            "appearance+shape" (default) concatenates the appearance embedding (`video_embedding`,
            the paper's DINO embedding) with the rotation-invariant shape descriptor of the
            reconstructed surface (`every9d.features.shape`), weighted so that the cosine similarity
            of two videos is (1 - shape_weight) * cos(appearance) + shape_weight * cos(shape);
            "appearance": the appearance embedding alone; "shape": the descriptor alone. With the
            centred embeddings and the references chosen by alignment, "appearance+shape" is as good
            as "appearance" on nine demo worlds (medoid row +0.4, two iterations +0.1) and far
            better on the held-out, perturbed one (+11.4 / +8.3), where blur, exposure and JPEG move
            the appearance and not the shape (benchmarks/RESULTS.md, "References chosen by
            alignment"; before centring it was -6 there).
        shape_weight: the shape share of the similarity for "appearance+shape" (in (0, 1)).
        shape: `ShapeConfig` of the descriptor (points, pairs, bins, seed).
    """

    backend: str = "efficientnet-lite0"
    backend_options: dict = field(default_factory=dict)
    image_size: int = 224
    device: str = field(default="cpu", metadata={"cache": False})
    batch_size: int = field(default=16, metadata={"cache": False})

    # the artifact keys keep the old name (`every9d.cache`): the rename does not invalidate them
    projection_frames: int | None = field(default=None, metadata={"key_name": "max_frames"})
    crop_margin: float = 0.1
    zbuffer_size: int = 192
    depth_eps: float = 0.02
    mask_threshold: float = 0.5
    max_views: int | None = 16
    normalize: bool = True
    pca_dim: int | None = None
    pca_mode: Literal["fixed", "video"] = "fixed"
    rotation_pooling: int = field(default=1, metadata={"omit_default": True})
    rotation_keep_plain: bool = field(default=False, metadata={"omit_default": True})

    embedding_frames: int = 32
    embedding_crop: bool = True
    embedding_source: Literal["frames", "projection"] = "frames"
    embedding: Literal["appearance", "appearance+shape", "shape"] = "appearance+shape"
    shape_weight: float = 0.2
    shape: ShapeConfig = field(default_factory=ShapeConfig)
    background: Literal["keep", "fill"] = "fill"
    background_dilation: float = 0.02

    def __post_init__(self):
        if self.image_size < 16:
            raise InputError(f"FeatureConfig.image_size: expected >= 16 pixels, got {self.image_size}")
        if self.batch_size < 1:
            raise InputError(f"FeatureConfig.batch_size: expected >= 1, got {self.batch_size}")
        if self.zbuffer_size < 8:
            raise InputError(f"FeatureConfig.zbuffer_size: expected >= 8 pixels, got {self.zbuffer_size}")
        if self.max_views is not None and self.max_views < 1:
            raise InputError(f"FeatureConfig.max_views: expected >= 1 or None, got {self.max_views}")
        if self.projection_frames is not None and self.projection_frames < 1:
            raise InputError(f"FeatureConfig.projection_frames: expected >= 1 or None, got {self.projection_frames}")
        if self.pca_dim is not None and self.pca_dim < 1:
            raise InputError(f"FeatureConfig.pca_dim: expected >= 1 or None, got {self.pca_dim}")
        if self.rotation_pooling not in (1, 2, 4):
            raise InputError(f"FeatureConfig.rotation_pooling: expected 1, 2 or 4, got {self.rotation_pooling}")
        if self.rotation_keep_plain and self.rotation_pooling == 1:
            raise InputError(
                "FeatureConfig.rotation_keep_plain: needs rotation_pooling 2 or 4 (there is no pooled map)"
            )
        if self.embedding_frames < 1:
            raise InputError(f"FeatureConfig.embedding_frames: expected >= 1, got {self.embedding_frames}")
        if not 0.0 <= self.mask_threshold <= 1.0:
            raise InputError(f"FeatureConfig.mask_threshold: expected a value in [0, 1], got {self.mask_threshold}")
        if self.crop_margin < 0:
            raise InputError(f"FeatureConfig.crop_margin: expected >= 0, got {self.crop_margin}")
        if not 0.0 < self.shape_weight < 1.0:
            raise InputError(f"FeatureConfig.shape_weight: expected a value in (0, 1), got {self.shape_weight}")
        if isinstance(self.shape, dict):
            object.__setattr__(self, "shape", ShapeConfig(**self.shape))
        if not 0.0 <= self.background_dilation < 0.5:
            raise InputError(
                f"FeatureConfig.background_dilation: expected a value in [0, 0.5), got {self.background_dilation}"
            )
        check_literals(self)
        from every9d.features.backends import BACKENDS

        BACKENDS.entry(self.backend)  # an unknown backend fails here, naming the known ones
        if not isinstance(self.backend_options, dict):
            raise InputError(
                f"FeatureConfig.backend_options: expected a dict, got {type(self.backend_options).__name__}"
            )

    def extractor_options(self) -> dict:
        """Keyword options for `get_extractor(self.backend, **options)`."""
        return {
            "image_size": self.image_size,
            "device": self.device,
            "batch_size": self.batch_size,
            **self.backend_options,
        }
