"""The loop's variants by name: each is a set of pipeline settings, so a variant is measured by the same code
that would ship it (`benchmarks/bench_design.py --variant NAME`) and a user turns it on with the same
settings (`every9d init WS ... --set SECTION.FIELD=VALUE`).

"default" is what ships. An *ablation* turns off one adopted part of the default loop (to see what it
buys); an *experimental* variant was measured and not adopted (the RESULTS section says why). Nothing
here changes a default: that is `PipelineConfig`'s, and a variant adopted moves its settings there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from every9d.errors import InputError

Status = Literal["default", "ablation", "experimental"]


@dataclass(frozen=True)
class Variant:
    name: str
    settings: tuple[tuple[str, object], ...]  # (SECTION.FIELD, value): the overrides of the defaults
    status: Status
    summary: str
    results: str = ""  # the section of benchmarks/RESULTS.md that measured it

    def overrides(self) -> list[str]:
        """The settings as `--set` strings (`pipeline.config.parse_overrides`)."""
        import json

        return [f"{k}={json.dumps(v)}" for k, v in self.settings]


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("default", (), "default", "the shipped loop"),
        Variant(
            "no-verified",
            (("multi.verified", 0),),
            "ablation",
            "later iterations align only to the iteration's annotated references, not to accepted neighbours",
            "Two accepted neighbours as candidates (the current default), and what did not help with them",
        ),
        Variant(
            "plain-medoid",
            (("references.candidates", 1),),
            "ablation",
            "each cluster's medoid is its reference (no choice among central members by alignment)",
            "References chosen by alignment, and the shape descriptor in the embedding (defaults since the previous session)",
        ),
        Variant(
            "no-cycle-vote",
            (("consistency.vote", False),),
            "ablation",
            "the cycle checks flag members but do not move any",
            "The cycle checks vote (4 partners per member, the default since this session)",
        ),
        Variant(
            "uncentred",
            (("kmeans.center", False),),
            "ablation",
            "k-means and the medoids see the raw embeddings (the pool's mean direction kept)",
            "Centred embeddings and verified videos as references (defaults since; measured with the appearance embedding and plain medoids)",
        ),
        Variant(
            "closer-compete",
            (("multi.closer_compete", True),),
            "experimental",
            "the own reference is protected only from candidates less similar to the video than it",
            "Two rules for the second iteration's candidates (measured, neither adopted)",
        ),
        Variant(
            "most-confident",
            (("multi.keep_own_above", 1.0),),
            "experimental",
            "always the most confident candidate, never the own reference by priority",
            "Always the most confident candidate, re-tested over ten draws (measured, not adopted)",
        ),
        Variant(
            "candidate-vote",
            (("multi.rule", "vote"),),
            "experimental",
            "a video's candidates vote on its placement like the cycle checks (multi.rule=vote)",
            "Two accepted neighbours as candidates (the current default), and what did not help with them",
        ),
        Variant(
            "whiten-first",
            (("kmeans.whiten", "first"),),
            "experimental",
            "k-means and the medoids of the first iteration see whitened embeddings",
            "Whitened embeddings for k-means (`KMeansConfig.whiten`, measured, off by default)",
        ),
        Variant(
            "whiten-all",
            (("kmeans.whiten", "all"),),
            "experimental",
            "every iteration's k-means and medoids see whitened embeddings",
            "Whitened embeddings for k-means (`KMeansConfig.whiten`, measured, off by default)",
        ),
        Variant(
            "three-references",
            (("multi.n_references", 3),),
            "experimental",
            "each video is also aligned to the two other annotated references nearest to it",
            "Multi-reference alignment and cluster consistency",
        ),
    )
}


def variant(name: str) -> Variant:
    """The variant named `name`; an unknown name is an InputError listing the known ones."""
    if name not in VARIANTS:
        raise InputError(f"variant {name!r}: expected one of {', '.join(VARIANTS)}")
    return VARIANTS[name]
