"""The annotation tool (viser) in a real browser (headless Chromium, swiftshader WebGL) on a small
synthetic workspace: scripted keys reach the intended frame and Save writes it; the active axis's button
is lit and the read-outs show the state after every kind of action; U takes a stray save back and
reopens the reference; two tabs never get the same reference; typed input that is not a rotation is
refused and writes nothing; review mode keeps the original and the reviewer's record; the token is
required when set."""

import json
import re
import socket
import time

import numpy as np
import pytest
from tools_browser import save_screenshot
from tools_fixtures import FakeClock, aligned_workspace, clustered_workspace

from every9d.pipeline.poses import recon_cameras
from every9d.pipeline.stages import pending_references
from every9d.tools.annotate_app import SOURCE, AnnotateApp, AnnotateConfig
from every9d.tools.views import object_cloud

AXES = ("LEFT", "BACK", "TOP")


def _rot(axis, deg):
    """Independent reference: rotation about the unit coordinate axis `axis` by `deg` (Rodrigues)."""
    k = np.eye(3)[axis]
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = np.radians(deg)
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _angle(A, B):
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))))


def _wait(cond, what, timeout=30.0):
    t = time.time()
    while time.time() - t < timeout:
        v = cond()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def app_factory(tmp_path):
    apps = []

    def make(ws, clock=time.time, **kw):
        app = AnnotateApp(ws.path, AnnotateConfig(port=0, **kw), clock=clock)
        apps.append(app)
        return app

    yield make
    for a in apps:
        a.stop()


def _tab(browser, app, known=()):
    """Open a tab; returns (page, its UI in the server)."""
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    page.goto(app.url)
    ui = _wait(
        lambda: next((u for cid, u in app.clients.items() if cid not in known and u.state is not None), None),
        "the tab's UI",
    )
    page.get_by_text(
        "Save annotation (Enter)" if not app.config.review else "Confirm / save correction (Enter)"
    ).wait_for()
    return page, ui


def _press(page, ui, keys):
    for k in keys:
        before = ui.state.actions
        page.keyboard.press(k)
        _wait(lambda: ui.state is not None and ui.state.actions > before, f"key {k}")


def _lit_axis(page):
    """The axis whose button is lit: the one button saying it is active, in a colour the other two
    (which share one) do not have; None while that is not so."""
    buttons = page.get_by_role("button", name=re.compile(r"^(Make \w+ active|\w+ is the active axis) \(\d\)$"))
    shown = [(b.inner_text(), b.evaluate("e => getComputedStyle(e).backgroundColor")) for b in buttons.all()]
    active = [(text, bg) for text, bg in shown if "is the active axis" in text]
    others = {bg for text, bg in shown if text.startswith("Make")}
    if len(shown) != 3 or len(active) != 1 or len(others) != 1 or active[0][1] in others:
        return None
    return active[0][0].split()[0]


def _shows_state(page, ui):
    """Whether the page's read-outs (active axis, frame N/24, x-y-z angles, the angle fields) and the lit
    axis button are the state's, computed here from its rotation."""
    from scipy.spatial.transform import Rotation

    s = ui.state
    hits = [i for i, f in enumerate(s.frames) if np.allclose(f, s.R, atol=1e-9)]
    frame = f"frame {hits[0] + 1}/24" if hits else "not one of the 24 frames"
    angles = Rotation.from_matrix(s.R).as_euler("xyz", degrees=True)
    head = page.get_by_text(re.compile(r"^active axis ")).first.inner_text()
    line = page.get_by_text(re.compile(r"^x-y-z angles -?\d")).first.inner_text()
    fields = page.locator(".mantine-Flex-root", has_text="x-y-z angles (deg)").locator("input")
    shown = [float(x) for x in re.match(r"x-y-z angles (\S+), (\S+), (\S+) deg", line).groups()]
    typed = [float(fields.nth(i).input_value()) for i in range(3)]
    close = lambda a: bool(np.all(np.abs((np.subtract(a, angles) + 180) % 360 - 180) < 0.051))  # noqa: E731
    found = re.search(r"(frame \d+/24|not one of the 24 frames)", head)
    return (
        head.startswith(f"active axis {AXES[s.active]} ")
        and found is not None
        and found.group(1) == frame
        and close(shown)
        and close(typed)
        and _lit_axis(page) == AXES[s.active]
    )


def test_scripted_keys_reach_the_intended_frame_and_save_writes_it(browser, app_factory, tmp_path):
    ws = clustered_workspace(tmp_path / "ws")
    app = app_factory(ws, user="ann")
    page, ui = _tab(browser, app)
    s = ui.state
    vid = s.ref.video_id
    points, _ = object_cloud(ws, vid)
    # a fresh reference starts with TOP on the cameras' mean up (OpenCV: up = -second row of cam_from_world)
    _, cams = recon_cameras(ws, vid)
    up = -np.mean([c.R[1] for c in cams], axis=0)
    np.testing.assert_allclose(s.R[:, 2], up / np.linalg.norm(up), atol=1e-9)
    save_screenshot(page, tmp_path, "annotate_tool.png", docs=True)
    # C: an axis-aligned frame of the principal axes (every column is +- an eigenvector of the covariance)
    _press(page, ui, ["c", "c"])
    X = points - points.mean(0)
    evecs = np.linalg.eigh(X.T @ X)[1]
    assert np.allclose(np.sort(np.abs(evecs.T @ ui.state.R), axis=0)[-1], 1.0, atol=1e-9)
    R1 = ui.state.R.copy()
    # then: active BACK, +90 about it, +7 x 1 deg about TOP, +15 about LEFT, -2 x 1 deg about LEFT, undo, redo
    _press(page, ui, ["2", "t"] + ["j"] * 7 + ["Shift+Y", "h", "h", "z"])
    R_undone = ui.state.R.copy()
    _press(page, ui, ["Shift+Z"])
    intended = R1 @ _rot(1, 90) @ _rot(2, 7) @ _rot(0, 15) @ _rot(0, -2)
    assert _angle(R_undone, intended) == pytest.approx(1.0, abs=1e-6)  # the undone step was 1 degree
    save_screenshot(page, tmp_path, "annotate_keys.png")
    seconds_before = ui.state.seconds
    page.keyboard.press("Enter")
    ann = _wait(lambda: ws.annotation(vid), "the saved annotation")
    assert _angle(ann.world_from_obj.R, intended) < 1.0
    assert _angle(ann.world_from_obj.R, intended) < 1e-3  # exactly the composed turns
    assert ann.world_from_obj.name == f"world:{vid}_from_obj" and (ann.who, ann.source) == ("ann", SOURCE)
    assert ann.seconds >= seconds_before > 0
    # the extent and centre are the robust box in that frame (independent: quantiles of the cloud's coordinates)
    local = points @ intended
    lo, hi = np.quantile(local, 0.02, axis=0), np.quantile(local, 0.98, axis=0)
    np.testing.assert_allclose(ann.extent, hi - lo, rtol=1e-9)
    np.testing.assert_allclose(ann.world_from_obj.t, intended @ ((lo + hi) / 2), atol=1e-9)
    # saved as the iteration's reference pose and accepted; the tab moved on to the next reference
    assert ws.pose(1, vid).kind == "reference" and ws.decision(1, vid).decision == "accept"
    _wait(lambda: ui.state is not None and ui.state.ref.video_id != vid, "the next reference")
    page.close()


def test_the_active_axis_is_lit_and_the_read_outs_follow_every_kind_of_action(browser, app_factory, tmp_path):
    ws = clustered_workspace(tmp_path / "ws")
    app = app_factory(ws)
    page, ui = _tab(browser, app)
    page.get_by_text("Exact values").click()
    _wait(lambda: _shows_state(page, ui), "the read-outs of a fresh reference")
    assert _lit_axis(page) == "TOP"  # a fresh reference starts with TOP active

    def check(what, act):
        before = ui.state.actions
        act()
        _wait(lambda: ui.state.actions > before and _shows_state(page, ui), f"the read-outs after {what}")

    key = lambda k: lambda: page.keyboard.press(k)  # noqa: E731
    check("C", key("c"))
    first = ui.state.aligned_index
    assert first is not None and np.allclose(ui.state.R, ui.state.frames[first])
    for k in ("c", "z"):  # undo goes back to the first frame, and the read-out with it
        check(k, key(k))
    np.testing.assert_array_equal(ui.state.R, ui.state.frames[first])
    check("C after undo", key("c"))  # C steps on from the frame on screen
    np.testing.assert_array_equal(ui.state.R, ui.state.frames[(first + 1) % 24])
    for k in ("Shift+Z", "Shift+C", "g", "1", "t", "Shift+T", "r", "y", "Shift+L", "i", "5", "2"):
        check(k, key(k))
    assert _lit_axis(page) == "BACK"
    check("the TOP button", lambda: page.get_by_role("button", name="Make TOP active (3)", exact=True).click())
    assert ui.state.active == 2
    fields = page.locator(".mantine-Flex-root", has_text="x-y-z angles (deg)").locator("input")
    for i, v in enumerate(("10", "-20", "30")):
        fields.nth(i).fill(v)
        fields.nth(i).press("Tab")
    _wait(lambda: np.allclose(ui.angles.value, (10, -20, 30)), "the typed angles")
    check("Apply angles", lambda: page.get_by_role("button", name="Apply angles").click())
    np.testing.assert_allclose(ui.state.R, _rot(2, 30) @ _rot(1, -20) @ _rot(0, 10), atol=1e-12)
    box = page.locator(".mantine-Flex-root", has_text="R (9 numbers").locator("input").first
    box.fill("0 -1 0  1 0 0  0 0 1")
    box.press("Tab")
    _wait(lambda: ui.matrix.value.startswith("0 -1"), "the typed matrix")
    check("Apply R", lambda: page.get_by_role("button", name="Apply R").click())
    np.testing.assert_allclose(ui.state.R, _rot(2, 90), atol=1e-12)
    vid = ui.state.ref.video_id
    page.keyboard.press("n")  # the next reference: its own read-outs
    _wait(lambda: ui.state.ref.video_id != vid and _shows_state(page, ui), "the read-outs of the next reference")
    page.close()


def test_undo_last_save_takes_a_stray_enter_back_and_reopens_the_reference(browser, app_factory, tmp_path):
    ws = clustered_workspace(tmp_path / "ws")
    app = app_factory(ws, user="ann")
    tables = lambda: {k: v for k, v in ws.dump().items() if k not in ("leases", "effort", "sqlite_sequence")}  # noqa: E731
    before = tables()
    page, ui = _tab(browser, app)
    vid, R0 = ui.state.ref.video_id, ui.state.R.copy()
    page.keyboard.press("u")
    _wait(lambda: ui.message.startswith("Nothing to undo"), "U before any save")
    page.keyboard.press("Enter")  # the stray Enter: the starting frame is saved, the next reference opens
    _wait(lambda: ws.annotation(vid) is not None and ui.state.ref.video_id != vid, "the save and the next reference")
    other = ui.state.ref.video_id
    _press(page, ui, ["i"])  # work on the next reference: U asks before dropping it
    page.keyboard.press("u")
    _wait(lambda: ui.message.startswith("Press U again"), "the question")
    assert ws.annotation(vid) is not None and ui.state.ref.video_id == other
    page.get_by_role("button", name="Undo last save: reopen it (U)").click()  # the button confirms as well
    _wait(lambda: ui.state.ref.video_id == vid, "the reopened reference")
    assert ws.annotation(vid) is None and ws.pose(1, vid) is None and ws.decision(1, vid) is None
    assert tables() == before  # as before the save; the ledger keeps the save's time and adds the undo
    entries = [(e.action, e.who, e.video_id, e.outcome) for e in ws.effort_entries()]
    assert entries == [("annotation", "ann", vid, SOURCE), ("undo", "ann", vid, "annotation")]
    assert [(l.video_id, l.holder) for l in ws.leases("annotate")] == [(vid, ui.holder)]
    np.testing.assert_allclose(ui.state.R, R0)  # reopened at the saved frame
    page.get_by_text(re.compile("^0 actions, .* 0 saved in this tab")).wait_for()
    _wait(lambda: _shows_state(page, ui), "the read-outs of the reopened reference")
    _press(page, ui, ["j", "j"])  # now annotate it properly
    page.keyboard.press("Enter")
    ann = _wait(lambda: ws.annotation(vid), "the second save")
    assert _angle(ann.world_from_obj.R, R0 @ _rot(2, 2)) < 1e-4  # (arccos: 1e-6 degrees of rounding)
    page.close()


def test_two_tabs_never_get_the_same_reference_and_bad_input_writes_nothing(browser, app_factory, tmp_path):
    ws = clustered_workspace(tmp_path / "ws")
    app = app_factory(ws)
    page_a, ui_a = _tab(browser, app)
    page_b, ui_b = _tab(browser, app, known={k for k, u in app.clients.items() if u is ui_a})
    va, vb = ui_a.state.ref.video_id, ui_b.state.ref.video_id
    assert va != vb
    leases = {l.video_id: l.holder for l in ws.leases("annotate")}
    assert leases == {va: ui_a.holder, vb: ui_b.holder}
    before = ws.dump()
    # a typed matrix that is not a rotation: refused with a message, the frame and the workspace unchanged
    R_before = ui_b.state.R.copy()
    page_b.get_by_text("Exact values").click()
    box = page_b.locator(".mantine-Flex-root", has_text="R (9 numbers").locator("input").first
    box.fill("1 0 0  0 1 0  0 0 2")
    box.press("Tab")
    _wait(lambda: ui_b.matrix.value.strip() == "1 0 0  0 1 0  0 0 2", "the typed text")
    page_b.get_by_role("button", name="Apply R").click()
    _wait(lambda: "not a rotation" in ui_b.message, "the refusal")
    page_b.get_by_text("not a rotation").first.wait_for()
    np.testing.assert_array_equal(ui_b.state.R, R_before)
    # another tab's reference, an unknown video: refused, nothing changes
    ui_b.open(va)
    assert "open in another tab" in ui_b.message and ui_b.state.ref.video_id == vb
    ui_b.open("../../etc/passwd")
    assert "unknown video" in ui_b.message and ui_b.state.ref.video_id == vb
    strip_dump = lambda d: {k: v for k, v in d.items() if k != "leases"}  # noqa: E731
    assert strip_dump(ws.dump()) == strip_dump(before)
    # a valid typed matrix is applied
    R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    box.fill(json.dumps(R.tolist()))
    box.press("Tab")
    _wait(lambda: ui_b.matrix.value.startswith("[["), "the typed text")
    page_b.get_by_role("button", name="Apply R").click()
    _wait(lambda: np.allclose(ui_b.state.R, R), "the typed rotation")
    # tab A goes away: its lease ends, and B may open its reference
    page_a.close()
    _wait(lambda: all(l.holder != ui_a.holder for l in ws.leases("annotate")), "tab A's lease to end")
    ui_b.open(va)
    assert ui_b.state.ref.video_id == va
    page_b.close()


def test_a_lease_the_server_could_not_end_expires(browser, app_factory, tmp_path):
    ws = clustered_workspace(tmp_path / "ws")
    clock = FakeClock()
    first = pending_references(ws)[0].video_id
    # a tab whose disconnect the server never saw holds the first reference
    it = ws.current_iteration()
    assert ws.acquire_leases("annotate", it, [first], "annotate-gone-1", "gone", 1, 5.0, at=clock()) == [first]
    app = app_factory(ws, clock=clock, lease_s=5.0)
    page, ui = _tab(browser, app)
    assert ui.state.ref.video_id != first
    ui.open(first)
    assert "open in another tab (gone)" in ui.message and ui.state.ref.video_id != first
    clock.advance(4.9)
    ui.open(first)
    assert ui.state.ref.video_id != first
    clock.advance(0.2)  # 5.1 s after it was taken: expired
    ui.open(first)
    assert ui.state.ref.video_id == first
    assert [(l.video_id, l.holder) for l in ws.leases("annotate", at=clock())] == [(first, ui.holder)]
    page.close()


def test_two_point_axis_from_clicks(browser, app_factory, tmp_path):
    ws = clustered_workspace(tmp_path / "ws")
    app = app_factory(ws)
    page, ui = _tab(browser, app)
    _press(page, ui, ["4"])  # front view: the camera looks along BACK at the box centre (the middle of the canvas)
    _press(page, ui, ["1", "p"])  # LEFT from two points
    time.sleep(1.0)  # the browser moves its camera to the front view

    def click_point(x, y, n):
        for dx in (0, 8, -8, 16, -16):  # a click between two sparse points picks nothing: try beside it
            page.mouse.click(x + dx, y)
            try:
                return _wait(lambda: len(ui.state.picked) == n or ui.state.last_pair is not None, "a pick", 3.0)
            except AssertionError:
                continue
        raise AssertionError(f"no point picked near ({x}, {y}): {ui.message}")

    click_point(700, 450, 1)
    click_point(770, 450, 2)
    pair = _wait(lambda: ui.state.last_pair, "the second picked point")
    d = pair[1] - pair[0]
    np.testing.assert_allclose(ui.state.R[:, 0], d / np.linalg.norm(d), atol=1e-9)
    _wait(lambda: _shows_state(page, ui) and _lit_axis(page) == "LEFT", "the read-outs after the two-point axis")
    page.close()


def test_review_confirms_or_corrects_and_keeps_both_records(browser, app_factory, tmp_path):
    from every9d.pipeline.simulation import simulate_annotations

    ws = clustered_workspace(tmp_path / "ws")
    simulate_annotations(ws)
    originals = {v: a for v, a in ws.annotations(1).items()}
    app = app_factory(ws, user="rev", review=True)
    page, ui = _tab(browser, app)
    first = ui.state.ref.video_id
    np.testing.assert_allclose(ui.state.R, originals[first].world_from_obj.R)  # opens the annotation under review
    # undoing a save is not offered in review mode: no button, and U says so
    assert page.get_by_role("button", name=re.compile("Undo last save")).count() == 0
    page.keyboard.press("u")
    _wait(lambda: ui.message.startswith("Not in review mode"), "the refusal of U")
    assert ui.state.ref.video_id == first and ws.annotation(first).annotated_at == originals[first].annotated_at
    page.keyboard.press("Enter")  # untouched: a confirmation
    _wait(lambda: ws.review(first, 1), "the confirmation")
    second = _wait(
        lambda: ui.state is not None and ui.state.ref.video_id != first and ui.state.ref.video_id, "the next"
    )
    _press(page, ui, ["j", "j", "j"])  # 3 degrees about TOP
    page.keyboard.press("Enter")
    rev = _wait(lambda: ws.review(second, 1), "the correction")
    c = ws.review(first, 1)
    assert c.verdict == "confirm" and c.who == "rev" and c.original.who == "simulation"
    np.testing.assert_allclose(c.world_from_obj.R, originals[first].world_from_obj.R)
    assert rev.verdict == "correct" and rev.original.who == "simulation"
    np.testing.assert_allclose(rev.original.world_from_obj.R, originals[second].world_from_obj.R)
    assert _angle(rev.world_from_obj.R, originals[second].world_from_obj.R @ _rot(2, 3)) < 1e-3
    now = ws.annotation(second)
    np.testing.assert_allclose(now.world_from_obj.R, rev.world_from_obj.R)
    assert now.who == "rev" and ws.unreviewed_annotations(1) == sorted(set(originals) - {first, second})
    page.close()


def test_review_says_before_the_start_what_a_correction_would_do_and_shows_the_progress(browser, app_factory, tmp_path):
    from every9d.pipeline.stages import decide

    ws = aligned_workspace(tmp_path / "ws")
    refs = ws.unreviewed_annotations(1)
    aligned = {r: ws.aligned_to_count(1, r) for r in refs}
    verified_ref = refs[0]
    member = next(v for v, a in ws.alignments(1).items() if a.reference == verified_ref)
    assert decide(ws, member, "accept", None, "ann", mode="single") is None
    app = app_factory(ws, user="rev", review=True)
    page, ui = _tab(browser, app)
    corrected = None
    for k in range(len(refs)):
        vid = ui.state.ref.video_id
        page.get_by_text(re.compile(rf"{k} of {len(refs)} in this tab's queue")).wait_for()
        if vid == verified_ref:
            page.get_by_text(re.compile("are verified already.*only a confirmation can be saved")).wait_for()
        elif aligned[vid]:
            page.get_by_text(re.compile(rf"a correction redoes the {aligned[vid]} alignments made from it")).wait_for()
            if corrected is None:  # a correction after align: saved, and its alignments are redone
                corrected = vid
                _press(page, ui, ["j"])
        page.keyboard.press("Enter")
        _wait(lambda vid=vid: ws.review(vid, 1), f"the review of {vid}")
        if k < len(refs) - 1:
            _wait(lambda vid=vid: ui.state is not None and ui.state.ref.video_id != vid, "the next reference")
    page.get_by_text(re.compile(r"Next: every9d align")).wait_for()
    assert corrected is not None and ws.review(corrected, 1).verdict == "correct"
    stale = [v for v in ws.assignments(1) if ws.reference_of(1, v) == corrected and v != corrected]
    assert stale and all(ws.stage_row("align", v, 1).status == "pending" for v in stale)
    page.close()


def _raw(port, request: bytes) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(request)
        return s.recv(4096)


def test_annotate_token_origin_and_websocket_refusals(browser, app_factory, tmp_path):
    ws = clustered_workspace(tmp_path / "ws")
    app = app_factory(ws, token="another-s3cret")
    port = app.port
    get = lambda path, headers="": _raw(
        port, f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n{headers}\r\n".encode()
    )  # noqa: E731
    assert get("/").startswith(b"HTTP/1.1 401")
    assert get("/?token=wrong-token-x").startswith(b"HTTP/1.1 403")
    ok = get("/?token=another-s3cret")
    assert (
        ok.startswith(b"HTTP/1.1 303") and b"Set-Cookie: every9d_token=another-s3cret; HttpOnly; SameSite=Strict" in ok
    )
    upgrade = (
        "Upgrade: websocket\r\nConnection: Upgrade\r\n"
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
    )
    assert get("/", upgrade).startswith(b"HTTP/1.1 401")  # no websocket without the token
    assert get("/", "Cookie: every9d_token=another-s3cret\r\nOrigin: http://evil.example\r\n" + upgrade).startswith(
        b"HTTP/1.1 403"
    )
    assert _raw(port, b"NONSENSE\r\n\r\n").startswith(b"HTTP/1.1 400")
    assert get("/", "Cookie: every9d_token=another-s3cret\r\n").startswith(b"HTTP/1.1 200")
    for path in ("/../workspace.sqlite", "/%2e%2e/%2e%2e/etc/passwd", "/videos/"):  # nothing outside viser's client
        assert get(path, "Cookie: every9d_token=another-s3cret\r\n").startswith(b"HTTP/1.1 404"), path
    # the printed URL works in a browser: the tool opens and its keys reach the server
    page, ui = _tab(browser, app)
    _press(page, ui, ["j"])
    page.close()
    page2 = browser.new_page()
    assert page2.goto(app.url.split("?")[0]).status == 401
    page2.close()


def test_undo_after_a_restart_takes_back_the_persons_last_save(browser, app_factory, tmp_path):
    ws = clustered_workspace(tmp_path / "ws")
    app = app_factory(ws, user="ann")
    page, ui = _tab(browser, app)
    first = ui.state.ref.video_id
    page.keyboard.press("Enter")
    _wait(lambda: ws.annotation(first) is not None and ui.state.ref.video_id != first, "the first save")
    second = ui.state.ref.video_id
    page.keyboard.press("Enter")
    _wait(lambda: ws.annotation(second) is not None, "the second save")
    page.close()
    app.stop()  # the tool goes away; a new one knows nothing of the tab's saves but what the workspace holds
    again = app_factory(ws, user="ann")
    page, ui = _tab(browser, again)
    page.keyboard.press("u")
    _wait(lambda: ui.state is not None and ui.state.ref.video_id == second, "the reopened last save")
    assert ws.annotation(second) is None and ws.annotation(first) is not None
    other = app_factory(ws, user="bob")  # bob saved nothing: his undo takes nothing of ann's
    bpage, bui = _tab(browser, other)
    bpage.keyboard.press("u")
    _wait(lambda: bui.message.startswith("Nothing to undo"), "bob's refusal")
    assert ws.annotation(first) is not None
    page.close()
    bpage.close()
