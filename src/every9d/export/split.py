"""The paper's train/test split, deterministic for a seed and stable when videos are added.

The paper (supplementary "Dataset details"): categories with at least 10 accepted videos are
evaluated; from each, 5 random videos form the test split (16 uniformly sampled frames each, cropped by
the mask's box); every other video trains, and training keeps every category.

How "random" is drawn here, so that it is reproducible and stable:
- every video gets a rank, the SHA-256 of "every9d-split:<seed>:<video_id>" read as an integer; a
  video's rank does not depend on which other videos exist;
- in an evaluated category the test videos are, in this order: the previous split's test videos of that
  category that are still accepted (kept, lowest rank first, at most `test_videos`); then videos the
  previous split did not list at all (new since the last export: nobody trained on them), lowest rank
  first; then, only if still short, previous training videos, lowest rank first (reported as
  `moved_from_train`: a model trained on the previous export has seen them);
- without a previous split that is simply the `test_videos` lowest-ranked videos of the category.

A previous test video goes back to training only when its category is no longer evaluated (videos were
rejected since) or `test_videos` was lowered; both are reported (`released_to_train`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from every9d.errors import InputError

SPLIT_FILE = "split.json"
METHOD = (
    "Categories with >= min_videos accepted videos are evaluated. In each, the test videos are the previous "
    "split's test videos still accepted, then new videos, then previous training videos, each group ordered by "
    "rank = int(sha256('every9d-split:<seed>:<video_id>')), lowest first, up to test_videos. test_frames frames "
    "per test video are sampled uniformly among its frames with a non-empty mask. All other videos train."
)


def video_rank(seed: int, video_id: str) -> int:
    """The video's place in the seed's random order (independent of the other videos)."""
    return int.from_bytes(hashlib.sha256(f"every9d-split:{int(seed)}:{video_id}".encode()).digest(), "big")


@dataclass(frozen=True)
class SplitPlan:
    """A drawn split. `test`/`train`: video id -> category; the history lists say what changed."""

    train: dict[str, str]
    test: dict[str, str]
    evaluated_categories: list[str]
    seed: int
    min_videos: int
    test_videos: int
    kept: list[str] = field(default_factory=list)
    drawn: list[str] = field(default_factory=list)
    moved_from_train: list[str] = field(default_factory=list)
    released_to_train: list[str] = field(default_factory=list)

    def split_of(self, video_id: str) -> str:
        if video_id in self.test:
            return "test"
        if video_id in self.train:
            return "train"
        raise InputError(f"video {video_id!r} is not in the split (not among the accepted videos)")


def draw_split(
    catalog: Mapping[str, str],
    seed: int = 0,
    min_videos: int = 10,
    test_videos: int = 5,
    previous: Mapping | None = None,
    evaluable=lambda category: True,
) -> SplitPlan:
    """Draw the split of the accepted videos `catalog` (video id -> category); see the module docstring.

    `previous` is a split.json already read (`read_split`); `evaluable(category)` may exclude categories
    that cannot be evaluated (no orientation rule) from evaluation while they still train.
    """
    if previous is not None and int(previous["seed"]) != int(seed):
        raise InputError(
            f"{SPLIT_FILE}: the existing split was drawn with seed {previous['seed']}, this export asks for "
            f"seed {seed}: use seed {previous['seed']} to keep its test videos, or ask for a new split (--resplit)"
        )
    by_cat: dict[str, list[str]] = {}
    for vid, cat in catalog.items():
        by_cat.setdefault(cat, []).append(vid)
    prev_test = set(previous["test"]) if previous is not None else set()
    prev_train = set(previous["train"]) if previous is not None else set()
    rank = lambda v: video_rank(seed, v)  # noqa: E731
    evaluated = sorted(c for c, vids in by_cat.items() if len(vids) >= min_videos and evaluable(c))
    test: dict[str, str] = {}
    kept: list[str] = []
    drawn: list[str] = []
    moved: list[str] = []
    for cat in evaluated:
        vids = sorted(by_cat[cat], key=rank)
        old = [v for v in vids if v in prev_test][:test_videos]
        new = [v for v in vids if v not in prev_test and v not in prev_train]
        trained = [v for v in vids if v in prev_train and v not in prev_test]
        chosen = (old + new + trained)[:test_videos]
        for v in chosen:
            test[v] = cat
            (kept if v in prev_test else moved if v in prev_train else drawn).append(v)
    train = {v: c for v, c in catalog.items() if v not in test}
    released = sorted(v for v in prev_test if v in train)
    return SplitPlan(
        train=train,
        test=test,
        evaluated_categories=evaluated,
        seed=int(seed),
        min_videos=int(min_videos),
        test_videos=int(test_videos),
        kept=sorted(kept),
        drawn=sorted(drawn),
        moved_from_train=sorted(moved),
        released_to_train=released,
    )


def split_document(plan: SplitPlan, train_ids, test_ids, test_frames: int) -> dict:
    """split.json's content for the videos actually exported (a video that failed is in neither list)."""
    test_ids = sorted(test_ids)
    by_cat: dict[str, list[str]] = {c: [] for c in plan.evaluated_categories}
    for v in test_ids:
        by_cat.setdefault(plan.test[v], []).append(v)
    return {
        "schema_version": 1,
        "train": sorted(train_ids),
        "test": test_ids,
        "evaluated_categories": list(plan.evaluated_categories),
        "seed": plan.seed,
        "min_videos": plan.min_videos,
        "test_videos": plan.test_videos,
        "test_frames": int(test_frames),
        "test_by_category": by_cat,
        "method": METHOD,
        "history": {
            "kept": plan.kept,
            "drawn": plan.drawn,
            "moved_from_train": plan.moved_from_train,
            "released_to_train": plan.released_to_train,
        },
    }


def read_split(path: Path) -> dict:
    """Read and check a split.json (InputError naming the file and the field)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a readable JSON file ({exc})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: expected a JSON object with train, test, evaluated_categories, seed, min_videos")
    for key in ("train", "test", "evaluated_categories"):
        if not isinstance(doc.get(key), list) or not all(isinstance(v, str) for v in doc[key]):
            raise InputError(f"{path}: field {key!r} must be a list of strings")
    for key in ("seed", "min_videos"):
        if isinstance(doc.get(key), bool) or not isinstance(doc.get(key), int):
            raise InputError(f"{path}: field {key!r} must be an integer")
    both = set(doc["train"]) & set(doc["test"])
    if both:
        raise InputError(f"{path}: {len(both)} videos are in both train and test, e.g. {sorted(both)[0]!r}")
    return doc
