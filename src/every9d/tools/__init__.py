"""Tools a person uses on the pipeline's results.

    views        canonical front/top/right views for verification (numpy + PIL)
    frames       the annotation tool's math: 24 axis-aligned frames, mean up, two-point axis, turns, undo
    server       what the browser tools share: loopback/token/Origin checks, port checks, the token proxy,
                 the thread that owns the workspace
    annotate_app `every9d annotate WS`: the reference annotation tool on viser (extra `tools`)
    verify_app   `every9d verify WS`: the verification tool (standard library HTTP server + one page)

    from every9d.tools.views import render_canonical_views, video_views, gallery

The browser tools are imported only by their commands (viser is an optional dependency).
"""

from every9d.tools.views import (
    VIEWS,
    ViewInfo,
    compose_gallery,
    default_videos,
    gallery,
    render_canonical_views,
    showcase_videos,
    video_views,
    video_views_info,
    view_info,
)

__all__ = [
    "VIEWS",
    "ViewInfo",
    "compose_gallery",
    "default_videos",
    "gallery",
    "render_canonical_views",
    "showcase_videos",
    "video_views",
    "video_views_info",
    "view_info",
]
