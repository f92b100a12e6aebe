"""The accepted videos of a workspace, streamed with their poses: what `every9d.export` (the dataset
product) and `every9d stats` read."""

from __future__ import annotations

from collections.abc import Iterator

from every9d.errors import InputError
from every9d.pipeline.workspace import Workspace
from every9d.pipeline.workspace.stored import AcceptedVideo


def accepted_videos(ws: Workspace) -> Iterator[AcceptedVideo]:
    """Every video whose latest decision is accept, with its pose of that iteration, in video-id order,
    streamed from the workspace in pages (memory bounded whatever the number of videos). A workspace that
    accepted a video without a pose is an error, raised before anything is yielded."""
    missing = ws.accepted_without_pose()
    if missing is not None:
        vid, it = missing
        raise InputError(
            f"video '{vid}' was accepted in iteration {it} but has no pose there; "
            "the workspace is inconsistent (rerun `every9d align`)"
        )
    for v in ws.accepted_videos():
        if v.pose is None:  # written between the check and this page
            raise InputError(
                f"video '{v.video_id}' was accepted in iteration {v.decision.iteration} but has no pose "
                "there; the workspace is inconsistent (rerun `every9d align`)"
            )
        yield v
