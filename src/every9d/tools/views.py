"""Front / top / right views of a canonicalized object, for the paper's 9D pose verification.

A verifier looks at a video's reconstructed object cloud in its propagated object frame from three
canonical directions and accepts, skips or filters it. Object frame (CONVENTIONS.md): +x LEFT,
+y BACK, +z TOP, origin at the box centre; axes drawn red (LEFT), green (BACK), blue (TOP).

Each view is a proper (unmirrored) orthographic camera, written as the object-frame directions of
the image's right `u`, the image's up `v` and the viewing direction `d` (away from the viewer,
so `u x v = -d`):

    front  the viewer stands at the object's front (-y) and looks along +BACK; TOP is up and the
           object's LEFT is on the image's right, as when facing a person.     u=+x  v=+z  d=+y
    top    the viewer looks down (-TOP) with BACK up in the image; LEFT is on the image's right
           (the front view tipped forward).                                     u=+x  v=+y  d=-z
    right  the viewer stands at the object's right (-x) and looks along +LEFT; TOP is up, the
           object's FRONT is on the image's right and its BACK on the left.     u=-y  v=+z  d=+x

An axis along the viewing direction is drawn as a circle: with a cross when it points away from
the viewer (BACK in the front view, LEFT in the right view), with a dot when it points toward the
viewer (TOP in the top view).

`render_canonical_views` is pure (numpy + PIL); `video_views` and `gallery` read a workspace;
`frame_overlays` draws the pose's box on a few of the video's own frames (their cameras and images).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from every9d.errors import InputError
from every9d.geometry import Similarity
from every9d.geometry.box import box_corners

# view name -> rows u (image right), v (image up), d (viewing direction), in object coordinates
VIEWS: dict[str, np.ndarray] = {
    "front": np.array([[1.0, 0, 0], [0, 0, 1], [0, 1, 0]]),
    "top": np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, -1]]),
    "right": np.array([[0, -1.0, 0], [0, 0, 1], [1, 0, 0]]),
}
AXIS_COLORS = ((230, 40, 40), (40, 200, 60), (60, 110, 255))  # LEFT, BACK, TOP
BACKGROUND = (36, 36, 40)
BOX_COLOR = (225, 225, 225)
SEPARATOR = (90, 90, 96)
POINT_GRAY = (200, 200, 200)  # colour of points without colours


@functools.lru_cache(maxsize=8)
def _font(px: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=px)
    except (TypeError, OSError, ImportError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _check_inputs(points, colors, world_from_obj, extent, size):
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or not np.all(np.isfinite(P)):
        raise InputError(f"render_canonical_views: points must be finite (N, 3), got shape {P.shape}")
    C = None
    if colors is not None:
        C = np.asarray(colors)
        if C.shape != P.shape:
            raise InputError(f"render_canonical_views: colors must be (N, 3) like points {P.shape}, got {C.shape}")
        C = np.clip(C, 0, 255).astype(np.float64)
    if not isinstance(world_from_obj, Similarity):
        raise InputError(
            f"render_canonical_views: world_from_obj must be a Similarity, got {type(world_from_obj).__name__}"
        )
    if abs(world_from_obj.scale - 1.0) > 1e-6:
        raise InputError(
            f"render_canonical_views: world_from_obj must be rigid (scale 1), got scale {world_from_obj.scale:.6g}"
        )
    e = np.asarray(extent, dtype=np.float64).reshape(-1)
    if e.shape != (3,) or not np.all(np.isfinite(e)) or np.any(e <= 0):
        raise InputError(
            f"render_canonical_views: extent must be 3 positive numbers, got {np.asarray(extent).tolist()}"
        )
    if int(size) < 32:
        raise InputError(f"render_canonical_views: size must be at least 32 pixels, got {size}")
    return P, C, e, int(size)


def render_canonical_views(
    points: np.ndarray,
    colors: np.ndarray | None,
    world_from_obj: Similarity,
    extent: np.ndarray,
    size: int = 256,
    margin: float = 1.4,
) -> np.ndarray:
    """Front, top and right orthographic views side by side (see the module docstring).

    Args:
        points: (N, 3) object points in the world frame of `world_from_obj`.
        colors: (N, 3) uint8 colours, or None (gray).
        world_from_obj: rigid Similarity (world <- object frame); its translation is the box centre.
        extent: (3,) full box side lengths (LEFT, BACK, TOP), world units.
        size: pixels of each square panel.
        margin: each panel spans `margin * max(extent)`: one scale for all three views.
    Returns:
        (size, 3 * size, 3) uint8: panels "front" | "top" | "right", each labelled, with z-buffered
        point splats (nearest point wins), the box outline and the three axes from the box centre.
    """
    P, C, e, size = _check_inputs(points, colors, world_from_obj, extent, size)
    obj = world_from_obj.inverse().apply(P)
    # quantise far below a pixel so that rotating world and pose together (which changes the
    # coordinates by rounding noise only) gives bit-identical images
    q = float(e.max()) * 1e-9
    obj = np.round(obj / q) * q
    half = 0.5 * float(e.max()) * margin
    radius = splat_radius(point_spacing(obj), size / (2.0 * half), max(1, size // 24))
    panels = [_render_panel(obj, C, e, VIEWS[name], name, size, half, radius) for name in VIEWS]
    img = np.concatenate(panels, axis=1)
    for k in range(1, len(panels)):
        img[:, k * size - 1] = SEPARATOR
    return img


def point_spacing(points: np.ndarray, max_queries: int = 20000) -> float:
    """Median nearest-neighbour distance of (N, 3) points (0 for fewer than 2), from at most
    `max_queries` evenly strided query points."""
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return 0.0
    queries = points[:: max(1, len(points) // max_queries)]
    d, _ = cKDTree(points).query(queries, k=2)
    return float(np.median(d[:, 1]))


def splat_radius(spacing: float, px_per_unit: float, max_radius: int) -> int:
    """Splat radius in pixels for surface samples whose median nearest-neighbour distance is
    `spacing`: with radius 1.6 spacing a disk holds ~2 samples of a random (Poisson) sampling,
    leaving ~10% of a surface uncovered (radius 1 spacing would leave a third; reconstructed
    clouds are more regular than Poisson, so fewer), while splats stay small enough to keep edges.
    0 means single-pixel points."""
    return int(min(max_radius, max(0, round(1.6 * spacing * px_per_unit))))


def _disk(r: int) -> tuple[np.ndarray, np.ndarray]:
    dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
    keep = dx * dx + dy * dy <= r * r + r
    return dy[keep], dx[keep]


def _render_panel(
    obj: np.ndarray, C: np.ndarray | None, e: np.ndarray, M: np.ndarray, name: str, size: int, half: float, radius: int
) -> np.ndarray:
    """One (size, size, 3) uint8 view; M rows = u, v, d (see VIEWS); `half` = object units from the
    panel centre to its edge; points are disks of `radius` pixels."""
    from PIL import Image, ImageDraw

    ppu = size / (2.0 * half)
    c0 = size / 2.0

    def to_px(p):  # (..., 3) object coords -> (..., 2) float (col, row) and depth
        uvd = np.asarray(p, dtype=np.float64) @ M.T
        return np.stack([c0 + uvd[..., 0] * ppu, c0 - uvd[..., 1] * ppu], axis=-1), uvd[..., 2]

    img = np.empty((size, size, 3), np.uint8)
    img[:] = BACKGROUND
    if len(obj):
        px, depth = to_px(obj)
        ix, iy = np.floor(px[:, 0]).astype(np.int64), np.floor(px[:, 1]).astype(np.int64)
        inside = (ix >= 0) & (ix < size) & (iy >= 0) & (iy < size)
        if inside.any():
            dy, dx = _disk(radius)
            sx = (ix[:, None] + dx[None]).ravel()
            sy = (iy[:, None] + dy[None]).ravel()
            owner = np.repeat(np.arange(len(obj)), len(dx))
            ok = (sx >= 0) & (sx < size) & (sy >= 0) & (sy < size)
            key, owner = sy[ok] * size + sx[ok], owner[ok]
            order = np.lexsort((depth[owner], key))  # by pixel, then nearest first (stable on ties)
            ks = key[order]
            first = np.r_[True, ks[1:] != ks[:-1]]
            winners = owner[order[first]]
            # darker with depth through the box (near face full brightness): shape reads without lighting
            e_d = float(np.abs(M[2]) @ e)
            shade = 1.0 - 0.45 * np.clip((depth + e_d / 2) / e_d, 0.0, 1.0)
            base = np.broadcast_to(np.array(POINT_GRAY, np.float64), obj.shape) if C is None else C
            rgb = np.clip(base * shade[:, None], 0, 255).round().astype(np.uint8)
            img.reshape(-1, 3)[ks[first]] = rgb[winners]

    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    corners, _ = to_px(box_corners(np.eye(3), np.zeros(3), e))
    for i in range(8):
        for b in range(3):
            j = i | (1 << b)
            if j != i:
                draw.line([tuple(corners[i]), tuple(corners[j])], fill=BOX_COLOR, width=1)
    _draw_axes(draw, to_px, e, size)
    draw.text(
        (5, 3), name, fill=(255, 255, 255), font=_font(max(10, size // 14)), stroke_width=2, stroke_fill=(0, 0, 0)
    )
    return np.asarray(im, dtype=np.uint8).copy()


def _draw_axes(draw, to_px, e: np.ndarray, size: int) -> None:
    """LEFT/BACK/TOP from the box centre, a bit past the box faces; farthest drawn first."""
    lengths = 0.5 * e + 0.15 * float(e.max())
    ends = np.eye(3) * lengths[:, None]
    (centre,), _ = to_px(np.zeros((1, 3)))
    tips, depths = to_px(ends)
    width = max(2, size // 90)
    marker = max(4, size // 40)
    for i in np.argsort(-depths, kind="stable"):
        color = AXIS_COLORS[i]
        tip = tips[i]
        vec = tip - centre
        n = float(np.hypot(*vec))
        if n < 3.0:  # along the viewing direction
            cx, cy = centre
            draw.ellipse([cx - marker, cy - marker, cx + marker, cy + marker], outline=color, width=width)
            if depths[i] > 0:  # away from the viewer: a cross
                k = marker * 0.6
                draw.line([(cx - k, cy - k), (cx + k, cy + k)], fill=color, width=width)
                draw.line([(cx - k, cy + k), (cx + k, cy - k)], fill=color, width=width)
            else:
                draw.ellipse([cx - width, cy - width, cx + width, cy + width], fill=color)
            continue
        draw.line([tuple(centre), tuple(tip)], fill=color, width=width)
        ux, uy = vec / n
        head = min(max(6.0, size / 28), 0.4 * n)
        back = tip - head * np.array([ux, uy])
        side = 0.5 * head * np.array([-uy, ux])
        draw.polygon([tuple(tip), tuple(back + side), tuple(back - side)], fill=color)


# ---------------------------------------------------------------------------------------------
# a workspace's videos


@dataclass(frozen=True)
class ViewInfo:
    """What a video's views show: the pose (`source` "pose" = propagated or reference pose of
    `iteration`, "annotation" = the reference annotation) and its verification state."""

    video_id: str
    category: str
    iteration: int | None
    source: str
    world_from_obj: Similarity
    extent: np.ndarray
    decision: str | None
    reason: str | None
    confidence: float | None
    reference: bool

    @property
    def caption(self) -> str:
        it = f"it {self.iteration}" if self.iteration is not None else "no iteration"
        conf = "-" if self.confidence is None else f"{self.confidence:.2f}"
        ref = ", reference" if self.reference else ""
        return f"{self.video_id} ({self.category or '?'}{ref})  {it}: {self.decision or 'undecided'}  confidence {conf}"


def view_info(ws, video_id: str, iteration: int | None = None) -> ViewInfo:
    """The pose to show for a video: that of `iteration`, else of its latest iteration with one,
    else its reference annotation; raises InputError if it has none."""
    video = ws.video(video_id)
    its = [iteration] if iteration is not None else sorted(ws.iterations(), reverse=True)
    pose, it = None, None
    for i in its:
        pose = ws.pose(i, video_id)
        if pose is not None:
            it = i
            break
    ann = ws.annotation(video_id)
    if pose is not None:
        T, extent, source = pose.world_from_obj, pose.extent, "pose"
    elif ann is not None and (iteration is None or ann.iteration == iteration):
        T, extent, source, it = ann.world_from_obj, ann.extent, "annotation", ann.iteration
    else:
        where = f"in iteration {iteration}" if iteration is not None else "in any iteration"
        raise InputError(f"video '{video_id}': no propagated pose or annotation {where} of workspace {ws.path}")
    decision = reason = confidence = None
    if it is not None:
        d = ws.decision(it, video_id)
        decision, reason = (d.decision, d.reason) if d is not None else (None, None)
        a = ws.alignment(it, video_id)
        confidence = None if a is None or a.confidence is None else float(a.confidence)
    reference = (pose is not None and pose.kind == "reference") or (pose is None and ann is not None)
    return ViewInfo(
        video_id, video.category, it, source, T, np.asarray(extent, np.float64), decision, reason, confidence, reference
    )


def object_cloud(ws, video_id: str) -> tuple[np.ndarray, np.ndarray | None]:
    """(points (M, 3) world, colours (M, 3) uint8 or None) of a video's reconstruction artifact."""
    from every9d.pipeline.artifacts import VideoArtifacts
    from every9d.reconstruction.types import ObjectReconstruction

    path = ws.video_dir(video_id) / VideoArtifacts.from_dict(ws.artifacts("reconstruct", video_id), video_id).recon
    recon = ObjectReconstruction.load(path)
    if len(recon.object_points) == 0:
        raise InputError(f"video '{video_id}': {path} has no object points to show")
    return recon.object_points, recon.object_colors


def video_views(ws, video_id: str, iteration: int | None = None, size: int = 256, second: bool = False) -> np.ndarray:
    """(size, 3 * size, 3) uint8 canonical views of a workspace video (see `view_info` for which pose);
    `second`: of its second opinion in `iteration` instead (the placement the verification page offers
    beside the shown one; InputError when it has none)."""
    if not second:
        return video_views_info(ws, video_id, iteration, size)[1]
    it = iteration if iteration is not None else ws.current_iteration()
    alt = ws.second_opinion(it, video_id) if it is not None else None
    if alt is None:
        raise InputError(f"video '{video_id}': no second opinion in iteration {it}")
    points, colors = object_cloud(ws, video_id)
    return render_canonical_views(points, colors, alt.world_from_obj, alt.extent, size=size)


def video_views_info(ws, video_id: str, iteration: int | None = None, size: int = 256) -> tuple[ViewInfo, np.ndarray]:
    """`video_views` together with the `ViewInfo` it shows (for a caption)."""
    info = view_info(ws, video_id, iteration)
    points, colors = object_cloud(ws, video_id)
    return info, render_canonical_views(points, colors, info.world_from_obj, info.extent, size=size)


# the box's 12 edges: corners whose signs (CORNER_SIGNS, bit b = axis b) differ in one axis
BOX_EDGES = [(i, i | (1 << b)) for i in range(8) for b in range(3) if not i & (1 << b)]


def project_box(K: np.ndarray, R: np.ndarray, t: np.ndarray, extent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of the box's 8 corners and of its centre + half-extent axis tips (4: centre, LEFT, BACK, TOP)
    for a camera K and cam_from_obj (R, t); points behind the camera come back NaN."""
    local = np.vstack([box_corners(np.eye(3), np.zeros(3), extent), np.zeros((1, 3)), np.diag(np.asarray(extent) / 2)])
    cam = local @ np.asarray(R).T + np.asarray(t)
    z = cam[:, 2:3]
    px = (cam @ np.asarray(K).T)[:, :2] / np.where(z > 1e-9, z, np.nan)
    return px[:8], px[8:]


def draw_box_on_frame(
    image: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, extent, height: int
) -> np.ndarray:
    """The frame (H, W, 3) uint8 resized to `height` rows, with the pose's box (white) and its axes from the
    centre (red LEFT, green BACK, blue TOP) drawn as the frame's camera sees them."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.ascontiguousarray(image[..., :3]).astype(np.uint8))
    scale = height / img.height
    img = img.resize((max(1, round(img.width * scale)), height), Image.BILINEAR)
    corners, axes = project_box(K, R, t, np.asarray(extent, np.float64))
    corners, axes = corners * scale, axes * scale
    draw = ImageDraw.Draw(img)
    width = max(1, height // 128)
    for a, b in BOX_EDGES:
        if np.all(np.isfinite(corners[[a, b]])):
            draw.line([tuple(corners[a]), tuple(corners[b])], fill=(255, 255, 255), width=width)
    for k, color in enumerate(AXIS_COLORS):
        if np.all(np.isfinite(axes[[0, k + 1]])):
            draw.line([tuple(axes[0]), tuple(axes[k + 1])], fill=color, width=width + 1)
    return np.asarray(img)


def reconstructed_frames(ws, video_id: str, frame_numbers, n: int) -> list[tuple[int, np.ndarray]]:
    """(position in `frame_numbers`, image) of up to `n` of a video's reconstructed frames spread over them,
    read from the workspace's data with its loader options (frames the data no longer has are left out)."""
    from every9d.data.loaders import load_sequence
    from every9d.pipeline.config import PipelineConfig

    seq = load_sequence(ws.data_root, ws.format, video_id, PipelineConfig.from_dict(ws.config).data)
    position = {int(f): i for i, f in enumerate(seq.frame_numbers)}
    m = len(frame_numbers)
    picks = np.arange(m) if m <= n else np.unique(np.linspace(0, m - 1, n).round().astype(int))
    return [(int(k), seq.image(position[int(frame_numbers[k])])) for k in picks if int(frame_numbers[k]) in position]


def frame_overlays(ws, video_id: str, iteration: int, size: int = 256, n: int = 3, second: bool = False) -> np.ndarray:
    """(size, W, 3) uint8: `n` of the video's own frames (spread over its reconstruction's sample), each
    with the propagated 9D box projected by that frame's camera (`second`: the second opinion's)."""
    from every9d.pipeline.poses import recon_cameras

    pose = ws.second_opinion(iteration, video_id) if second else ws.pose(iteration, video_id)
    if pose is None:
        raise InputError(f"video '{video_id}': no {'second opinion' if second else 'pose'} in iteration {iteration}")
    frames, cameras = recon_cameras(ws, video_id)
    tiles = []
    for k, image in reconstructed_frames(ws, video_id, frames, n):
        T = cameras[k].cam_from_world @ pose.world_from_obj
        tiles.append(draw_box_on_frame(image, cameras[k].K, T.R, T.t, pose.extent, size))
    if not tiles:
        raise InputError(f"video '{video_id}': none of its reconstructed frames can be read from {ws.data_root}")
    gap = np.full((size, 4, 3), 40, np.uint8)
    return np.concatenate([x for tile in tiles for x in (tile, gap)][:-1], axis=1)


def compose_gallery(items: list[tuple[str, np.ndarray]], columns: int = 1) -> np.ndarray:
    """Stack (caption, image) tiles in a grid, `columns` wide, each image under its caption strip.
    Returns (H, W, 3) uint8."""
    from PIL import Image, ImageDraw

    if not items:
        raise InputError("gallery: no videos to show")
    if columns < 1:
        raise InputError(f"gallery: columns must be at least 1, got {columns}")
    columns = min(columns, len(items))
    h = max(img.shape[0] for _, img in items)
    w = max(img.shape[1] for _, img in items)
    font_px = max(11, min(18, h // 16))
    strip = font_px + 8
    rows = math.ceil(len(items) / columns)
    canvas = Image.new("RGB", (columns * w, rows * (h + strip)), (16, 16, 18))
    draw = ImageDraw.Draw(canvas)
    for k, (caption, img) in enumerate(items):
        x, y = (k % columns) * w, (k // columns) * (h + strip)
        draw.text((x + 6, y + 3), caption, fill=(240, 240, 240), font=_font(font_px))
        canvas.paste(Image.fromarray(np.asarray(img, np.uint8)), (x, y + strip))
    return np.asarray(canvas)


def save_png(img: np.ndarray, path: str | Path) -> Path:
    """Write an (H, W, 3) uint8 image as PNG, atomically."""
    from PIL import Image

    from every9d.cache import atomic_write

    path = Path(path)
    atomic_write(path, lambda tmp: Image.fromarray(np.asarray(img, np.uint8)).save(tmp, format="PNG"))
    return path


def gallery(
    ws, video_ids: list[str], out_png: str | Path, columns: int = 1, iteration: int | None = None, size: int = 256
) -> Path:
    """Write one PNG with several videos' views, each captioned with its id, category, decision
    and confidence; returns its path."""
    items = []
    for vid in video_ids:
        info, img = video_views_info(ws, vid, iteration, size)
        items.append((info.caption, img))
    return save_png(compose_gallery(items, columns), out_png)


def showcase_videos(ws, n: int = 12) -> list[str]:
    """Up to n accepted videos, one per category first (round-robin over categories), within a
    category propagated poses before references, most confident first."""
    final = ws.final_decisions()
    poses = ws.poses()
    categories = ws.categories()
    alignments: dict[int, dict] = {}
    by_cat: dict[str, list[tuple]] = {}
    for vid, d in final.items():
        pose = poses.get((d.iteration, vid))
        if d.decision != "accept" or pose is None:
            continue
        if d.iteration not in alignments:
            alignments[d.iteration] = ws.alignments(d.iteration)
        a = alignments[d.iteration].get(vid)
        conf = a.confidence if a is not None else None
        by_cat.setdefault(categories[vid], []).append(
            (pose.kind == "reference", -(conf if conf is not None else -1.0), vid)
        )
    queues = [sorted(v) for _, v in sorted(by_cat.items())]
    out: list[str] = []
    depth = 0
    while len(out) < n and any(depth < len(q) for q in queues):
        for q in queues:
            if depth < len(q) and len(out) < n:
                out.append(q[depth][2])
        depth += 1
    return out


def default_videos(ws, limit: int = 24) -> tuple[list[str], str]:
    """What `every9d views` shows without ids: the verification queue's videos that have a pose
    (most confident first), or, when nothing awaits verification, the accepted videos. Returns
    (video ids, a phrase saying which)."""
    from every9d.pipeline.stages import verification_queue

    queue = [r.video_id for r in verification_queue(ws) if r.ok]
    if queue:
        return queue[:limit], "awaiting verification"
    accepted = sorted(v for v, d in ws.final_decisions().items() if d.decision == "accept")
    return accepted[:limit], "accepted"
