"""The loop's rules as a workspace-free policy (`every9d.loop.policy`): the pipeline's stages and the
design benchmarks call the same functions; the loop's measured variants by name (`every9d.loop.variants`)."""

from every9d.loop.policy import (
    ACCEPT_DEG,
    GROUPINGS,
    REFERENCE_METHODS,
    Gate,
    Grouping,
    Partition,
    ReferenceMethod,
    align_gate,
    candidate_order,
    iteration_pool,
    loop_draw,
    partition_pool,
    queue_key,
    simulated_verdict,
    undecided_at_close,
    verified_bank,
)
from every9d.loop.variants import VARIANTS, Variant, variant

__all__ = [
    "ACCEPT_DEG",
    "GROUPINGS",
    "REFERENCE_METHODS",
    "Gate",
    "Grouping",
    "Partition",
    "ReferenceMethod",
    "align_gate",
    "candidate_order",
    "iteration_pool",
    "loop_draw",
    "partition_pool",
    "queue_key",
    "simulated_verdict",
    "undecided_at_close",
    "verified_bank",
    "VARIANTS",
    "Variant",
    "variant",
]
