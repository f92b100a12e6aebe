"""The pipeline's own artifact types, each owning its file format (the per-video arrays are
`ObjectReconstruction` and `FeaturedSurface`, which own theirs).

- `VideoArtifacts`: which files of a video's folder hold its reconstruction, featured surface and
  embedding (recorded in the workspace when the reconstruct stage is done).
- `AlignResult`: one alignment and the pose it propagates, cached as `align-<key>.json` in the source
  video's folder (schema "every9d.alignment", version 1) so that workspaces sharing artifacts reuse the
  same pair's alignment; transforms are stored with their frames named.
- `PairAlignment`: one pair's `alignment.Alignment`, cached as `pair-<key>.json` in the source video's
  folder (schema "every9d.pair-alignment", version 1), so that the steps aligning the same pair (the
  reference choice, the alignment to several references, the cycle checks) compute it once.
- `FramePoses`: per-frame 9D poses, `cam_from_obj = cam_from_world @ world_from_obj`. Not stored: they
  follow from the reconstruction's cameras and the workspace's pose record.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from every9d.alignment.align import Alignment
from every9d.cache import config_key, load_json, save_json
from every9d.errors import InputError
from every9d.geometry import Camera, Pose9D, Similarity

# Part of every pipeline artifact key: bump when a stage's output for the same inputs changes.
ARTIFACT_VERSION = "2"


def artifact_name(stage: str, key: object, ext: str) -> str:
    """The file name `every9d.cache.cached` uses for (stage, key)."""
    return f"{stage}-{config_key(key, ARTIFACT_VERSION)}.{ext}"


@dataclass(frozen=True)
class VideoArtifacts:
    """File names (in the video's artifact folder) of the reconstruct stage's outputs."""

    recon: str
    surface: str
    embedding: str

    def to_dict(self) -> dict:
        return {"recon": self.recon, "surface": self.surface, "embedding": self.embedding}

    @classmethod
    def from_dict(cls, d: dict, video_id: str = "") -> VideoArtifacts:
        try:
            return cls(str(d["recon"]), str(d["surface"]), str(d["embedding"]))
        except KeyError as exc:
            raise InputError(
                f"video '{video_id}': reconstruct stage record lacks the {exc} artifact; "
                "rerun `every9d reconstruct WS --rebuild`"
            ) from exc


@dataclass(frozen=True)
class AlignResult:
    """What aligning a video to its reference produced.

    ok: False when the pair could not be aligned (`reason` says why; transforms and extent are None).
    confidence: that the propagated pose is right (`alignment.confidence.pose_confidence`: the pair's
    statistics and its TOP reversal's gap, both in `scores` as "pair_confidence" and "reversal_gap"; the
    pair's confidence where no reversal could be placed, or in a result made before the pose model).
    ref_from_src: world:<reference>_from_world:<video>; world_from_obj: rigid world:<video>_from_obj of
    the propagated pose, extent (3,) refit on the video's own cloud; n_frames: frames of its reconstruction.
    pairs: (read, computed) pair alignments of the run that produced it (`tasks.PairCache`); it describes
    that run, not the result, so it is neither saved nor compared ((0, 0) when loaded).
    second: the second opinion the verification page offers (`alignment.second_placement`, propagated):
    {"kind", "world_from_obj", "extent", "total"} (total None for another channel set's placement, scored by
    other features), or None (not asked for, not ok, or a version 1 file).
    """

    video_id: str
    reference: str
    ok: bool
    reason: str = ""
    confidence: float = 0.0
    scores: dict = field(default_factory=dict)
    ref_from_src: Similarity | None = None
    world_from_obj: Similarity | None = None
    extent: np.ndarray | None = None
    n_frames: int = 0
    pairs: tuple[int, int] = field(default=(0, 0), compare=False)
    second: dict | None = None

    SCHEMA = "every9d.alignment"
    VERSION = 2

    def save(self, path: str | Path) -> None:
        save_json(
            path,
            self.SCHEMA,
            self.VERSION,
            {
                "video_id": self.video_id,
                "reference": self.reference,
                "ok": self.ok,
                "reason": self.reason,
                "confidence": self.confidence,
                "scores": self.scores,
                "n_frames": self.n_frames,
                "ref_from_src": None if self.ref_from_src is None else self.ref_from_src.to_dict(),
                "world_from_obj": None if self.world_from_obj is None else self.world_from_obj.to_dict(),
                "extent": None if self.extent is None else np.asarray(self.extent, float).tolist(),
                "second": None
                if self.second is None
                else {
                    "kind": self.second["kind"],
                    "world_from_obj": self.second["world_from_obj"].to_dict(),
                    "extent": np.asarray(self.second["extent"], float).tolist(),
                    "total": None if self.second["total"] is None else float(self.second["total"]),
                },
            },
        )

    @classmethod
    def load(cls, path: str | Path) -> AlignResult:
        d = load_json(path, cls.SCHEMA, (1, cls.VERSION))
        try:
            return cls(
                video_id=d["video_id"],
                reference=d["reference"],
                ok=bool(d["ok"]),
                reason=d["reason"],
                confidence=float(d["confidence"]),
                scores=dict(d["scores"]),
                n_frames=int(d["n_frames"]),
                ref_from_src=None if d["ref_from_src"] is None else Similarity.from_dict(d["ref_from_src"]),
                world_from_obj=None if d["world_from_obj"] is None else Similarity.from_dict(d["world_from_obj"]),
                extent=None if d["extent"] is None else np.asarray(d["extent"], dtype=np.float64),
                second=None
                if d.get("second") is None
                else {
                    "kind": str(d["second"]["kind"]),
                    "world_from_obj": Similarity.from_dict(d["second"]["world_from_obj"]),
                    "extent": np.asarray(d["second"]["extent"], dtype=np.float64),
                    "total": None if d["second"]["total"] is None else float(d["second"]["total"]),
                },
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{path}: malformed alignment artifact ({exc}); delete it to recompute") from exc


@dataclass(frozen=True)
class PairAlignment:
    """One `alignment.align(src, ref, config)` as a file: every field of the `Alignment`, the timings
    of the run that computed it included."""

    alignment: Alignment

    SCHEMA = "every9d.pair-alignment"
    VERSION = 1

    def save(self, path: str | Path) -> None:
        save_json(path, self.SCHEMA, self.VERSION, {"alignment": self.alignment.to_dict()})

    @classmethod
    def load(cls, path: str | Path) -> PairAlignment:
        d = load_json(path, cls.SCHEMA, (cls.VERSION,))
        try:
            return cls(Alignment.from_dict(d["alignment"]))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(f"{path}: malformed pair alignment ({exc}); delete it to recompute") from exc


@dataclass(frozen=True)
class FramePoses:
    """Per-frame 9D poses of one video: frame_numbers (F,), R (F, 3, 3) and t (F, 3) of cam_from_obj,
    extent (3,), in the units of the video's reconstruction."""

    video_id: str
    frame_numbers: np.ndarray
    R: np.ndarray
    t: np.ndarray
    extent: np.ndarray

    @classmethod
    def compose(
        cls, video_id: str, frame_numbers, cameras: list[Camera], world_from_obj: Similarity, extent
    ) -> FramePoses:
        poses = [Pose9D.from_transforms(c.cam_from_world, world_from_obj, extent) for c in cameras]
        return cls(
            video_id=video_id,
            frame_numbers=np.asarray(frame_numbers, np.int64),
            R=np.stack([p.R for p in poses]) if poses else np.zeros((0, 3, 3)),
            t=np.stack([p.t for p in poses]) if poses else np.zeros((0, 3)),
            extent=np.asarray(extent, np.float64) * world_from_obj.scale,
        )

    def __len__(self) -> int:
        return len(self.frame_numbers)

    def records(self, category: str) -> list[dict]:
        """Evaluator records (`every9d.evaluation` JSONL format), one per frame."""
        extent = self.extent.tolist()
        return [
            {
                "image_id": f"{self.video_id}/{int(f)}",
                "category": category,
                "R": R.tolist(),
                "t": t.tolist(),
                "extent": extent,
            }
            for f, R, t in zip(self.frame_numbers, self.R, self.t)
        ]
