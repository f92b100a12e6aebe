"""`every9d annotate WS`: the reference annotation tool, on viser (WebGL in the browser).

For the reference on screen the tool shows its masked, coloured object cloud, the current LEFT/BACK/TOP
axes (red/green/blue) at the centre of the box refitted live in that frame (the alignment stage's
robust `fit_box`), the category's rule in words and which axes it leaves free (a bottle needs only TOP),
and a strip of the video's frames. A person places the axes coarsely, then refines them by 1 degree:

    C / Shift+C     next / previous of the 24 axis-aligned frames of the cloud's principal axes
    G               TOP = the cameras' mean up (a fresh reference starts there)
    1 / 2 / 3       active axis LEFT / BACK / TOP (for T, R and P); its button is lit in the axis's colour
    T / Shift+T     turn the frame 90 degrees about the active axis (+ / -)
    R               reverse: 180 degrees about the active axis
    P               set the active axis from two clicked points (first -> second)
    Y/H, I/K, J/L   +/-1 degree about LEFT, BACK, TOP; with Shift +/-15 degrees
    Z / Shift+Z     undo / redo (of the frame)
    4 / 5 / 6 / 7   front / top / right / free view (the camera orbits the object's centre)
    Enter           save (review mode: confirm, or save the correction)
    U               undo the tab's last save: the annotation is taken back and its reference reopened
    N               leave this reference for later (next one)

No key means the opposite of what it means in the verification tool: U takes back the last save here
as there it takes back the last decision, and its F (filter) and O (second opinion) do nothing here.
Exact values can be typed (x-y-z angles, or a pasted 3x3 matrix: checked to be a
rotation); the angle fields and the read-outs follow every action. W/A/S/D, Q/E and the arrow keys stay
viser's camera keys.

Save writes `world_from_obj` (world:<video>_from_obj: columns LEFT/BACK/TOP, origin the box centre) and
the refitted extent to the workspace in one transaction (`annotate_reference`), with the person's name
and the seconds spent; U takes it back (`unannotate_reference`: refused once it was reviewed or videos
were aligned to it). With `review=True` the tool goes through the annotated references that no review
covers: Enter with the frame untouched confirms it, with a changed frame saves a correction; both the
original and the reviewer's record are kept (`every9d.pipeline.stages.review_reference`).

Each browser tab is its own viser client with its own reference: references are leased (workspace
table `leases`), so two people never get the same one; a tab's lease ends when it disconnects (and
expires `lease_s` after its last renewal if the server could not tell).
"""

from __future__ import annotations

import contextlib
import io
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from every9d.errors import InputError, require
from every9d.geometry import OBJ, Similarity, world_frame
from every9d.geometry.box import box_corners
from every9d.tools import annotation_math as F
from every9d.tools.server import (
    DEFAULT_ANNOTATE_PORT,
    DEFAULT_HOST,
    Access,
    TokenProxy,
    WorkspaceThread,
    check_access,
    check_port,
    free_loopback_port,
    tool_url,
)

SOURCE = "annotation tool"
VIEW_NAMES = ("front", "top", "right", "free")
# +/- about LEFT, BACK, TOP: not U, O or F, which the verification tool uses (W/A/S/D/Q/E move viser's camera)
FINE_KEYS = (("Y", "H"), ("I", "K"), ("J", "L"))
AXIS_COLORS = ("red", "green", "blue")  # as the scene draws LEFT, BACK, TOP
# view -> (viewing direction d, image up v) in object coordinates (`every9d.tools.views` for the first three)
VIEW_DIRECTIONS = {
    "front": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    "top": ((0.0, 0.0, -1.0), (0.0, 1.0, 0.0)),
    "right": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "free": ((0.55, 0.65, -0.5), (0.0, 0.0, 1.0)),  # from front-right, above
}


@dataclass
class AnnotateConfig:
    """Options of the annotation tool (the CLI's --host/--port/--token/--user/--review)."""

    host: str = DEFAULT_HOST
    port: int = DEFAULT_ANNOTATE_PORT
    token: str | None = None
    user: str = "annotator"
    review: bool = False
    lease_s: float = 120.0
    display_points: int = 40000  # points sent to the browser
    fit_points: int = 60000  # points used for the principal axes and the box
    strip_frames: int = 6
    strip_height: int = 90
    quantile: float = 0.02  # robust box extent, as the alignment stage refits boxes


@dataclass
class Reference:
    """What the tool shows of one video: its object cloud (world:<video>), its cameras' rotations, a
    strip of its frames, and (review mode) the annotation under review."""

    video_id: str
    category: str
    iteration: int
    points: np.ndarray
    colors: np.ndarray | None
    cameras_R: np.ndarray
    strip: np.ndarray | None
    original: object | None = None  # the Annotation under review
    aligned: int = 0  # review: videos aligned to the annotation in this iteration
    verified: int = 0  # review: of those, already decided (a correction would change what a person accepted)


def _strided(n: int, k: int) -> np.ndarray:
    return np.arange(n) if n <= k else np.linspace(0, n - 1, k).round().astype(int)


def frame_strip(ws, video_id: str, frame_numbers, n: int, height: int) -> np.ndarray | None:
    """(height, W, 3) uint8: n of the video's reconstructed frames side by side (None if the data
    cannot be read: the tool still works without it)."""
    from PIL import Image

    from every9d.tools.views import reconstructed_frames

    try:
        tiles = []
        for _, image in reconstructed_frames(ws, video_id, frame_numbers, n):
            im = Image.fromarray(np.asarray(image, np.uint8))
            tiles.append(np.asarray(im.resize((max(1, round(im.width * height / im.height)), height))))
    except (InputError, OSError, ValueError, KeyError):
        return None
    return np.concatenate(tiles, axis=1) if tiles else None


def load_reference(ws, video_id: str, config: AnnotateConfig, review: bool) -> Reference:
    """Read what the tool needs of a reference (InputError if it cannot be shown)."""
    from every9d.pipeline.poses import recon_cameras
    from every9d.tools.views import object_cloud

    if not ws.has_video(video_id):
        raise InputError(f"unknown video {video_id!r}")
    it = ws.current_iteration()
    if it is None or ws.reference_of(it, video_id) != video_id:
        raise InputError(f"video '{video_id}' is not a reference of the current iteration ({it})")
    original = ws.annotation(video_id) if review else None
    if review and (original is None or original.iteration != it):
        raise InputError(f"reference '{video_id}' has no annotation of iteration {it} to review")
    points, colors = object_cloud(ws, video_id)
    frame_numbers, cameras = recon_cameras(ws, video_id)
    keep = _strided(len(points), config.fit_points)
    strip = frame_strip(ws, video_id, frame_numbers, config.strip_frames, config.strip_height)
    return Reference(
        video_id,
        ws.video(video_id).category,
        it,
        np.asarray(points, np.float64)[keep],
        None if colors is None else np.asarray(colors, np.uint8)[keep],
        np.stack([c.R for c in cameras]),
        strip,
        original,
        ws.aligned_to_count(it, video_id) if review else 0,
        ws.decided_aligned_to(it, video_id) if review else 0,
    )


class AnnotationState:
    """One person's work on one reference: the current frame (with undo/redo), its refitted box, the
    active axis, two-point picking, and how many actions and seconds it took. No browser involved.
    `resume`: the frame of a save taken back, where the reference reopens (one undo from the fresh start).
    `frame_index` is the axis-aligned frame that C steps on from: the last of the 24 the frame was."""

    def __init__(
        self,
        ref: Reference,
        quantile: float = 0.02,
        clock: Callable[[], float] = time.monotonic,
        resume: np.ndarray | None = None,
    ):
        self.ref, self.quantile, self.clock = ref, quantile, clock
        self.frames = F.axis_aligned_frames(F.principal_axes(ref.points))
        self.up = F.mean_up(ref.cameras_R)
        self.frame_index, R0 = F.start_frame(self.frames, self.up)
        if ref.original is not None:
            R0 = F.as_rotation(ref.original.world_from_obj.R, "annotation under review")
        self.history = F.History()
        self.history.push(R0)
        if resume is not None:
            self.history.push(F.as_rotation(resume, "frame taken back"))
        self.active = 2
        self.actions = 0
        self.picked: list[np.ndarray] = []
        self.picking = False
        self.last_pair: tuple[np.ndarray, np.ndarray] | None = None
        self.started = clock()
        self._moved()
        from every9d.tools.views import point_spacing

        # a click picks a point within a few point spacings of its ray (sparse clouds have gaps)
        self.pick_tolerance = max(0.02 * float(np.max(self.extent)), 3.0 * point_spacing(ref.points))

    @property
    def R(self) -> np.ndarray:
        return self.history.current

    @property
    def seconds(self) -> float:
        return self.clock() - self.started

    @property
    def unchanged(self) -> bool:
        """Whether the frame is the one the reference was opened with (review: a confirmation)."""
        return bool(np.array_equal(self.R, self.history.states[0]))

    @property
    def aligned_index(self) -> int | None:
        """Which of the 24 axis-aligned frames the current frame is (None: turned off them)."""
        hits = np.flatnonzero(np.all(np.abs(self.frames - self.R) < 1e-9, axis=(1, 2)))
        return int(hits[0]) if len(hits) else None

    def _moved(self) -> None:
        """After every change of the frame (undo and redo too): refit the box, and let C step on from
        the axis-aligned frame on screen."""
        self.center, self.extent = F.refit_box(self.ref.points, self.R, self.quantile)
        k = self.aligned_index
        if k is not None:
            self.frame_index = k

    def _set(self, R: np.ndarray) -> None:
        self.history.push(F.as_rotation(R, "new frame"))
        self._moved()

    def _count(self) -> None:
        self.actions += 1

    # ---- the actions (one per key) -------------------------------------------------------
    def cycle(self, step: int) -> None:
        self._count()
        self.frame_index = (self.frame_index + step) % len(self.frames)
        self._set(self.frames[self.frame_index])

    def top_to_mean_up(self) -> None:
        self._count()
        self._set(F.align_axis(self.R, 2, self.up))

    def select(self, axis: int) -> None:
        self._count()
        if axis not in (0, 1, 2):
            raise InputError(f"active axis must be 0, 1 or 2, got {axis!r}")
        self.active = axis

    def turn(self, axis: int, deg: float) -> None:
        self._count()
        self._set(F.turn(self.R, axis, deg))

    def turn_active(self, deg: float) -> None:
        self.turn(self.active, deg)

    def start_pick(self) -> None:
        self._count()
        self.picking, self.picked = True, []

    def pick(self, point) -> bool:
        """A clicked point while picking; the second one sets the active axis. Returns whether it did."""
        self.picked.append(np.asarray(point, dtype=np.float64))
        if len(self.picked) < 2:
            return False
        a, b = self.picked[:2]
        # the pose first, then the pair: whoever sees the pair (the page's read-outs, a test) sees its pose
        self._set(F.align_axis(self.R, self.active, F.two_point_direction(a, b)))
        self.picking, self.picked, self.last_pair = False, [], (a, b)
        return True

    def typed_angles(self, angles) -> None:
        self._count()
        self._set(F.rotation_from_euler_deg(angles))

    def typed_matrix(self, text: str) -> None:
        """Nine numbers (row-major R, columns LEFT/BACK/TOP), separated by spaces, commas or brackets."""
        self._count()
        cleaned = text.replace("[", " ").replace("]", " ").replace(",", " ").replace(";", " ").split()
        try:
            values = [float(v) for v in cleaned]
        except ValueError:
            raise InputError("typed matrix: expected 9 numbers (row-major R)") from None
        if len(values) != 9:
            raise InputError(f"typed matrix: expected 9 numbers (row-major R), got {len(values)}")
        self._set(F.as_rotation(np.reshape(values, (3, 3)), "typed matrix"))

    def undo(self) -> bool:
        self._count()
        R = self.history.undo()
        if R is not None:
            self._moved()
        return R is not None

    def redo(self) -> bool:
        self._count()
        R = self.history.redo()
        if R is not None:
            self._moved()
        return R is not None

    def annotation(self) -> tuple[Similarity, np.ndarray]:
        """The current annotation: (world:<video>_from_obj, extent)."""
        if self.ref.original is not None and self.unchanged:
            return self.ref.original.world_from_obj, np.asarray(self.ref.original.extent)
        return Similarity(self.R, self.center, 1.0, dst=world_frame(self.ref.video_id), src=OBJ), self.extent.copy()


def _wxyz(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


class _ClientUI:
    """The panels, scene and keys of one browser tab (viser client)."""

    def __init__(self, app: AnnotateApp, client):
        self.app, self.client = app, client
        self.holder = f"annotate-{app.instance}-{client.client_id}"
        self.lock = threading.RLock()
        self.state: AnnotationState | None = None
        self.view = "free"
        self.message = ""
        self.saved = 0
        self.saved_seconds = 0.0  # the time of this tab's saves, for the estimate of the time left
        self.saves: list[tuple[str, Similarity]] = []  # this tab's saved annotations, for U (take back)
        self._take_back_armed: tuple[str, int] | None = None  # (reference, actions) when U asked to confirm
        self.waiting = 0
        self.cloud = self.frame = None
        self._build()
        self.next_reference()

    # ---- layout ------------------------------------------------------------------------------
    def _build(self) -> None:
        gui, cfg = self.client.gui, self.app.config
        mode = "review" if cfg.review else "annotate"
        self.md_title = gui.add_markdown(f"**every9d {mode}** &middot; {cfg.user}")
        self.md_rule = gui.add_markdown("")
        self.strip = gui.add_image(
            np.zeros((8, 8, 3), np.uint8), label="frames of the video", format="jpeg", visible=False
        )
        self.md_state = gui.add_markdown("")
        with gui.add_folder("Coarse placement"):
            self._button("Next axis-aligned frame (C)", lambda s: s.cycle(1))
            self._button("Previous axis-aligned frame (Shift+C)", lambda s: s.cycle(-1))
            self._button("TOP = cameras' mean up (G)", lambda s: s.top_to_mean_up())
            # one button per axis: the active one is lit in its axis's colour and says so
            self.axis_buttons = []
            for k in range(3):
                b = gui.add_button(self._axis_label(k, False), color="gray")
                b.on_click(lambda _, k=k: self._act(lambda s: s.select(k)))
                self.axis_buttons.append(b)
            self._button("Turn +90 about active axis (T)", lambda s: s.turn_active(90))
            self._button("Reverse: 180 about active axis (R)", lambda s: s.turn_active(180))
            self._button("Active axis from two clicked points (P)", lambda s: self._start_pick(s))
        with gui.add_folder("Fine: degrees about each axis"):
            steps = (-F.COARSE_DEG, -F.FINE_DEG, F.FINE_DEG, F.COARSE_DEG)
            for k, (plus, minus) in enumerate(FINE_KEYS):
                group = gui.add_button_group(f"{F.AXIS_NAMES[k]} ({plus}/{minus}, Shift)", [f"{d:+g}" for d in steps])
                group.on_click(lambda e, k=k: self._act(lambda s: s.turn(k, float(e.target.value))))
        with gui.add_folder("Exact values", expand_by_default=False):
            self.angles = gui.add_vector3("x-y-z angles (deg)", (0.0, 0.0, 0.0), step=0.1)
            self._button("Apply angles", lambda s: s.typed_angles(np.asarray(self.angles.value, float)))
            self.matrix = gui.add_text("R (9 numbers, row-major)", "")
            self._button("Apply R", lambda s: s.typed_matrix(self.matrix.value))
        with gui.add_folder("View (4/5/6/7)"):
            self.view_group = gui.add_button_group("Camera", list(VIEW_NAMES))
            self.view_group.on_click(lambda e: self._set_view(e.target.value))
        self._button("Undo (Z)", lambda s: s.undo())
        self._button("Redo (Shift+Z)", lambda s: s.redo())
        save_label = "Confirm / save correction (Enter)" if cfg.review else "Save annotation (Enter)"
        self.save_button = gui.add_button(save_label, color="green")
        self.save_button.on_click(lambda _: self.save())
        if not cfg.review:  # a review is kept beside the annotation it reviewed: nothing to take back
            self.take_back_button = gui.add_button("Undo last save: reopen it (U)")
            self.take_back_button.on_click(lambda _: self.take_back())
        self.next_button = gui.add_button("Leave for later: next reference (N)")
        self.next_button.on_click(lambda _: self.next_reference(skip_current=True))
        self.choice = gui.add_dropdown("Open reference", ("-",))
        self.open_button = gui.add_button("Open the chosen reference")
        self.open_button.on_click(lambda _: self.open(self.choice.value))
        self._keys()

    @staticmethod
    def _axis_label(k: int, active: bool) -> str:
        name = F.AXIS_NAMES[k]
        return f"{name} is the active axis ({k + 1})" if active else f"Make {name} active ({k + 1})"

    def _button(self, label: str, fn: Callable[[AnnotationState], object]) -> None:
        b = self.client.gui.add_button(label)
        b.on_click(lambda _: self._act(fn))

    def _keys(self) -> None:
        keys: list[tuple[str, str, str | None, Callable]] = [
            ("Next axis-aligned frame", "C", None, lambda: self._act(lambda s: s.cycle(1))),
            ("Previous axis-aligned frame", "C", "shift", lambda: self._act(lambda s: s.cycle(-1))),
            ("TOP = cameras' mean up", "G", None, lambda: self._act(lambda s: s.top_to_mean_up())),
            ("Turn +90 about the active axis", "T", None, lambda: self._act(lambda s: s.turn_active(90))),
            ("Turn -90 about the active axis", "T", "shift", lambda: self._act(lambda s: s.turn_active(-90))),
            ("Reverse: 180 about the active axis", "R", None, lambda: self._act(lambda s: s.turn_active(180))),
            ("Active axis from two clicked points", "P", None, lambda: self._act(lambda s: self._start_pick(s))),
            ("Undo", "Z", None, lambda: self._act(lambda s: s.undo())),
            ("Redo", "Z", "shift", lambda: self._act(lambda s: s.redo())),
            ("Save", "enter", None, self.save),
            ("Undo the last save (reopen it)", "U", None, self.take_back),
            ("Next reference", "N", None, lambda: self.next_reference(skip_current=True)),
        ]
        for k in range(3):
            keys.append(
                (f"Active axis {F.AXIS_NAMES[k]}", str(k + 1), None, lambda k=k: self._act(lambda s: s.select(k)))
            )
        for k, (plus, minus) in enumerate(FINE_KEYS):
            for key, sign in ((plus, 1.0), (minus, -1.0)):
                keys.append(
                    (
                        f"{F.AXIS_NAMES[k]} {sign * F.FINE_DEG:+g} deg",
                        key,
                        None,
                        lambda k=k, d=sign * F.FINE_DEG: self._act(lambda s: s.turn(k, d)),
                    )
                )
                keys.append(
                    (
                        f"{F.AXIS_NAMES[k]} {sign * F.COARSE_DEG:+g} deg",
                        key,
                        "shift",
                        lambda k=k, d=sign * F.COARSE_DEG: self._act(lambda s: s.turn(k, d)),
                    )
                )
        for i, name in enumerate(VIEW_NAMES):
            keys.append((f"{name} view", str(4 + i), None, lambda name=name: self._set_view(name)))
        for label, key, modifier, fn in keys:
            cmd = self.client.gui.add_command(label, hotkey=key, modifier=modifier)
            cmd.on_trigger(lambda _e, fn=fn: fn())

    # ---- actions -----------------------------------------------------------------------------
    def _notify(self, title: str, body: str, color: str = "red") -> None:
        self.message = f"{title}: {body}"
        try:
            self.client.add_notification(title, body, auto_close_seconds=6.0, color=color)
        except Exception:  # the tab went away
            pass

    def _act(self, fn: Callable[[AnnotationState], object]) -> None:
        with self.lock:
            if self.state is None:
                self._notify("Nothing to annotate", "no reference is open")
                return
            self.message = ""
            try:
                fn(self.state)
            except InputError as exc:
                self._notify("Not applied", str(exc))
            self._redraw()

    def _start_pick(self, s: AnnotationState) -> None:
        s.start_pick()
        self.message = (
            f"click two points of the cloud: {F.AXIS_NAMES[s.active]} will point from the first to the second"
        )

        @self.client.scene.on_click()
        def _(event) -> None:
            with self.lock:
                st = self.state
                if st is None or not st.picking:
                    self.client.scene.remove_click_callback("all")
                    return
                scale = float(np.max(st.extent)) if np.all(st.extent > 0) else 1.0
                idx = F.nearest_on_ray(st.ref.points, event.ray_origin, event.ray_direction, st.pick_tolerance)
                if idx is None:
                    self._notify("No point there", "click on the object's cloud", "orange")
                    return
                p = st.ref.points[idx]
                self.client.scene.add_icosphere(
                    f"/picked/{len(st.picked)}", radius=0.015 * scale, color=(255, 220, 0), position=p
                )
                try:
                    done = st.pick(p)
                except InputError as exc:
                    self._notify("Not applied", str(exc))
                    done = True
                    st.picking, st.picked = False, []
                if done:
                    self.client.scene.remove_click_callback("all")
                    for k in range(2):
                        with contextlib.suppress(Exception):
                            self.client.scene.add_icosphere(f"/picked/{k}", radius=1e-6, visible=False)
                    self.message = ""
                else:
                    self.message = "now click the second point"
                self._redraw()

    def _set_view(self, name: str) -> None:
        with self.lock:
            if self.state is not None:
                self.state._count()
            self.view = name
            self._place_camera()
            self._redraw()

    def _place_camera(self) -> None:
        s = self.state
        if s is None:
            return
        d, v = (np.asarray(x, float) for x in VIEW_DIRECTIONS[self.view])
        d = d / np.linalg.norm(d)
        dist = 1.7 * float(np.linalg.norm(s.extent)) + 1e-6
        centre = s.center
        up = s.up if self.view == "free" else s.R @ v
        with self.client.atomic():  # position first: setting it moves look_at along
            self.client.camera.position = centre - dist * (s.R @ d)
            self.client.camera.look_at = centre
            self.client.camera.up_direction = up

    # ---- drawing -----------------------------------------------------------------------------
    def _draw_cloud(self) -> None:
        s = self.state
        assert s is not None
        ref = s.ref
        keep = _strided(len(ref.points), self.app.config.display_points)
        pts = ref.points[keep].astype(np.float32)
        cols = ref.colors[keep] if ref.colors is not None else np.full((len(keep), 3), 200, np.uint8)
        size = float(np.linalg.norm(s.extent)) / 70.0
        self.cloud = self.client.scene.add_point_cloud(
            "/cloud", pts, cols, point_size=size, precision="float32", point_shape="circle"
        )
        self.client.scene.set_up_direction(tuple(float(x) for x in s.up))
        if ref.strip is not None:
            self.strip.image = ref.strip
            self.strip.visible = True
        else:
            self.strip.visible = False

    def _redraw(self) -> None:
        """Everything on screen that shows the state (scene, read-outs, angle fields, the active axis's
        button): every action ends here, so that none of it goes stale."""
        s = self.state
        if s is None:
            ws_path = self.app.ws_path
            nxt = f"`every9d align {ws_path}`" + (
                "" if self.app.config.review else f" (or `every9d annotate {ws_path} --review`)"
            )
            self.md_state.content = (
                f"{self.saved} saved in this tab"
                + (f"\n\n_{self.message}_" if self.message else "")
                + (f"\n\nNext: {nxt}" if self.waiting == 0 else "")
            )
            return
        scale = float(np.max(s.extent))
        with self.client.atomic():
            self.frame = self.client.scene.add_frame(
                "/obj", axes_length=0.6 * scale, axes_radius=0.012 * scale, wxyz=_wxyz(s.R), position=s.center
            )
            corners = box_corners(np.eye(3), np.zeros(3), s.extent)
            edges = np.array(
                [(corners[i], corners[i | (1 << b)]) for i in range(8) for b in range(3) if not i & (1 << b)]
            )
            self.client.scene.add_line_segments(
                "/obj/box", edges.astype(np.float32), colors=(235, 235, 235), thickness=1.5, thickness_units="screen"
            )
            for k, name in enumerate(F.AXIS_NAMES):
                tip = np.zeros(3)
                tip[k] = 0.62 * scale
                label = f"{name} (active)" if k == s.active else name
                self.client.scene.add_label(f"/obj/{name}", label, position=tuple(tip))
        for k, button in enumerate(self.axis_buttons):
            label, color = self._axis_label(k, k == s.active), AXIS_COLORS[k] if k == s.active else "gray"
            if (button.label, button.color) != (label, color):
                button.label, button.color = label, color
        angles = F.euler_deg(s.R)
        self.angles.value = tuple(float(a) for a in angles)
        k = s.aligned_index
        frame = (
            f"frame {k + 1}/24" if k is not None else f"not one of the 24 frames (C steps on from {s.frame_index + 1})"
        )
        rule = F.rule_summary(s.ref.category)
        free = rule.free
        unneeded = [F.AXIS_NAMES[k] for k in range(3) if k not in rule.needed]
        self.md_rule.content = (
            f"**{s.ref.category}** &middot; `{s.ref.video_id}`\n\n**Rule:** {rule.text}\n\n"
            + "".join(f"- {d}\n" for d in rule.definitions)
            + f"\n**Free:** {free}"
            + (f" (no time on {', '.join(unneeded)})" if unneeded else "")
        )
        lines = [
            f"active axis **{F.AXIS_NAMES[s.active]}** &middot; view **{self.view}** &middot; {frame}",
            f"x-y-z angles {angles[0]:.1f}, {angles[1]:.1f}, {angles[2]:.1f} deg &middot; "
            f"extent {s.extent[0]:.3g} x {s.extent[1]:.3g} x {s.extent[2]:.3g}",
            f"{s.actions} actions, {s.seconds:.0f} s on this reference &middot; {self.saved} saved in this tab "
            "&middot; "
            f"{self.waiting} await {'review' if self.app.config.review else 'annotation'}",
        ]
        if self.app.config.review and s.ref.original is not None:
            o = s.ref.original
            lines.append(
                f"reviewing the annotation by **{o.who}**: "
                + ("unchanged (Enter confirms)" if s.unchanged else "changed (Enter saves a correction)")
            )
            # said before the person starts: what a correction would do, or that it cannot be saved
            if s.ref.verified:
                lines.append(
                    f"**{s.ref.verified} of the videos aligned to it are verified already**: only a confirmation "
                    "can be saved (a correction would change poses a person accepted; undo those decisions first)"
                )
            elif s.ref.aligned:
                lines.append(
                    f"a correction redoes the {s.ref.aligned} alignments made from it (run `every9d align` after)"
                )
        done, total = self.saved, self.saved + self.waiting
        if total:
            pace = self.saved_seconds / self.saved if self.saved else None
            eta = f"about {max(1, round(self.waiting * pace / 60))} min left at your pace" if pace else "-"
            bar = "#" * round(20 * done / total) + "-" * (20 - round(20 * done / total))
            lines.append(f"`[{bar}]` {done} of {total} in this tab's queue &middot; {eta}")
        if self.message:
            lines.append(f"_{self.message}_")
        self.md_state.content = "\n\n".join(lines)

    # ---- references --------------------------------------------------------------------------
    def _candidates(self, ws) -> list[str]:
        from every9d.pipeline.stages import pending_references

        it = ws.current_iteration()
        if it is None:
            return []
        if self.app.config.review:
            return ws.unreviewed_annotations(it)
        return [r.video_id for r in pending_references(ws, it)]

    def next_reference(self, skip_current: bool = False) -> None:
        """Open the first reference awaiting work that no other tab holds (after the current one, when
        leaving it for later)."""
        with self.lock:
            current = self.state.ref.video_id if self.state is not None else None
            tool, cfg = self._tool, self.app.config

            def work(ws):
                it, now = ws.current_iteration(), self.app.clock()
                cands = self._candidates(ws)
                if skip_current and current in cands:  # rotate: the one left for later goes last
                    i = cands.index(current)
                    cands = cands[i + 1 :] + cands[: i + 1]
                ws.release_leases(self.holder, tool)
                got = (
                    ws.acquire_leases(tool, it, cands, self.holder, cfg.user, 1, cfg.lease_s, at=now)
                    if it is not None
                    else []
                )
                vid = got[0] if got else None
                ref = load_reference(ws, vid, cfg, cfg.review) if vid else None
                return ref, self._free_choices(ws, cands, now), len(cands)

            try:
                ref, choices, waiting = self.app.ws.call(work)
            except InputError as exc:
                self._notify("Cannot open the next reference", str(exc))
                self._redraw()
                return
            self._show(ref, choices, waiting)

    @property
    def _tool(self) -> str:
        return "review" if self.app.config.review else "annotate"

    def _free_choices(self, ws, cands: list[str], now: float) -> list[str]:
        it = ws.current_iteration()
        out = []
        for v in cands:
            lease = ws.lease_of(self._tool, it, v, at=now)
            if lease is None or lease.holder == self.holder:
                out.append(v)
        return out

    def open(self, video_id: str) -> None:
        """Open a chosen reference (refused if another tab holds it, or it awaits nothing)."""
        with self.lock:
            cfg, tool = self.app.config, self._tool

            def work(ws):
                it, now = ws.current_iteration(), self.app.clock()
                if not isinstance(video_id, str) or not ws.has_video(video_id):
                    raise InputError(f"unknown video {video_id!r}")
                cands = self._candidates(ws)
                if video_id not in cands:
                    what = "review" if cfg.review else "annotation"
                    raise InputError(f"'{video_id}' does not await {what} in iteration {it}")
                lease = ws.take_lease(tool, it, video_id, self.holder, cfg.user, cfg.lease_s, at=now)
                if lease is not None and lease.holder != self.holder:
                    raise InputError(f"'{video_id}' is open in another tab ({lease.who})")
                ref = load_reference(ws, video_id, cfg, cfg.review)
                mine = [r.video_id for r in ws.leases(tool, at=now) if r.holder == self.holder]
                for v in [v for v in mine if v != video_id]:
                    ws.release_leases(self.holder, tool, v)
                return ref, self._free_choices(ws, cands, now), len(cands)

            try:
                ref, choices, waiting = self.app.ws.call(work)
            except InputError as exc:
                self._notify("Cannot open", str(exc))
                self._redraw()
                return
            self._show(ref, choices, waiting)

    def _show(self, ref: Reference | None, choices: list[str], waiting: int, resume: np.ndarray | None = None) -> None:
        self.waiting = waiting
        self.client.scene.remove_click_callback("all")
        self.choice.options = tuple(choices) if choices else ("-",)
        if ref is None:
            self.state = None
            what = "review" if self.app.config.review else "annotation"
            self.md_rule.content = f"**Nothing awaits {what}** in this workspace (or the other tabs hold what does)."
            self._redraw()
            for handle in (self.cloud, self.frame):
                if handle is not None:
                    with contextlib.suppress(Exception):
                        handle.remove()
            self.cloud = self.frame = None
            return
        self.state = AnnotationState(ref, self.app.config.quantile, resume=resume)
        if ref.video_id in choices:
            self.choice.value = ref.video_id
        self._draw_cloud()
        self._redraw()
        self._place_camera()

    def save(self) -> None:
        """Write the annotation (or the review) in one transaction; then open the next reference."""
        with self.lock:
            s = self.state
            if s is None:
                self._notify("Nothing to save", "no reference is open")
                return
            T, extent = s.annotation()
            seconds = s.seconds
            cfg, tool, vid = self.app.config, self._tool, s.ref.video_id
            unchanged = s.unchanged

            def work(ws):
                from every9d.pipeline.stages import annotate_reference, review_reference

                it = ws.current_iteration()
                lease = ws.take_lease(tool, it, vid, self.holder, cfg.user, cfg.lease_s, at=self.app.clock())
                if lease is not None and lease.holder != self.holder:
                    raise InputError(f"'{vid}' was opened in another tab ({lease.who}) meanwhile; not saved")
                with ws.transaction():
                    if cfg.review:
                        review_reference(ws, vid, "confirm" if unchanged else "correct", T, extent, cfg.user, seconds)
                    else:
                        annotate_reference(
                            ws,
                            vid,
                            T,
                            extent,
                            cfg.user,
                            SOURCE,
                            seconds=seconds,
                            n_frames=len(s.ref.cameras_R),
                            mode="single",
                        )
                    ws.release_leases(self.holder, tool, vid)

            try:
                self.app.ws.call(work)
            except InputError as exc:
                self._notify("Not saved", str(exc))
                self._redraw()
                return
            self.saved += 1
            self.saved_seconds += seconds
            self.app.saved.append(vid)
            if not cfg.review:
                self.saves.append((vid, T))
        self._notify("Saved", f"{vid}: {'review' if cfg.review else 'annotation'} written ({seconds:.0f} s)", "green")
        self.next_reference()

    def take_back(self) -> None:
        """Undo this tab's last save (U), or after a reload or restart the person's last standing one (the
        ledger, `undoable_annotation`): the annotation is taken back (`unannotate_reference`) and its
        reference reopened at the saved frame. Where the reference on screen has unsaved changes, a
        second U confirms dropping them."""
        with self.lock:
            if self.app.config.review:
                self._notify("Not in review mode", "a review cannot be undone here (it is kept beside the annotation)")
                self._redraw()
                return
            if self.saves:
                vid, T = self.saves[-1]
            else:  # after a reload or a restart: the person's last standing annotation, from the ledger

                def stored(ws):
                    from every9d.pipeline.stages import undoable_annotation

                    it = ws.current_iteration()
                    v = None if it is None else undoable_annotation(ws, it, self.app.config.user)
                    return None if v is None else (v, ws.annotation(v).world_from_obj)

                found = self.app.ws.call(stored)
                if found is None:
                    self._notify("Nothing to undo", f"{self.app.config.user} has no saved annotation to take back")
                    self._redraw()
                    return
                vid, T = found
            s = self.state
            if s is not None and not s.unchanged and self._take_back_armed != (s.ref.video_id, s.actions):
                self._take_back_armed = (s.ref.video_id, s.actions)
                self._notify(
                    "Press U again",
                    f"to reopen '{vid}': the changes to '{s.ref.video_id}' are not saved and would be dropped",
                    "orange",
                )
                self._redraw()
                return
            self._take_back_armed = None
            cfg, tool = self.app.config, self._tool

            def work(ws):
                from every9d.pipeline.stages import unannotate_reference

                it, now = ws.current_iteration(), self.app.clock()
                with ws.transaction():
                    ann = ws.annotation(vid)
                    if ann is not None and not (
                        np.allclose(ann.world_from_obj.R, T.R, atol=1e-9) and np.allclose(ann.world_from_obj.t, T.t)
                    ):
                        raise InputError(
                            f"cannot take back the annotation of '{vid}': it changed since this tab saved it"
                        )
                    taken = unannotate_reference(ws, vid, cfg.user, "single")
                    ws.release_leases(self.holder, tool)
                    lease = ws.take_lease(tool, it, vid, self.holder, cfg.user, cfg.lease_s, at=now)
                    if lease is not None and lease.holder != self.holder:
                        raise InputError(f"'{vid}' is open in another tab ({lease.who}); not taken back")
                    ref = load_reference(ws, vid, cfg, False)  # one that cannot be shown is not taken back
                cands = self._candidates(ws)
                return ref, taken, self._free_choices(ws, cands, now), len(cands)

            try:
                ref, taken, choices, waiting = self.app.ws.call(work)
            except InputError as exc:
                self._notify("Not undone", str(exc))
                self._redraw()
                return
            if self.saves and self.saves[-1][0] == vid:
                self.saves.pop()
                self.saved -= 1
            if vid in self.app.saved:
                del self.app.saved[max(i for i, v in enumerate(self.app.saved) if v == vid)]  # its last save
            self._notify(
                "Save undone", f"{vid}: annotation taken back; reopened at the saved frame (Z: the fresh start)", "blue"
            )
            self._show(ref, choices, waiting, resume=taken.world_from_obj.R)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.app.ws.call(lambda ws: ws.release_leases(self.holder))


class AnnotateApp:
    """The running annotation tool: a viser server on loopback behind a `TokenProxy` on the public
    address. `url`, `port`, `clients` (client id -> its UI, for tests), `stop()`. `clock` is the time
    (seconds) that every lease is taken, checked and renewed at (tests pass a fake one)."""

    def __init__(self, ws_path: str | Path, config: AnnotateConfig, clock: Callable[[], float] = time.time):
        viser = require("viser", "tools", "the annotation tool")
        self.config = config
        self.clock = clock
        self.instance = uuid.uuid4().hex[:8]
        self.ws = WorkspaceThread(ws_path)
        self.ws_path = Path(ws_path)
        self.saved: list[str] = []
        self.clients: dict[int, _ClientUI] = {}
        inner = free_loopback_port()
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints its inner address; ours is the proxy's
            self.viser = viser.ViserServer(host="127.0.0.1", port=inner, label="every9d annotate", verbose=False)
        try:
            self.viser.gui.configure_theme(control_width="large", show_share_button=False, dark_mode=True)
            self.viser.on_client_connect(self._connect)
            self.viser.on_client_disconnect(self._disconnect)
            self.proxy = TokenProxy(config.host, config.port, self.viser.get_port(), Access(config.host, config.token))
        except BaseException:
            self._stop_viser()
            self.ws.close()
            raise
        self.port = self.proxy.port
        self.url = tool_url(config.host, self.port, config.token)
        self._stop = threading.Event()
        self._renewer = threading.Thread(target=self._renew, name="every9d-leases", daemon=True)
        self._renewer.start()

    def _connect(self, client) -> None:
        try:
            ui = _ClientUI(self, client)
        except Exception as exc:  # one tab that cannot be built must not take the tool down
            client.add_notification("every9d annotate", f"cannot open this tab: {exc}", color="red")
            return
        self.clients[client.client_id] = ui

    def _disconnect(self, client) -> None:
        ui = self.clients.pop(client.client_id, None)
        if ui is not None:
            ui.close()

    def _renew(self) -> None:
        while not self._stop.wait(self.config.lease_s / 3):
            for ui in list(self.clients.values()):
                with contextlib.suppress(Exception):
                    self.ws.call(lambda ws, h=ui.holder: ws.renew_leases(h, self.config.lease_s, at=self.clock()))

    def _stop_viser(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):
            self.viser.stop()

    def stop(self) -> None:
        """Stop serving and close the workspace (a second call does nothing)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self.proxy.close()
        for ui in list(self.clients.values()):
            ui.close()
        self._stop_viser()
        self.ws.close()


def start_annotate(
    ws_path: str | Path, config: AnnotateConfig | None = None, clock: Callable[[], float] = time.time
) -> AnnotateApp:
    """Start the annotation tool on a workspace (checks host/token/port first); returns at once.
    `clock`: the lease time (see `AnnotateApp`)."""
    config = config or AnnotateConfig()
    check_access(config.host, config.token)
    if config.port != 0:  # 0: any free port (tests)
        check_port(config.host, config.port)
    return AnnotateApp(ws_path, config, clock)


__all__ = ["AnnotateApp", "AnnotateConfig", "AnnotationState", "Reference", "load_reference", "start_annotate"]
