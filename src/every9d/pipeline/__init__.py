"""The canonicalization loop: workspace, stages, executors, simulated annotator/verifier.

    from every9d.pipeline import Workspace, init_workspace, run_reconstruct, run_cluster, run_align
    ws, _, _ = init_workspace("ws", "world", "synth")
    run_reconstruct(ws); run_cluster(ws, budget=12)
    simulate_annotations(ws); run_align(ws); simulate_verification(ws); next_iteration(ws)

Modules: `config` (PipelineConfig), `workspace` (the only SQL; `workspace.stored`: the records it returns),
`artifacts` (file formats of the pipeline's own artifacts), `tasks` (frozen task/result types and the
worker functions), `driver` (running a stage), `imports` (JSONL parsers), `stages` (one module per
stage), `poses`, `iterate`, `export` (the accepted videos, streamed), `status`, `simulation`. The dataset
export is `every9d.export`, the demo `every9d.demo`. Heavy modules (reconstruction,
features, alignment) are imported inside the work functions.
"""

from every9d.pipeline.config import PipelineConfig
from every9d.pipeline.executors import ProcessExecutor, RayExecutor, SerialExecutor, make_executor
from every9d.pipeline.export import accepted_videos
from every9d.pipeline.iterate import next_iteration, run_simulated_loop
from every9d.pipeline.simulation import simulate_annotations, simulate_verification
from every9d.pipeline.stages import (
    annotate_reference,
    decide,
    import_annotations,
    import_decisions,
    init_workspace,
    pending_references,
    pending_verification,
    run_align,
    run_cluster,
    run_reconstruct,
    verification_queue,
)
from every9d.pipeline.workspace import Workspace, WorkspaceError

__all__ = [
    "PipelineConfig",
    "ProcessExecutor",
    "RayExecutor",
    "SerialExecutor",
    "make_executor",
    "accepted_videos",
    "next_iteration",
    "run_simulated_loop",
    "simulate_annotations",
    "simulate_verification",
    "annotate_reference",
    "decide",
    "import_annotations",
    "import_decisions",
    "init_workspace",
    "pending_references",
    "pending_verification",
    "verification_queue",
    "run_align",
    "run_cluster",
    "run_reconstruct",
    "Workspace",
    "WorkspaceError",
]
