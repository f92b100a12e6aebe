"""`every9d init | reconstruct | cluster | annotate | align | verify | audit | iterate | status | effort |
references | export`:
the canonicalization loop on a workspace directory."""

from __future__ import annotations

from pathlib import Path

import typer

from every9d.data.loaders import FORMATS
from every9d.errors import InputError
from every9d.features.backends import BACKENDS as FEATURE_BACKENDS
from every9d.loop import Grouping, ReferenceMethod
from every9d.loop.audit import DEFAULT_MAX_ERROR
from every9d.pipeline.config import PipelineConfig
from every9d.reconstruction.backends import BACKENDS as RECON_BACKENDS
from every9d.tools.server import DEFAULT_ANNOTATE_PORT, DEFAULT_HOST, DEFAULT_VERIFY_PORT

WS_ARG = typer.Argument(..., help="Workspace directory (created by `every9d init`).")
WORKERS_OPT = typer.Option(None, "--workers", help="Local worker processes (default: all cores; 1 = in this process).")
EXECUTOR_OPT = typer.Option("local", "--executor", help="local (process pool) or ray.")
ADDRESS_OPT = typer.Option(None, "--address", help="Ray cluster address (e.g. auto, ray://host:10001).")
HOST_HELP = "Address the tool listens on (default loopback); any other address needs --token."
TOKEN_HELP = "Secret that every request must carry (the printed URL has it); required for a non-loopback --host."


def _executor(executor: str, workers: int | None, address: str | None):
    from every9d.pipeline.executors import make_executor

    if executor != "ray" and address:
        raise InputError("--address is only used with --executor ray")
    return make_executor(executor, workers, address)


def _open(ws: Path):
    from every9d.pipeline.workspace import Workspace

    return Workspace.open(ws)


def _print_notes(notes):
    for n in notes:
        print(f"  {n}")


def _record_human_stage(ws: Path, stage: str, from_file: Path | None, simulate: bool, who: str) -> None:
    """The two stages a person does (annotate references, verify alignments): from a JSONL file, or
    by the simulated annotator/verifier on synthetic ground truth."""
    from every9d.pipeline import simulation, stages

    if (from_file is None) == (not simulate):
        raise InputError(f"{stage}: give exactly one of --from-file F or --simulate")
    w = _open(ws)
    simulate_fn, import_fn, noun, verb = {
        "annotate": (
            simulation.simulate_annotations,
            stages.import_annotations,
            "annotation",
            "annotated {n} references",
        ),
        "verify": (simulation.simulate_verification, stages.import_decisions, "verification", "recorded {n} decisions"),
    }[stage]
    if simulate:
        print(simulate_fn(w, progress=True).summary(noun))
        return
    n, notes = import_fn(w, from_file, who)
    if n == 0:
        why = (
            f" ({notes[0]}{f'; and {len(notes) - 1} more' if len(notes) > 1 else ''})"
            if notes
            else " (the file has no lines)"
        )
        raise InputError(f"{from_file}: nothing applied{why}")
    print(verb.format(n=n) + f" from {from_file}")
    _print_notes(notes)


def _serve(start, what: str, ws: Path, config) -> None:
    """Start a browser tool, print its URL, serve until Ctrl-C (or SIGTERM)."""
    import signal
    import threading

    from every9d.tools.server import shareable_urls

    server = start(ws, config)
    stop = threading.Event()
    try:  # from here on Ctrl-C stops the server, even one pressed the moment the URL appears
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        # a shell starts background jobs with SIGINT ignored, and Python then installs no handler: make
        # Ctrl-C (or kill -INT) stop the tool however it was started
        signal.signal(signal.SIGINT, signal.default_int_handler)
        # a wildcard host (0.0.0.0) is no address to open: print the host name and this machine's addresses
        first, *others = shareable_urls(config.host, server.port, config.token)
        also = f" (or {', '.join(others)})" if others else ""
        print(f"every9d {what} on {ws}: open {first}{also}  (Ctrl-C stops it)", flush=True)
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
        print(f"every9d {what} stopped", flush=True)


def _tool_options_unused(stage: str, **given) -> None:
    used = [name for name, value in given.items() if value]
    if used:
        raise InputError(f"{stage}: {', '.join(used)} apply to the browser tool, not to --from-file / --simulate")


def register(app: typer.Typer) -> None:
    @app.command("init")
    def init_cmd(
        ws: Path = WS_ARG,
        data: Path = typer.Option(..., "--data", help="Dataset root directory."),
        fmt: str = typer.Option("synth", "--format", help=f"Dataset format: {FORMATS.describe()}."),
        config: Path | None = typer.Option(
            None,
            "--config",
            help=f"JSON file of config overrides per section: {', '.join(PipelineConfig.sections())}.",
        ),
        artifacts: Path | None = typer.Option(
            None,
            "--artifacts",
            help="Share per-video artifacts with other workspaces in this directory (default WS/videos).",
        ),
        recon_backend: str | None = typer.Option(
            None, "--recon-backend", help=f"Reconstruction backend: {RECON_BACKENDS.describe()}."
        ),
        mask_source: str | None = typer.Option(
            None,
            "--mask-source",
            help="dataset (the data's masks), text (Grounding DINO + SAM) or orbit (no model: what the cameras orbit).",
        ),
        register_every: int | None = typer.Option(
            None,
            "--register-every",
            help="colmap backend: register every N-th of the frames SfM did not map to its model, so that they "
            "get a camera and a pose (1 = all; default 0 = none; reconstruction.colmap.register_every).",
        ),
        feature_backend: str | None = typer.Option(
            None, "--feature-backend", help=f"Feature backend: {FEATURE_BACKENDS.describe()}."
        ),
        weights: str | None = typer.Option(
            None, "--weights", help="Local folder or hub id of the feature backend's weights (dinov2/dinov3)."
        ),
        device: str | None = typer.Option(
            None, "--device", help="Torch device of the neural stages and alignment, e.g. cuda."
        ),
        depths: str | None = typer.Option(
            None, "--depths", help="Depth maps: auto (where present; default), on (required) or off (data.depths)."
        ),
        point_cloud: str | None = typer.Option(
            None,
            "--point-cloud",
            help="Point cloud: auto (densest present; default), dense, segmented, sparse or none.",
        ),
        undistort: bool | None = typer.Option(
            None,
            "--undistort/--no-undistort",
            help="Undistort frames and masks, adjusting K (default: the format's; on for uCO3D).",
        ),
        # the old spellings of the two flags stay accepted (the config fields were data.frame_stride/max_frames)
        load_stride: int | None = typer.Option(
            None, "--load-stride", "--frame-stride", help="Load every N-th annotated frame (data.load_stride)."
        ),
        load_frames: int | None = typer.Option(
            None, "--load-frames", "--max-frames", help="Then load at most N frames per video (data.load_frames)."
        ),
        settings: list[str] = typer.Option(
            [],
            "--set",
            help="Any config field: SECTION.FIELD=VALUE (repeatable), e.g. --set alignment.n_hypotheses=500.",
        ),
        check: bool = typer.Option(
            False,
            "--check",
            help="Only report which files are present, missing or malformed over the whole dataset; create nothing.",
        ),
    ):
        """Create a workspace for a dataset and register its videos (rerun to add new ones)."""
        from every9d.pipeline.config import PipelineConfig, load_config_file, parse_overrides
        from every9d.pipeline.stages.reconstruct import register_videos

        shortcuts = [
            f"{k}={v}"
            for k, v in (
                ("reconstruction.backend", recon_backend),
                ("reconstruction.mask_source", mask_source),
                ("reconstruction.colmap.register_every", register_every),
                ("features.backend", feature_backend),
                ("reconstruction.device", device),
                ("features.device", device),
                ("alignment.device", device),
                ("data.depths", depths),
                ("data.point_cloud", point_cloud),
                ("data.undistort", None if undistort is None else str(undistort).lower()),
                ("data.load_stride", load_stride),
                ("data.load_frames", load_frames),
            )
            if v is not None
        ]
        if weights is not None:
            key = "path" if Path(weights).exists() else "model_id"
            shortcuts.append(f"features.backend_options.{key}={weights}")
        config_dict = parse_overrides(shortcuts + list(settings), load_config_file(config))
        if check:
            from every9d.data.check import check_dataset

            report = check_dataset(data, fmt, PipelineConfig.from_dict(config_dict).data, progress=True)
            for line in report.lines():
                print(line)
            if not report.ok:
                raise typer.Exit(1)
            return
        w, rep = register_videos(ws, data, fmt, config_dict, artifacts, progress=True)
        print(f"workspace {ws}: {len(w.videos())} videos ({rep.added} new); {len(rep.failures)} could not be loaded")
        _print_notes(rep.notes + rep.failures[:20])

    @app.command("reconstruct")
    def reconstruct_cmd(
        ws: Path = WS_ARG,
        workers: int | None = WORKERS_OPT,
        executor: str = EXECUTOR_OPT,
        address: str | None = ADDRESS_OPT,
        retry_failed: bool = typer.Option(False, "--retry-failed", help="Also rerun videos that failed before."),
        rebuild: bool = typer.Option(
            False,
            "--rebuild",
            help="Redo every video, done ones too (e.g. after an upgrade changed the artifact format).",
        ),
    ):
        """Stage 1: cameras, masked object cloud, featured surface and embedding of every video."""
        from every9d.pipeline.stages import run_reconstruct

        w = _open(ws)
        ex = _executor(executor, workers, address)
        try:
            print(run_reconstruct(w, ex, retry_failed=retry_failed, rebuild=rebuild, progress=True).summary())
        finally:
            ex.close()

    @app.command("cluster")
    def cluster_cmd(
        ws: Path = WS_ARG,
        k: int | None = typer.Option(None, "--k", help="Number of clusters."),
        budget: int | None = typer.Option(None, "--budget", help="References to annotate this iteration (k = budget)."),
        grouping: Grouping = typer.Option(
            "kmeans", "--grouping", help="kmeans (embeddings) or category (ground-truth labels)."
        ),
        reference: ReferenceMethod = typer.Option(
            "medoid", "--reference", help="medoid (refined by alignment, config section references) or random."
        ),
        seed: int = typer.Option(
            0, "--seed", help="Seed of k-means and of random references (iteration i draws with seed + i - 1)."
        ),
        redo: bool = typer.Option(False, "--redo", help="Recluster an iteration nothing was annotated in yet."),
        workers: int | None = WORKERS_OPT,
        executor: str = EXECUTOR_OPT,
        address: str | None = ADDRESS_OPT,
    ):
        """Stages 2-3: cluster the current iteration's videos and choose one reference per cluster."""
        from every9d.pipeline.stages import run_cluster

        if grouping == "kmeans" and (k is None) == (budget is None):
            raise InputError("cluster: give exactly one of --k N or --budget N")
        w = _open(ws)
        ex = _executor(executor, workers, address)
        try:
            report = run_cluster(
                w,
                k=k,
                budget=budget,
                grouping=grouping,
                reference=reference,
                seed=seed,
                redo=redo,
                executor=ex,
                progress=True,
            )
        finally:
            ex.close()
        print(report.summary())

    @app.command("references")
    def references_cmd(
        ws: Path = WS_ARG,
        as_json: bool = typer.Option(False, "--json", help="Print a JSON list of {video_id, cluster, category}."),
    ):
        """List the references of the current iteration that await annotation."""
        import dataclasses
        import json

        from every9d.pipeline.stages import pending_references

        refs = pending_references(_open(ws))
        if as_json:
            print(json.dumps([dataclasses.asdict(r) for r in refs]))
        else:
            for r in refs:
                print(f"{r.cluster:5d}  {r.category:24s}  {r.video_id}")
            print(f"{len(refs)} references await annotation")

    @app.command("annotate")
    def annotate_cmd(
        ws: Path = WS_ARG,
        from_file: Path | None = typer.Option(
            None, "--from-file", help='JSONL: {"video_id", "R" (world_from_obj 3x3), "t" (3), "extent" (3)} per line.'
        ),
        simulate: bool = typer.Option(
            False, "--simulate", help="Simulated annotator: ground-truth poses (synthetic data)."
        ),
        who: str = typer.Option("annotator", "--who", help="Name recorded with file annotations."),
        host: str = typer.Option(DEFAULT_HOST, "--host", help=HOST_HELP),
        port: int = typer.Option(
            DEFAULT_ANNOTATE_PORT, "--port", help="Port of the annotation tool; a port in use is an error."
        ),
        token: str | None = typer.Option(None, "--token", help=TOKEN_HELP),
        user: str | None = typer.Option(
            None, "--user", help="Your name, recorded with what you save (default: --who)."
        ),
        review: bool = typer.Option(
            False, "--review", help="Review mode: confirm or correct the current iteration's annotations."
        ),
        require_review: bool | None = typer.Option(
            None,
            "--require-review/--no-require-review",
            help="Record whether `every9d align` waits for a review of each annotation, then exit.",
        ),
    ):
        """Stage 3: annotate the references' 9D poses in the browser tool (each reference is accepted with
        its annotation), or record them from a file or the simulation."""
        if require_review is not None:
            w = _open(ws)
            w.set_review_required(require_review)
            print(
                f"workspace {ws}: `every9d align` "
                + ("now waits for a review of each annotation" if require_review else "no longer waits for reviews")
            )
            return
        if from_file is not None or simulate:
            _tool_options_unused("annotate", **{"--review": review, "--token": token, "--user": user})
            _record_human_stage(ws, "annotate", from_file, simulate, who)
            return
        from every9d.tools.annotate_app import AnnotateConfig, start_annotate

        _open(ws).close()  # a missing or broken workspace is an error before anything listens
        config = AnnotateConfig(host=host, port=port, token=token, user=user or who, review=review)
        _serve(start_annotate, "review" if review else "annotate", ws, config)

    @app.command("align")
    def align_cmd(
        ws: Path = WS_ARG,
        workers: int | None = WORKERS_OPT,
        executor: str = EXECUTOR_OPT,
        address: str | None = ADDRESS_OPT,
        retry_failed: bool = typer.Option(False, "--retry-failed", help="Also rerun alignments that failed before."),
    ):
        """Stage 4: align every video to its cluster's annotated reference and propagate the pose."""
        from every9d.pipeline.stages import run_align

        w = _open(ws)
        ex = _executor(executor, workers, address)
        try:
            print(run_align(w, ex, progress=True, retry_failed=retry_failed).summary())
        finally:
            ex.close()

    @app.command("queue")
    def queue_cmd(
        ws: Path = WS_ARG,
        as_json: bool = typer.Option(
            False, "--json", help="Print a JSON list of {video_id, reference, ok, confidence, reason, flagged, via}."
        ),
    ):
        """List the videos awaiting verification: most confident first, then those the cycle checks flagged, failed last."""
        import dataclasses
        import json

        from every9d.pipeline.stages import verification_queue

        rows = verification_queue(_open(ws))
        if as_json:
            print(json.dumps([dataclasses.asdict(r) for r in rows]))
            return
        for r in rows:
            conf = "   -" if r.confidence is None else f"{r.confidence:.2f}"
            state = "FAILED" if not r.ok else ("ok?   " if r.flagged else "ok    ")
            print(
                f"{conf}  {state}  {r.video_id:32s}  ref {r.reference}"
                + ("" if r.ok else f"  ({r.reason})")
                + ("  likely skip: cycle checks disagree" if r.ok and r.flagged else "")
                + (f"  placed through {r.via} (its cycles outvoted its own alignment)" if r.ok and r.via else "")
            )
        print(f"{len(rows)} videos await verification")

    @app.command("verify")
    def verify_cmd(
        ws: Path = WS_ARG,
        from_file: Path | None = typer.Option(
            None, "--from-file", help='JSONL: {"video_id", "decision": accept|skip|filter, "reason"?} per line.'
        ),
        simulate: bool = typer.Option(
            False, "--simulate", help="Simulated verifier: 30 deg of ground truth (synthetic data)."
        ),
        who: str = typer.Option("verifier", "--who", help="Name recorded with file decisions."),
        host: str = typer.Option(DEFAULT_HOST, "--host", help=HOST_HELP),
        port: int = typer.Option(
            DEFAULT_VERIFY_PORT, "--port", help="Port of the verification tool; a port in use is an error."
        ),
        token: str | None = typer.Option(None, "--token", help=TOKEN_HELP),
        user: str | None = typer.Option(
            None,
            "--user",
            help="Your name, recorded with your decisions (default: --who; a tab can add ?user=NAME to its URL).",
        ),
        auto: bool = typer.Option(
            False,
            "--auto-accept",
            help="Accept every undecided, unflagged item above the confidence that the verified audit "
            "(`every9d audit`) certifies, then exit.",
        ),
        max_error: float = typer.Option(
            DEFAULT_MAX_ERROR,
            "--max-error",
            help="With --auto-accept: the error rate whose 95%% upper bound the accepted items must keep.",
        ),
        dry_run: bool = typer.Option(False, "--dry-run", help="With --auto-accept: say what it would accept."),
    ):
        """Stage 5: accept, skip (next iteration) or filter (for good) every aligned video in the browser
        tool, or from a file or the simulation; --auto-accept accepts what a verified audit certifies."""
        if auto:
            if from_file is not None or simulate:
                raise InputError("verify: --auto-accept runs alone (not with --from-file or --simulate)")
            _tool_options_unused("verify --auto-accept", **{"--token": token, "--user": user})
            from every9d.pipeline.stages import auto_accept

            report = auto_accept(_open(ws), max_error, dry_run=dry_run)
            for line in report.lines():
                print(("(dry run) " if dry_run else "") + line)
            return
        if max_error != DEFAULT_MAX_ERROR or dry_run:
            raise InputError("verify: --max-error and --dry-run apply to --auto-accept only")
        if from_file is not None or simulate:
            _tool_options_unused("verify", **{"--token": token, "--user": user})
            _record_human_stage(ws, "verify", from_file, simulate, who)
            return
        from every9d.tools.verify_app import VerifyConfig, start_verify

        _open(ws).close()
        _serve(start_verify, "verify", ws, VerifyConfig(host=host, port=port, token=token, user=user or who))

    @app.command("audit")
    def audit_cmd(
        ws: Path = WS_ARG,
        sample: int | None = typer.Option(
            None, "--sample", help="Draw N more audit items (uniform over the undecided, unflagged alignments)."
        ),
        seed: int = typer.Option(0, "--seed", help="Seed of the audit's random order (fixed by the first draw)."),
        from_file: Path | None = typer.Option(
            None, "--from-file", help="Record audit verdicts from a decisions JSONL (the format of verify --from-file)."
        ),
        simulate: bool = typer.Option(False, "--simulate", help="Simulated verifier's verdicts (synthetic data)."),
        who: str = typer.Option("verifier", "--who", help="Name recorded with file verdicts."),
    ):
        """The audited fast lane: draw a random sample of the iteration's confident alignments for people to
        verify first (the verification tool shows them first); then `every9d verify --auto-accept`."""
        from every9d.pipeline.stages import audit_status, draw_audit, import_audit

        w = _open(ws)
        if sample is not None:
            info = draw_audit(w, sample, seed)
            print(
                f"iteration {info.iteration}: {info.drawn} of {info.population} items drawn for the audit (seed {info.seed})"
            )
        if from_file is not None and simulate:
            raise InputError("audit: give one of --from-file F or --simulate")
        if from_file is not None:
            n, notes = import_audit(w, from_file, who)
            print(f"recorded {n} audit verdicts from {from_file}")
            _print_notes(notes)
        if simulate:
            from every9d.pipeline.simulation import simulate_audit

            print(simulate_audit(w).summary("audit"))
        info, verdicts = audit_status(w)
        if info is None:
            print(f"no audit in iteration {w.current_iteration()}: draw one with `every9d audit {ws} --sample N`")
            return
        done = [v for v in verdicts if v.decision is not None]
        errors = sum(bool(v.error) for v in done)
        print(
            f"audit of iteration {info.iteration}: {len(done)} of {len(verdicts)} verdicts ({errors} errors), "
            f"population {info.population}"
            + ("" if len(done) < len(verdicts) else f"; next: `every9d verify {ws} --auto-accept --max-error E`")
        )

    @app.command("iterate")
    def iterate_cmd(
        ws: Path = WS_ARG,
        k: int | None = typer.Option(None, "--k", help="Clusters of the new iteration."),
        budget: int | None = typer.Option(None, "--budget", help="References to annotate in the new iteration."),
        grouping: Grouping = typer.Option("kmeans", "--grouping", help="kmeans or category."),
        reference: ReferenceMethod = typer.Option(
            "medoid", "--reference", help="medoid (refined by alignment, config section references) or random."
        ),
        seed: int = typer.Option(
            0, "--seed", help="Seed of k-means and of random references (iteration i draws with seed + i - 1)."
        ),
        workers: int | None = WORKERS_OPT,
        executor: str = EXECUTOR_OPT,
        address: str | None = ADDRESS_OPT,
        force: bool = typer.Option(
            False, "--force", help="Skip videos that have no decision yet into the new iteration."
        ),
    ):
        """Close the iteration: filtered videos leave, skipped ones are re-clustered with new references."""
        from every9d.pipeline.iterate import next_iteration
        from every9d.pipeline.stages import run_cluster

        w = _open(ws)
        if grouping == "kmeans" and (k is None) == (budget is None):
            raise InputError("iterate: give exactly one of --k N or --budget N for the new iteration")
        new, notes = next_iteration(w, force=force)
        _print_notes(notes)
        if new is not None:
            ex = _executor(executor, workers, address)
            try:
                report = run_cluster(
                    w, k=k, budget=budget, grouping=grouping, reference=reference, seed=seed, executor=ex, progress=True
                )
            finally:
                ex.close()
            print(report.summary())

    @app.command("status")
    def status_cmd(
        ws: Path = WS_ARG,
        plot: Path | None = typer.Option(None, "--plot", help="Where to write the PNG (default WS/status.png)."),
    ):
        """Counts per stage and iteration, and a PNG plot of the decisions per iteration."""
        from every9d.pipeline.effort import effort_summary
        from every9d.pipeline.status import status_plot, status_table, verification_table

        w = _open(ws)
        print(status_table(w))
        if w.iterations():
            print("\nverification statistics:")
            print(verification_table(w))
        print(f"\n{effort_summary(w).line()}  (`every9d effort {ws}`)")
        print(f"\nplot: {status_plot(w, plot)}")

    @app.command("effort")
    def effort_cmd(
        ws: Path = WS_ARG,
        as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON (schema every9d.effort/1)."),
        out: Path | None = typer.Option(
            None, "--out", help="Write a PNG of accepted videos against cumulative human minutes here."
        ),
    ):
        """What the loop cost people: human hours, seconds per annotation, review and decision (by mode),
        decisions per accepted video, by person, and the same rates projected to the paper's 109K videos."""
        from every9d.pipeline.effort import effort_json, effort_plot, effort_summary

        w = _open(ws)
        summary = effort_summary(w)
        print(effort_json(summary) if as_json else summary.table())
        if out is not None:
            path = effort_plot(w, out, summary)
            if not as_json:
                print(f"plot: {path}")

    @app.command("export")
    def export_cmd(
        ws: Path = WS_ARG,
        out: Path = typer.Option(
            ..., "--out", help="Output directory (replaced atomically; an earlier export keeps its test split)."
        ),
        min_videos: int = typer.Option(
            10, "--min-videos", help="Categories with at least this many accepted videos are evaluated."
        ),
        test_videos: int = typer.Option(5, "--test-videos", help="Test videos per evaluated category."),
        test_frames: int = typer.Option(
            16, "--test-frames", help="Frames per test video (uniformly sampled, cropped to the mask)."
        ),
        seed: int = typer.Option(0, "--seed", help="Seed of the split."),
        resplit: bool = typer.Option(
            False, "--resplit", help="Draw a new split instead of keeping DIR/split.json's test videos."
        ),
        shard_size: int = typer.Option(256, "--shard-size", help="Samples per WebDataset shard."),
        max_side: int | None = typer.Option(512, "--max-side", help="Resize stored crops larger than this (pixels)."),
        dataset_name: str | None = typer.Option(
            None, "--dataset-name", help="Name of the sidecar (default: the format's)."
        ),
        dataset_version: str | None = typer.Option(
            None, "--dataset-version", help="Dataset release the sidecar applies to."
        ),
        workers: int | None = typer.Option(
            None,
            "--workers",
            help="Processes that read and encode the frames (default: the cores; one for a small export). "
            "The output is the same for any number.",
        ),
    ):
        """Write the dataset of every accepted video: poses.jsonl, videos.jsonl, frames.parquet, gt/{train,test}.jsonl,
        split.json, WebDataset shards, a sidecar and stats (docs/export-format.md)."""
        import sys

        from every9d.export.from_workspace import dataset_info, export_workspace
        from every9d.export.inputs import ExportOptions

        w = _open(ws)
        options = ExportOptions(
            min_videos=min_videos,
            test_videos=test_videos,
            test_frames=test_frames,
            seed=seed,
            resplit=resplit,
            shard_size=shard_size,
            max_side=max_side,
            progress=sys.stderr.isatty(),
            workers=workers,
        )
        options.validate()
        print(export_workspace(w, out, options, dataset_info(w, dataset_name, dataset_version)).summary())
