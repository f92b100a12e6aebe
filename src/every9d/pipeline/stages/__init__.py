"""The five stages of the canonicalization loop, as functions on a `Workspace`.

    reconstruct  per video: cameras + masked cloud, coarse surface with multi-view features, embedding
    cluster      per iteration: spherical k-means of the embeddings (or ground-truth categories),
                 one reference per cluster (medoid or random)
    annotate     a person (or the simulation) gives each reference's 9D pose; the reference is
                 accepted with it
    align        per video: ref_from_src to its cluster's annotated reference, pose propagated
    verify       per video: accept / skip (re-clustered next iteration) / filter (leaves for good);
                 the audited fast lane (`audit`) accepts what a verified random sample certifies

Work items are frozen task dataclasses (`every9d.pipeline.tasks`) run on an executor; the driver
(`every9d.pipeline.driver`) records each result as it arrives. Every stage only picks items that are not
done yet, so rerunning after a crash neither loses nor duplicates anything.
"""

from every9d.loop import GROUPINGS
from every9d.pipeline.stages.align import run_align
from every9d.pipeline.stages.annotate import (
    PendingReference,
    annotate_reference,
    check_annotation,
    import_annotations,
    pending_references,
    review_reference,
    unannotate_reference,
    undoable_annotation,
)
from every9d.pipeline.stages.audit import AutoAcceptReport, audit_status, auto_accept, draw_audit, import_audit
from every9d.pipeline.stages.cluster import iteration_pool, load_embeddings, run_cluster
from every9d.pipeline.stages.reconstruct import init_workspace, run_reconstruct
from every9d.pipeline.stages.verify import (
    SECOND_OPINION_REASON,
    decide,
    import_decisions,
    pending_verification,
    record_decision,
    take_second_opinion,
    undo_decision,
    undoable_decisions,
    verification_queue,
)

__all__ = [
    "GROUPINGS",
    "SECOND_OPINION_REASON",
    "AutoAcceptReport",
    "PendingReference",
    "annotate_reference",
    "audit_status",
    "auto_accept",
    "draw_audit",
    "import_audit",
    "check_annotation",
    "decide",
    "import_annotations",
    "import_decisions",
    "init_workspace",
    "iteration_pool",
    "load_embeddings",
    "pending_references",
    "pending_verification",
    "record_decision",
    "review_reference",
    "run_align",
    "run_cluster",
    "run_reconstruct",
    "take_second_opinion",
    "unannotate_reference",
    "undoable_annotation",
    "undo_decision",
    "undoable_decisions",
    "verification_queue",
]
