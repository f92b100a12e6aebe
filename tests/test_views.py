"""Front/top/right verification views: where an asymmetric object's known parts appear, z-buffering,
invariance to the world frame, axis colours, and the workspace/CLI wrappers on a tiny loop."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from worlds import quick_world

from every9d.errors import InputError
from every9d.geometry import Similarity, random_rotations
from every9d.tools.views import AXIS_COLORS, BACKGROUND, VIEWS, render_canonical_views, splat_radius

SIZE = 128
MAGENTA, YELLOW, CYAN, GRAY = (255, 0, 255), (255, 255, 0), (0, 255, 255), (150, 150, 150)


def box_grid(center, extent, h):
    """Points on a regular grid (step ~h) over the six faces of an axis-aligned box."""
    center, extent = np.asarray(center, float), np.asarray(extent, float)
    pts = []
    for ax in range(3):
        a, b = [i for i in range(3) if i != ax]
        ga = np.linspace(-0.5, 0.5, max(2, int(round(extent[a] / h)) + 1))
        gb = np.linspace(-0.5, 0.5, max(2, int(round(extent[b] / h)) + 1))
        A, B = np.meshgrid(ga, gb, indexing="ij")
        for side in (-0.5, 0.5):
            p = np.zeros((A.size, 3))
            p[:, a], p[:, b], p[:, ax] = A.ravel(), B.ravel(), side
            pts.append(center + p * extent)
    return np.unique(np.concatenate(pts).round(12), axis=0)


def part_object(h=0.02):
    """A gray body (object frame, centred) with a magenta cube sticking out at +LEFT, a yellow one at
    +BACK (hidden behind the body seen from the front) and a cyan one on TOP."""
    body = box_grid([0, 0, 0], [0.6, 0.4, 0.8], h)
    parts = [
        (box_grid([0.36, 0, -0.1], [0.12] * 3, h), MAGENTA),
        (box_grid([0, 0.26, 0.1], [0.12] * 3, h), YELLOW),
        (box_grid([0.1, 0, 0.46], [0.12] * 3, h), CYAN),
    ]
    pts = np.concatenate([body] + [p for p, _ in parts])
    cols = np.concatenate([np.tile(GRAY, (len(body), 1))] + [np.tile(c, (len(p), 1)) for p, c in parts]).astype(
        np.uint8
    )
    extent = np.array([0.84, 0.64, 1.04])  # encloses the parts
    return pts, cols, extent


def panels(img):
    return {name: img[:, k * SIZE : (k + 1) * SIZE] for k, name in enumerate(VIEWS)}


def hue_mask(panel, rgb):
    """Pixels of a (depth-shaded) pure part colour: channels that are 255 stay bright, 0 stay dark."""
    p = panel.astype(int)
    want = np.array(rgb) > 0
    return np.all(np.where(want, p > 90, p < 30), axis=-1)


def centroid(mask):
    ys, xs = np.nonzero(mask)
    return xs.mean(), ys.mean()


@pytest.fixture(scope="module")
def rendered():
    pts, cols, extent = part_object()
    T = Similarity(random_rotations(1, 7)[0], [0.3, -1.2, 2.0], 1.0, dst="world", src="obj")
    return render_canonical_views(T.apply(pts), cols, T, extent, size=SIZE), (pts, cols, extent, T)


def test_views_are_proper_cameras_with_the_documented_axes():
    for name, M in VIEWS.items():
        u, v, d = M
        np.testing.assert_allclose(M @ M.T, np.eye(3))
        np.testing.assert_allclose(np.cross(u, v), -d)  # unmirrored: right x up = toward the viewer
    LEFT, BACK, TOP = np.eye(3)
    np.testing.assert_array_equal(VIEWS["front"], [LEFT, TOP, BACK])  # looks along +BACK, LEFT on the right
    np.testing.assert_array_equal(VIEWS["top"], [LEFT, BACK, -TOP])  # looks down, BACK up
    np.testing.assert_array_equal(VIEWS["right"], [-BACK, TOP, LEFT])  # from -LEFT: BACK on the image's left


def test_parts_appear_where_the_object_frame_says(rendered):
    img, _ = rendered
    assert img.shape == (SIZE, 3 * SIZE, 3) and img.dtype == np.uint8
    p = panels(img)
    c = SIZE / 2
    # front: LEFT part on the image's right, TOP part in the upper half, BACK part hidden by the body
    assert hue_mask(p["front"], MAGENTA).sum() > 30 and centroid(hue_mask(p["front"], MAGENTA))[0] > c + 0.2 * SIZE
    assert hue_mask(p["front"], CYAN).sum() > 30 and centroid(hue_mask(p["front"], CYAN))[1] < c - 0.2 * SIZE
    assert hue_mask(p["front"], YELLOW).sum() == 0
    # top: BACK part in the upper half, LEFT on the right, the TOP part seen from above (near the centre)
    assert centroid(hue_mask(p["top"], YELLOW))[1] < c - 0.15 * SIZE
    assert centroid(hue_mask(p["top"], MAGENTA))[0] > c + 0.2 * SIZE
    cx, cy = centroid(hue_mask(p["top"], CYAN))
    assert abs(cy - c) < 0.05 * SIZE and cx > c  # the TOP cube sits at +0.1 LEFT
    # right: BACK part on the image's left (u = -BACK), TOP up, LEFT part hidden behind the body
    assert centroid(hue_mask(p["right"], YELLOW))[0] < c - 0.15 * SIZE
    assert centroid(hue_mask(p["right"], CYAN))[1] < c - 0.2 * SIZE
    assert hue_mask(p["right"], MAGENTA).sum() == 0


def test_the_body_face_is_closed_by_the_splats(rendered, monkeypatch):
    """The splat radius from the point spacing leaves no background inside the front face;
    single-pixel points would leave most of it open."""
    import every9d.tools.views as views

    img, (pts, cols, extent, T) = rendered
    ppu = SIZE / (1.4 * extent.max())
    x0, x1 = int(SIZE / 2 - 0.28 * ppu), int(SIZE / 2 + 0.28 * ppu)  # inside the body's +-0.3 x +-0.4 face
    y0, y1 = int(SIZE / 2 - 0.35 * ppu), int(SIZE / 2 + 0.35 * ppu)

    def open_fraction(image):
        inner = panels(image)["front"][y0:y1, x0:x1]
        return np.mean(np.all(inner == np.array(BACKGROUND), axis=-1))

    assert open_fraction(img) == 0
    assert views.point_spacing(pts) == pytest.approx(0.02, rel=0.05)
    monkeypatch.setattr(views, "splat_radius", lambda *a: 0)
    assert open_fraction(render_canonical_views(T.apply(pts), cols, T, extent, size=SIZE)) > 0.3
    assert splat_radius(0.02, ppu, 10) == round(1.6 * 0.02 * ppu) and splat_radius(1.0, ppu, 10) == 10


def test_nearest_point_wins_whatever_the_input_order():
    T = Similarity()
    extent = np.ones(3)
    near, far = [0.3, -0.2, -0.3], [0.3, 0.2, -0.3]  # same (LEFT, TOP), the first nearer from the front
    for order in ((0, 1), (1, 0)):
        pts = np.array([near, far])[list(order)]
        cols = np.array([MAGENTA, YELLOW], np.uint8)[list(order)]
        front = panels(render_canonical_views(pts, cols, T, extent, size=SIZE))["front"]
        assert hue_mask(front, MAGENTA).sum() > 0 and hue_mask(front, YELLOW).sum() == 0, order


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000), t=st.tuples(*[st.floats(-50, 50)] * 3))
def test_views_depend_only_on_the_object_frame(rendered, seed, t):
    img, (pts, cols, extent, T) = rendered
    G = Similarity(random_rotations(1, seed)[0], t, 1.0, dst="world", src="world")
    again = render_canonical_views(G.apply(T.apply(pts)), cols, G @ T, extent, size=SIZE)
    np.testing.assert_array_equal(again, img)


def test_a_wrong_pose_changes_the_views(rendered):
    img, (pts, cols, extent, T) = rendered
    turned = Similarity(T.R @ random_rotations(1, 3)[0], T.t, 1.0)
    assert np.mean(np.any(render_canonical_views(T.apply(pts), cols, turned, extent, size=SIZE) != img, axis=-1)) > 0.05


def test_axis_colours_point_the_right_way(rendered):
    img, _ = rendered
    p = panels(img)
    c = SIZE / 2

    def px(panel, rgb):
        return np.all(panel == np.array(rgb), axis=-1)

    red, green, blue = AXIS_COLORS
    # front: red to the right, blue up, green along the view (a circle round the centre)
    xs = np.nonzero(px(p["front"], red))[1]
    assert len(xs) > 20 and xs.min() >= c - 3 and xs.max() > c + 0.3 * SIZE
    ys = np.nonzero(px(p["front"], blue))[0]
    assert len(ys) > 20 and ys.max() <= c + 3 and ys.min() < c - 0.3 * SIZE
    gy, gx = np.nonzero(px(p["front"], green))
    assert len(gx) > 5 and np.all(np.hypot(gx - c, gy - c) < 0.06 * SIZE)
    # top: green up, red right, blue a circle
    ys = np.nonzero(px(p["top"], green))[0]
    assert ys.max() <= c + 3 and ys.min() < c - 0.25 * SIZE
    by, bx = np.nonzero(px(p["top"], blue))
    assert len(bx) > 5 and np.all(np.hypot(bx - c, by - c) < 0.06 * SIZE)
    # right: green to the LEFT of the image, blue up, red a circle
    xs = np.nonzero(px(p["right"], green))[1]
    assert xs.max() <= c + 3 and xs.min() < c - 0.25 * SIZE
    ry, rx = np.nonzero(px(p["right"], red))
    assert len(rx) > 5 and np.all(np.hypot(rx - c, ry - c) < 0.06 * SIZE)


def test_bad_inputs_are_named():
    T, e = Similarity(), np.ones(3)
    with pytest.raises(InputError, match=r"points must be finite \(N, 3\)"):
        render_canonical_views(np.zeros((4, 2)), None, T, e)
    with pytest.raises(InputError, match="colors must be"):
        render_canonical_views(np.zeros((4, 3)), np.zeros((3, 3)), T, e)
    with pytest.raises(InputError, match="rigid"):
        render_canonical_views(np.zeros((4, 3)), None, Similarity(scale=2.0), e)
    with pytest.raises(InputError, match="extent must be 3 positive"):
        render_canonical_views(np.zeros((4, 3)), None, T, [1, 0, 1])
    empty = render_canonical_views(np.zeros((0, 3)), None, T, e, size=64)  # box and axes only
    assert empty.shape == (64, 192, 3)


# ---------------------------------------------------------------------------------------------
# a workspace


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    """A tiny synthetic world through reconstruct, cluster, annotate, align; the default selection
    is recorded before and after the simulated verification."""
    from test_pipeline import TINY_CONFIG

    from every9d.data.synthetic import CATEGORIES
    from every9d.pipeline.executors import SerialExecutor
    from every9d.pipeline.simulation import simulate_annotations, simulate_verification
    from every9d.pipeline.stages import init_workspace, run_align, run_cluster, run_reconstruct, verification_queue
    from every9d.tools.views import default_videos

    root = tmp_path_factory.mktemp("views")
    quick_world(root / "world", CATEGORIES[:2], 3, 10, 64)
    ws, _, _ = init_workspace(root / "ws", root / "world", "synth", TINY_CONFIG)
    run_reconstruct(ws, SerialExecutor())
    run_cluster(ws, budget=2)
    simulate_annotations(ws)
    run_align(ws, SerialExecutor())
    queue = [r.video_id for r in verification_queue(ws) if r.ok]
    before = default_videos(ws)
    simulate_verification(ws)
    return ws, queue, before


def test_video_views_show_the_recorded_pose(loop):
    from every9d.reconstruction.types import ObjectReconstruction
    from every9d.tools.views import video_views, video_views_info, view_info

    ws, queue, _ = loop
    ref = sorted(r for r in ws.references(1) if ws.annotation(r) is not None)[0]
    for vid in (ref, queue[0]):
        info, img = video_views_info(ws, vid, size=96)
        pose = ws.pose(1, vid)
        np.testing.assert_allclose(info.world_from_obj.matrix, pose.world_from_obj.matrix)
        recon = ObjectReconstruction.load(ws.video_dir(vid) / ws.artifacts("reconstruct", vid)["recon"])
        want = render_canonical_views(
            recon.object_points, recon.object_colors, pose.world_from_obj, pose.extent, size=96
        )
        np.testing.assert_array_equal(img, want)
        assert np.mean(np.any(img != np.array(BACKGROUND), axis=-1)) > 0.05  # the object is drawn
        assert info.decision == ws.decisions(1)[vid].decision and info.iteration == 1
        assert (vid in info.caption) and (info.decision in info.caption)
    assert view_info(ws, ref).reference and not view_info(ws, queue[0]).reference
    assert video_views(ws, queue[0], iteration=1, size=64).shape == (64, 192, 3)
    with pytest.raises(InputError, match="no propagated pose or annotation in iteration 5"):
        video_views(ws, queue[0], iteration=5)
    with pytest.raises(InputError, match="not in workspace"):
        video_views(ws, "nope")


def test_default_selection_is_the_queue_then_the_accepted(loop):
    from every9d.tools.views import default_videos, showcase_videos

    ws, queue, before = loop
    assert before == (queue, "awaiting verification") and len(queue) >= 2
    accepted = sorted(v for v, d in ws.final_decisions().items() if d.decision == "accept")
    assert default_videos(ws) == (accepted, "accepted")
    show = showcase_videos(ws, 12)
    assert sorted(show) == accepted  # fewer accepted than asked: all of them
    cats = [ws.video(v).category for v in showcase_videos(ws, 2)]
    n_cats = len({ws.video(v).category for v in accepted})
    assert len(set(cats)) == min(2, n_cats)  # one per category first


def test_cli_writes_one_png_per_video_and_a_gallery(loop, tmp_path):
    from PIL import Image
    from typer.testing import CliRunner

    from every9d.cli.app import app
    from every9d.pipeline.workspace import safe_id

    ws, queue, _ = loop
    accepted = sorted(v for v, d in ws.final_decisions().items() if d.decision == "accept")
    r = CliRunner().invoke(app, ["views", str(ws.path), "--out", str(tmp_path / "v"), "--size", "64", "--columns", "1"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "v").iterdir()) == sorted(
        [f"{safe_id(v)}.png" for v in accepted] + ["gallery.png"]
    )
    one = np.asarray(Image.open(tmp_path / "v" / f"{safe_id(accepted[0])}.png"))
    assert one.shape == (64, 192, 3)
    g = np.asarray(Image.open(tmp_path / "v" / "gallery.png"))
    assert g.shape[1] == 192 and g.shape[0] > len(accepted) * 64  # stacked, with caption strips
    r = CliRunner().invoke(
        app, ["views", str(ws.path), queue[0], queue[1], "--out", str(tmp_path / "g.png"), "--size", "64", "--max", "1"]
    )
    assert r.exit_code == 0, r.output
    assert (tmp_path / "g.png").is_file() and sorted(p.name for p in tmp_path.iterdir()) == ["g.png", "v"]
    assert np.asarray(Image.open(tmp_path / "g.png")).shape[0] < 2 * 64  # --max 1: one video
    r = CliRunner().invoke(app, ["views", str(ws.path), "nope", "--out", str(tmp_path / "x")])
    assert isinstance(r.exception, InputError) and "nope" in str(r.exception)
    assert CliRunner().invoke(app, ["views", "--help"]).exit_code == 0


def test_project_box_is_the_pinhole_projection_of_the_corners():
    from every9d.tools.views import BOX_EDGES, project_box

    K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    corners, axes = project_box(K, np.eye(3), np.array([0.0, 0, 5]), np.array([2.0, 2, 2]))
    # corner signs: bit b of the index is axis b; corner 7 = (+1, +1, +1) at depth 6
    np.testing.assert_allclose(corners[7], [50 + 100 / 6, 40 + 100 / 6])
    np.testing.assert_allclose(corners[0], [50 - 100 / 4, 40 - 100 / 4])
    np.testing.assert_allclose(axes[0], [50, 40])  # the centre
    np.testing.assert_allclose(axes[3], [50, 40])  # TOP points at the camera: on the centre's ray
    np.testing.assert_allclose(axes[1], [50 + 100 / 5, 40])  # LEFT is +x: to the image's right
    assert len(BOX_EDGES) == 12 and all(bin(a ^ b).count("1") == 1 for a, b in BOX_EDGES)
    behind, _ = project_box(K, np.eye(3), np.array([0.0, 0, 0.5]), np.array([2.0, 2, 2]))
    assert np.isnan(behind[0]).all() and np.isfinite(behind[7]).all()


def test_frame_overlays_put_the_reference_box_on_its_object(tmp_path):
    """The reference's pose (its ground-truth annotation) drawn with each frame's own camera lands on the
    object: the projected box covers the frame's mask (a wrong composition of frames would miss it)."""
    from PIL import Image
    from tools_fixtures import aligned_workspace

    from every9d.data.loaders import load_sequence
    from every9d.geometry.box import box_corners
    from every9d.pipeline.poses import recon_cameras
    from every9d.tools.views import frame_overlays

    ws = aligned_workspace(tmp_path / "ws")
    ref = ws.clusters(1)[0].reference_video
    strip = frame_overlays(ws, ref, 1, size=96)
    assert strip.shape[0] == 96 and strip.shape[1] >= 3 * 96
    pose = ws.pose(1, ref)
    frames, cameras = recon_cameras(ws, ref)
    seq = load_sequence(ws.data_root, ws.format, ref)
    pos = {int(f): i for i, f in enumerate(seq.frame_numbers)}
    for k in (0, len(frames) - 1):
        T = cameras[k].cam_from_world @ pose.world_from_obj
        c = box_corners(T.R, T.t, pose.extent)
        px = (c @ cameras[k].K.T)[:, :2] / c[:, 2:3]
        mask = seq.mask(pos[int(frames[k])]) > 0.5
        ys, xs = np.nonzero(mask)
        inside = (
            (xs >= px[:, 0].min() - 1)
            & (xs <= px[:, 0].max() + 1)
            & (ys >= px[:, 1].min() - 1)
            & (ys <= px[:, 1].max() + 1)
        )
        assert inside.mean() > 0.95, inside.mean()
        box_area = np.ptp(px[:, 0]) * np.ptp(px[:, 1])
        assert box_area < 4 * mask.sum()  # and it is not a box around everything
    Image.fromarray(strip).save(tmp_path / "frames.png")
    ws.close()
