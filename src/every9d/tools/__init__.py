"""Tools a person uses on the pipeline's results: canonical front/top/right views for verification.

    from every9d.tools.views import render_canonical_views, video_views, gallery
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

__all__ = ["VIEWS", "ViewInfo", "compose_gallery", "default_videos", "gallery", "render_canonical_views", "showcase_videos",
           "video_views", "video_views_info", "view_info"]
