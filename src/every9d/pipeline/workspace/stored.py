"""What the workspace stores, as typed records (frozen dataclasses). `Workspace` returns these and only
these; transforms come back as `Similarity` with their frames named (`every9d.geometry.frame_names`)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from every9d.cache import json_default
from every9d.errors import InputError
from every9d.geometry import Similarity
from every9d.loop.policy import DecisionKind

Status = Literal["pending", "done", "failed"]
PoseKind = Literal["reference", "aligned"]
STATUSES: tuple[Status, ...] = ("pending", "done", "failed")
POSE_KINDS: tuple[PoseKind, ...] = ("reference", "aligned")


def transform_json(T: Similarity) -> str:
    """A named transform as stored: {"dst", "src", "R", "t", "scale"} (exact floats)."""
    if not T.dst or not T.src:
        raise InputError(f"cannot store the unnamed transform {T.name}: name its frames (every9d.geometry.frame_names)")
    return json.dumps(T.to_dict(), default=json_default)


def transform_from_json(text: str) -> Similarity:
    return Similarity.from_dict(json.loads(text))


@dataclass(frozen=True)
class Video:
    video_id: str
    category: str
    source: str
    format: str
    n_frames: int | None


@dataclass(frozen=True)
class StageRow:
    """One video's state in one stage (and iteration); `artifacts` names its files (stage-specific keys)."""

    video_id: str
    status: Status
    error: str | None = None
    artifacts: dict = field(default_factory=dict)

    @property
    def done(self) -> bool:
        return self.status == "done"


@dataclass(frozen=True)
class IterationInfo:
    iteration: int
    status: Literal["open", "closed"]
    k: int | None
    budget: int | None
    grouping: str | None
    reference_method: str | None
    seed: int | None
    started_at: str
    closed_at: str | None


@dataclass(frozen=True)
class Cluster:
    iteration: int
    cluster: int
    reference_video: str
    size: int
    category: str = ""


@dataclass(frozen=True)
class Annotation:
    """A reference annotation: rigid `world_from_obj` (world:<video>_from_obj, columns of R = LEFT/BACK/TOP,
    t = box centre) and extent (3,), who gave it, from where, and the seconds it took (None if unknown)."""

    video_id: str
    iteration: int
    world_from_obj: Similarity
    extent: np.ndarray
    who: str
    source: str
    seconds: float | None = None
    annotated_at: str = ""


@dataclass(frozen=True)
class AlignmentRecord:
    """A video's alignment to its reference in one iteration: `ref_from_src` (world:<ref>_from_world:<video>)
    when ok, else `reason` says why not."""

    video_id: str
    iteration: int
    reference: str
    ok: bool
    reason: str | None
    ref_from_src: Similarity | None
    scores: dict
    confidence: float | None


@dataclass(frozen=True)
class PoseRecord:
    """A video's 9D annotation in one iteration: rigid world:<video>_from_obj and extent; `kind` says
    whether a person annotated it ("reference") or alignment propagated it ("aligned")."""

    video_id: str
    iteration: int
    kind: PoseKind
    world_from_obj: Similarity
    extent: np.ndarray
    n_frames: int


@dataclass(frozen=True)
class SecondOpinion:
    """Another placement of an aligned video that the verification page offers beside the shown pose:
    `kind` says which ("top reversed": the pose turned half about a horizontal object axis, refined;
    "other channels": the other appearance channel set's alignment, `AlignConfig.pooled_choice`; "own
    alignment": the video's own alignment where its cluster's cycle vote placed it otherwise); rigid
    world:<video>_from_obj, its extent, and the alignment objective's total (lower is better; None where
    not comparable)."""

    video_id: str
    iteration: int
    kind: str
    world_from_obj: Similarity
    extent: np.ndarray
    total: float | None = None


# How a person made a recorded action: one item at a time, a grid page, a review of an annotation, an
# audit item, a file import; "simulated" (the simulated annotator or verifier: never human time) and
# "unknown" (recorded before the ledger).
EffortMode = Literal["single", "grid", "review", "audit", "file", "simulated", "unknown"]
EFFORT_MODES: tuple[EffortMode, ...] = ("single", "grid", "review", "audit", "file", "simulated", "unknown")
EffortAction = Literal["annotation", "review", "decision", "undo"]
EFFORT_ACTIONS: tuple[EffortAction, ...] = ("annotation", "review", "decision", "undo")
# How a decision was made: by a person (or the simulation) in one of the modes above, by the audited
# fast lane ("auto"), or by the pipeline itself (a failed alignment's skip, an iteration's close)
DecisionMode = Literal["single", "grid", "review", "audit", "file", "simulated", "unknown", "auto", "pipeline"]
DECISION_MODES: tuple[DecisionMode, ...] = (*EFFORT_MODES, "auto", "pipeline")


@dataclass(frozen=True)
class Decision:
    """A video's verification decision in one iteration; `mode` says how it was made and `seconds` what
    it cost the person (None: not measured)."""

    video_id: str
    iteration: int
    decision: DecisionKind
    reason: str | None
    who: str
    decided_at: str = ""
    mode: DecisionMode | None = None
    seconds: float | None = None

    @property
    def auto(self) -> bool:
        return self.mode == "auto"


@dataclass(frozen=True)
class EffortEntry:
    """One human action in the ledger (append-only): who did what, how, on which item, with what
    outcome (the decision, the review's verdict, the annotation's source) and the seconds it took."""

    action: EffortAction
    mode: EffortMode
    who: str
    iteration: int | None
    video_id: str | None
    outcome: str | None
    seconds: float | None
    at: str = ""
    batch: str | None = None  # the request it came with (a grid page's decisions share one)

    @property
    def simulated(self) -> bool:
        return self.mode == "simulated"

    @property
    def tool(self) -> str:
        """Where it was done: the annotation tool, the verification tool, a file import, the simulation."""
        if self.mode in ("file", "simulated", "unknown"):
            return {"file": "file import", "simulated": "simulation", "unknown": "unknown"}[self.mode]
        return "annotate" if self.action in ("annotation", "review") else "verify"


@dataclass(frozen=True)
class AuditInfo:
    """An iteration's audit: its population (the undecided, unflagged, posed alignments when it was
    first drawn, in a random order of `seed`) and how many of that order are drawn (the sample)."""

    iteration: int
    seed: int
    population: int
    drawn: int
    drawn_at: str = ""


@dataclass(frozen=True)
class AutoAccept:
    """One auto-acceptance: the threshold the audit allowed, its bound, the verdicts behind it, and the
    number of items accepted at or above it."""

    iteration: int
    threshold: float
    bound: float
    max_error: float
    audited: int
    errors: int
    accepted: int
    at: str = ""


@dataclass(frozen=True)
class QueueRow:
    """A video awaiting verification: its alignment's reference (the one that won, with several candidates),
    whether it has a pose to accept, its confidence, when it failed, why, and whether the cluster's cycle
    checks flagged it or placed it through another member (read with one query, without parsing any transform)."""

    video_id: str
    reference: str | None
    ok: bool
    confidence: float | None
    reason: str | None
    flagged: bool | None = None  # the cluster cycle checks: True = inconsistent (a likely skip), None = unchecked
    via: str | None = None  # the member whose cycle the checks' vote took its placement from (None: its own)
    audit: bool = False  # drawn into the iteration's audit sample (`every9d audit`): verified first


LeaseTool = Literal["annotate", "review", "verify"]
LEASE_TOOLS: tuple[LeaseTool, ...] = ("annotate", "review", "verify")
ReviewVerdict = Literal["confirm", "correct"]
REVIEW_VERDICTS: tuple[ReviewVerdict, ...] = ("confirm", "correct")


@dataclass(frozen=True)
class Lease:
    """An item of a tool's queue shown to one page (`holder`, one browser tab or viewer client) of
    person `who` until `expires_at` (unix seconds); nobody else is shown it meanwhile."""

    tool: LeaseTool
    iteration: int
    video_id: str
    holder: str
    who: str
    expires_at: float


@dataclass(frozen=True)
class Review:
    """A second person's review of a reference annotation: `verdict` "confirm" (the reviewer's record
    equals the original) or "correct" (the reviewer's record replaced the annotation). Both records are
    kept: `original` as it was when reviewed, and the reviewer's `world_from_obj`/`extent`."""

    video_id: str
    iteration: int
    verdict: ReviewVerdict
    original: Annotation
    world_from_obj: Similarity
    extent: np.ndarray
    who: str
    seconds: float | None = None
    reviewed_at: str = ""


@dataclass(frozen=True)
class AcceptedVideo:
    """A video whose latest decision is accept, with what an export needs of it (read in one query):
    its pose of that iteration (None if the workspace lacks it), the reference and confidence of its
    alignment there (None for an annotated reference) and its reconstruct stage's artifacts."""

    video_id: str
    category: str
    decision: Decision
    pose: PoseRecord | None
    reference: str | None = None
    confidence: float | None = None
    recon_artifacts: dict = field(default_factory=dict)
