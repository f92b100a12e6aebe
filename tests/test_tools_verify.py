"""The verification tool in a real browser (headless Chromium) on a small synthetic workspace: keys
land in SQLite as decisions, undo takes them back, two pages never get the same item, a reload loses
nothing, a page's leases expire when it goes away; and the HTTP API refuses what it must."""

import json
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
from tools_browser import save_screenshot
from tools_fixtures import FakeClock, aligned_workspace

from every9d.pipeline.stages import verification_queue
from every9d.tools.verify_app import FILTER_REASONS, SKIP_REASON, VerifyConfig, VerifyServer


@pytest.fixture
def tool(tmp_path):
    """(workspace, start(config, clock=...) -> server); servers are stopped at the end."""
    ws = aligned_workspace(tmp_path / "ws")
    servers = []

    def start(clock=time.time, **kw):
        srv = VerifyServer(ws.path, VerifyConfig(port=0, **kw), clock=clock)
        servers.append(srv)
        return srv

    yield ws, start
    for s in servers:
        s.stop()
    ws.close()


def _open(browser, url, user=None):
    page = browser.new_page(viewport={"width": 1250, "height": 620})
    page.goto(url + (("&" if "?" in url else "?") + f"user={user}" if user else ""))
    page.evaluate("() => window.every9d.ready")
    return page


def _settle(page):
    page.evaluate("() => window.every9d.settled()")


def _mine(ws, who):
    return {v: d for v, d in ws.decisions(1).items() if d.who == who}


def test_keys_accept_skip_filter_undo_in_queue_order(browser, tool, tmp_path):
    ws, start = tool
    queue = [r.video_id for r in verification_queue(ws)]
    assert len(queue) == 9
    srv = start(user="ann")
    page = _open(browser, srv.url)
    assert page.evaluate("() => window.every9d.shown()") == [queue[0]]  # most confident first
    assert page.locator("#caption").get_attribute("data-video-id") == queue[0]
    assert "every axis" in page.locator("#caption").inner_text() or "TOP" in page.locator("#caption").inner_text()
    save_screenshot(page, tmp_path, "verify_tool.png", docs=True)
    page.keyboard.press("a")
    page.keyboard.press("s")
    page.keyboard.press("f")
    page.keyboard.press("2")
    _settle(page)
    got = _mine(ws, "ann")
    assert {v: (d.decision, d.reason) for v, d in got.items()} == {
        queue[0]: ("accept", None),
        queue[1]: ("skip", SKIP_REASON),
        queue[2]: ("filter", FILTER_REASONS[1]),
    }
    assert page.evaluate("() => window.every9d.shown()") == [queue[3]]
    assert "3 decided this session" in page.locator("#stats").inner_text()
    # undo takes back the last decision and shows that item again
    page.keyboard.press("u")
    _settle(page)
    assert set(_mine(ws, "ann")) == {queue[0], queue[1]}
    assert page.evaluate("() => window.every9d.shown()") == [queue[2]]
    page.keyboard.press("u")
    _settle(page)
    assert set(_mine(ws, "ann")) == {queue[0]}
    # F then Esc cancels; nothing is written
    page.keyboard.press("f")
    page.keyboard.press("Escape")
    page.keyboard.press("1")
    _settle(page)
    assert set(_mine(ws, "ann")) == {queue[0]}
    lat = page.evaluate("() => window.every9d.latencies")
    assert len(lat) == 3 and all(ms > 0 for ms in lat)
    page.close()


def test_two_pages_never_get_the_same_item(browser, tool):
    ws, start = tool
    srv = start()
    a = _open(browser, srv.url, "ann")
    b = _open(browser, srv.url, "bob")
    items_a, items_b = a.evaluate("() => window.every9d.items()"), b.evaluate("() => window.every9d.items()")
    assert len(items_a) == 5 and len(items_b) == 4 and not set(items_a) & set(items_b)
    # both decide as fast as they can until the queue is empty: every item is decided exactly once
    for _ in range(6):
        a.keyboard.press("a")
        b.keyboard.press("s")
        _settle(a)
        _settle(b)
        assert not set(a.evaluate("() => window.every9d.shown()")) & set(b.evaluate("() => window.every9d.shown()"))
    mine_a, mine_b = _mine(ws, "ann"), _mine(ws, "bob")
    assert not set(mine_a) & set(mine_b)
    assert set(mine_a) | set(mine_b) == {v for v in ws.assignments(1) if v not in ws.references(1)}
    assert verification_queue(ws) == []
    a.close()
    b.close()


def test_reload_in_the_middle_of_the_queue_loses_nothing(browser, tool):
    ws, start = tool
    queue = [r.video_id for r in verification_queue(ws)]
    srv = start(user="ann")
    page = _open(browser, srv.url)
    for k in "asa":
        page.keyboard.press(k)
    _settle(page)
    page.reload()
    page.evaluate("() => window.every9d.ready")
    assert set(_mine(ws, "ann")) == set(queue[:3])
    assert page.evaluate("() => window.every9d.shown()") == [queue[3]]  # the same tab keeps its place
    assert "3 decided this session" in page.locator("#stats").inner_text()
    page.keyboard.press("u")  # the undo stack survives the reload too
    _settle(page)
    assert set(_mine(ws, "ann")) == set(queue[:2])
    for _ in range(7):
        page.keyboard.press("a")
        _settle(page)
    assert set(_mine(ws, "ann")) == set(queue)
    # the queue is empty: the progress bar is full and the page says what to run next
    assert page.evaluate("() => document.getElementById('bar').value") == 1
    assert page.locator("#eta").inner_text() == "done"
    # (one of them was skipped: the next iteration re-clusters it)
    assert (
        f"every9d iterate {ws.path} --budget N (1 skipped video is re-clustered" in page.locator("#next").inner_text()
    )
    page.close()


def test_leases_expire_when_the_page_goes_away(browser, tool):
    ws, start = tool
    clock = FakeClock()
    srv = start(lease_s=1.5, clock=clock)
    a = _open(browser, srv.url, "ann")
    held = a.evaluate("() => window.every9d.items()")
    assert held
    a.close()  # its heartbeat stops

    def others():
        return {i["video_id"] for i in _post(srv, "items", {"session": "other-page-1", "want": 9})["items"]}

    assert not set(held) & others()
    clock.advance(1.4)  # 1.4 s after the page's last heartbeat: still its own
    assert not set(held) & others()
    clock.advance(0.2)  # 1.6 s: its leases have expired
    assert set(held) <= others()


def test_grid_pages_show_one_reference_at_a_time_and_accept_the_unmarked(browser, tool, tmp_path):
    ws, start = tool
    rows = verification_queue(ws)
    ref = rows[0].reference
    members = [r for r in rows if r.reference == ref]  # queue order: confident first, flagged after
    assert 1 < len(members) < len(rows)
    srv = start(user="gia", grid=6)
    page = _open(browser, srv.url)
    page.keyboard.press("g")
    _settle(page)
    tiles = page.locator(".tile[data-video-id]")
    assert [tiles.nth(k).get_attribute("data-video-id") for k in range(tiles.count())] == [r.video_id for r in members]
    first = page.locator(".tile").first  # the reference's tile leads the page: what every member should match
    assert first.get_attribute("data-reference") == ref and "REFERENCE" in first.inner_text()
    for k, r in enumerate(members):  # each tile says its confidence, and the cycle checks' flag
        label = tiles.nth(k).inner_text()
        assert f"{r.confidence:.2f}" in label and (("likely skip" in label) == bool(r.ok and r.flagged))
    page.keyboard.press("2")  # the second member: skip
    page.keyboard.press("3")
    page.keyboard.press("3")  # the third: skip, then filter (bad reconstruction)
    save_screenshot(page, tmp_path, "verify_grid.png", docs=True)
    page.keyboard.press("Enter")
    _settle(page)
    got = {v: (d.decision, d.reason) for v, d in _mine(ws, "gia").items()}
    expected = {members[0].video_id: ("accept", None), members[1].video_id: ("skip", SKIP_REASON)}
    expected[members[2].video_id] = ("filter", FILTER_REASONS[0])
    expected.update({r.video_id: ("accept", None) for r in members[3:]})
    assert got == expected
    assert all(d.mode == "grid" for d in _mine(ws, "gia").values())
    nxt = page.locator(".tile[data-video-id]")
    assert nxt.count() >= 1 and page.locator(".tile").first.get_attribute("data-reference") != ref
    page.keyboard.press("u")  # undo the whole page: its items come back
    _settle(page)
    assert _mine(ws, "gia") == {} and page.locator(".tile").first.get_attribute("data-reference") == ref
    page.close()


# ---- the HTTP API -------------------------------------------------------------------------------


def _request(srv, path, body=None, headers=None, method=None):
    data = None if body is None else (body if isinstance(body, bytes) else json.dumps(body).encode())
    req = urllib.request.Request(f"http://127.0.0.1:{srv.port}{path}", data=data, method=method, headers=headers or {})
    if data is not None:
        req.add_header("Content-Type", "application/json")
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, r.read(), dict(r.headers)
    except urllib.error.HTTPError as e:
        return e.code, e.read(), dict(e.headers)


def _post(srv, action, body, headers=None):
    status, raw, _ = _request(srv, f"/api/{action}", body, headers)
    assert status == 200, raw
    return json.loads(raw)


def _error(srv, path, body=None, headers=None, method=None):
    status, raw, _ = _request(srv, path, body, headers, method)
    msg = json.loads(raw)["error"]
    assert isinstance(msg, str) and msg and "\n" not in msg
    return status, msg


def _state(ws):
    d = ws.dump()
    return {k: v for k, v in d.items() if k != "leases"}


def test_malformed_and_out_of_turn_requests_get_an_error_and_write_nothing(tool):
    ws, start = tool
    srv = start()
    before = _state(ws)
    mine = _post(srv, "items", {"session": "page-aaaa-1", "want": 2})["items"]
    theirs = _post(srv, "items", {"session": "page-bbbb-2", "want": 2})["items"]
    victim = theirs[0]["video_id"]
    cases = [
        (
            "/api/decide",
            {"session": "page-aaaa-1", "decisions": [{"video_id": "no/such/video", "decision": "accept"}]},
            404,
            "unknown video",
        ),
        (
            "/api/decide",
            {"session": "page-aaaa-1", "decisions": [{"video_id": victim, "decision": "accept"}]},
            409,
            "another page",
        ),
        # all or nothing: a good decision next to a bad one is not written either
        (
            "/api/decide",
            {
                "session": "page-aaaa-1",
                "decisions": [
                    {"video_id": mine[0]["video_id"], "decision": "accept"},
                    {"video_id": victim, "decision": "skip"},
                ],
            },
            409,
            "another page",
        ),
        (
            "/api/decide",
            {"session": "page-aaaa-1", "decisions": [{"video_id": mine[0]["video_id"], "decision": "maybe"}]},
            400,
            "expected accept",
        ),
        (
            "/api/decide",
            {"session": "page-aaaa-1", "decisions": [{"video_id": mine[0]["video_id"], "decision": "filter"}]},
            400,
            "reason",
        ),
        ("/api/decide", {"session": "page-aaaa-1", "decisions": "accept"}, 400, "list"),
        ("/api/decide", {"session": "x", "decisions": []}, 400, "session"),
        ("/api/items", {"session": "page-aaaa-1", "want": 10**9}, 400, "want"),
        ("/api/items", {"session": "page-aaaa-1", "want": "3"}, 400, "want"),
        ("/api/undo", {"session": "page-aaaa-1"}, 409, "nothing to undo"),
        ("/api/explode", {"session": "page-aaaa-1"}, 404, "no such action"),
        ("/api/decide", b"{not json", 400, "not JSON"),
        ("/api/decide", b"[1, 2]", 400, "JSON object"),
        (f"/api/views?session=page-aaaa-1&video={victim}&iteration=1", None, 409, "not leased to this page"),
        ("/api/views?session=page-aaaa-1&video=..%2F..%2Fworkspace.sqlite&iteration=1", None, 404, "unknown video"),
        ("/api/views?session=page-aaaa-1&video=x&iteration=one", None, 400, "iteration"),
        (f"/api/views?session=page-aaaa-1&video={mine[0]['video_id']}&iteration=1&size=4096", None, 400, "size"),
        ("/api/items", {"session": "page-aaaa-1", "want": 2, "grid": "yes"}, 400, "grid"),
        ("/../../../etc/passwd", None, 404, "no such page"),
        ("/videos/../workspace.sqlite", None, 404, "no such page"),
    ]
    for path, body, status, words in cases:
        got_status, msg = _error(srv, path, body)
        assert (got_status, words in msg) == (status, True), (path, body, got_status, msg)
    assert _error(srv, "/api/items", method="PUT", body={"session": "page-aaaa-1"})[0] == 405
    assert _state(ws) == before
    # the page's own item is still decidable afterwards (nothing got stuck)
    _post(
        srv,
        "decide",
        {"session": "page-aaaa-1", "decisions": [{"video_id": mine[0]["video_id"], "decision": "accept"}]},
    )
    assert ws.decision(1, mine[0]["video_id"]).decision == "accept"
    # another page's views are not shown; this page's are a PNG
    status, png, headers = _request(srv, mine[1]["views"])
    assert status == 200 and png[:8] == b"\x89PNG\r\n\x1a\n" and headers["Content-Type"] == "image/png"


def test_token_origin_and_host_are_checked(browser, tool, tmp_path):
    ws, start = tool
    srv = start(token="s3cret-token")
    assert srv.url.endswith("?token=s3cret-token")
    assert _error(srv, "/")[0] == 401
    assert _error(srv, "/?token=wrong-token")[0] == 403
    assert _error(srv, "/api/items", {"session": "page-aaaa-1", "want": 1})[0] == 401
    assert _error(srv, "/api/views?session=page-aaaa-1&video=x&iteration=1")[0] == 401
    ok, _, headers = _request(srv, "/?token=s3cret-token")
    assert ok == 200 and "HttpOnly" in headers["Set-Cookie"] and "SameSite=Strict" in headers["Set-Cookie"]
    assert (
        _request(srv, "/api/items", {"session": "page-aaaa-1", "want": 1}, {"Authorization": "Bearer s3cret-token"})[0]
        == 200
    )
    assert (
        _request(srv, "/api/items", {"session": "page-aaaa-1", "want": 1}, {"Cookie": "every9d_token=s3cret-token"})[0]
        == 200
    )
    # another site's page may not drive the tool, even with the cookie; nor a rebound host name
    status, msg = _error(
        srv,
        "/api/items",
        {"session": "page-aaaa-1", "want": 1},
        {"Cookie": "every9d_token=s3cret-token", "Origin": "http://evil.example"},
    )
    assert status == 403 and "evil.example" in msg
    assert _error(srv, "/", headers={"Host": "evil.example", "Cookie": "every9d_token=s3cret-token"})[0] == 403
    # the browser with the printed URL works (the cookie carries the token to the API and the images)
    page = _open(browser, srv.url, "ann")
    page.keyboard.press("a")
    _settle(page)
    assert len(_mine(ws, "ann")) == 1
    # and without it gets the refusal
    page2 = browser.new_page()
    resp = page2.goto(srv.url.split("?")[0])
    assert resp.status == 401 and "needs its token" in page2.content()
    page.close()
    page2.close()


def test_members_flagged_by_the_cycle_checks_come_after_the_others_and_say_so(browser, tool):
    """The queue shows the unflagged confident alignments first; a flagged one follows, captioned as a
    likely skip (the cluster's cycle checks disagree with its alignment)."""
    ws, start = tool
    rows = [r for r in verification_queue(ws) if r.ok]
    ok = [r.video_id for r in sorted(rows, key=lambda r: (-r.confidence, r.video_id))]  # by confidence alone
    assert len(ok) >= 3
    # every ok alignment but the two least confident is flagged (as if its cycles did not close)
    with ws.transaction():
        ws.write_cycle_checks(1, [(v, 2, 2, True) for v in ok[:-2]] + [(v, 2, 0, False) for v in ok[-2:]])
    queue = verification_queue(ws)
    assert [r.video_id for r in queue if r.ok] == ok[-2:] + ok[:-2]  # unflagged first, each part by confidence
    srv = start(user="cy")
    page = _open(browser, srv.url)
    assert page.evaluate("() => window.every9d.shown()") == [ok[-2]]
    assert "likely skip" not in page.locator("#caption").inner_text()
    page.keyboard.press("a")
    page.keyboard.press("a")
    _settle(page)
    assert page.evaluate("() => window.every9d.shown()") == [ok[0]]
    assert "likely skip" in page.locator("#caption").inner_text()
    page.close()


def test_a_member_placed_by_its_cycles_says_through_which_member(browser, tool):
    """A member whose placement the cycle checks' vote chose (scores["cycle_vote"], as the align stage
    records it) is captioned with the member it was placed through; the others are not."""
    from every9d.pipeline.workspace.stored import AlignmentRecord

    ws, start = tool
    queue = [r for r in verification_queue(ws) if r.ok]
    first, second = queue[0].video_id, queue[1].video_id
    assert queue[1].via is None or "cycle_vote" in ws.alignment(1, second).scores
    a = ws.alignment(1, first)
    vote = {"via": second, "own_ref_from_src": a.ref_from_src.to_dict()}
    with ws.transaction():
        ws.write_alignment(
            AlignmentRecord(
                first, 1, a.reference, True, None, a.ref_from_src, {**a.scores, "cycle_vote": vote}, a.confidence
            )
        )
    srv = start(user="vv")
    page = _open(browser, srv.url)
    assert page.evaluate("() => window.every9d.shown()") == [first]
    assert f"placed through {second}" in page.locator("#caption").inner_text()
    page.keyboard.press("a")
    _settle(page)
    assert page.evaluate("() => window.every9d.shown()") == [second]
    # its own state: the fixture's alignment ran with the vote, which may have placed it too
    assert ("placed through" in page.locator("#caption").inner_text()) == (queue[1].via is not None)
    page.close()


def test_o_takes_the_second_opinion_and_undo_gives_the_shown_pose_back(browser, tool, tmp_path):
    """Every aligned item has a second opinion (its TOP reversed), shown under its views; O accepts the
    video with that pose (the two placements swap in the workspace), U swaps them back and deletes the
    decision. A second opinion goes only with an acceptance."""
    from every9d.geometry import geodesic_angle
    from every9d.pipeline.stages import SECOND_OPINION_REASON

    ws, start = tool
    rows = verification_queue(ws)
    queue = [r.video_id for r in rows]
    # every ok item has one: its TOP reversed, or, where its cluster's cycles placed it, its own alignment
    with_second = ws.second_opinion_videos(1)
    assert {r.video_id for r in rows if r.ok} == with_second & set(queue)
    voted = [r.video_id for r in rows if r.via]
    assert voted and all(ws.second_opinion(1, v).kind == "own alignment" for v in voted)
    assert all(ws.second_opinion(1, r.video_id).kind == "top reversed" for r in rows if r.ok and not r.via)
    first = queue[0]
    assert first in with_second
    shown, second = ws.pose(1, first), ws.second_opinion(1, first)
    assert second.kind == "top reversed"
    # the two placements differ by a half turn that reverses TOP (the object's z axis)
    resid = shown.world_from_obj.R.T @ second.world_from_obj.R
    assert np.degrees(geodesic_angle(resid, np.eye(3))) > 150 and resid[2, 2] < -0.8
    srv = start(user="ann")
    page = _open(browser, srv.url)
    # the item's views, its box on three of its frames, its reference's views (smaller), the second opinion's
    assert page.locator("#second-opinion").is_visible() and page.locator("#views img").count() == 4
    assert "its TOP reversed" in page.locator("#second-opinion").inner_text()
    assert page.locator("#frame-views").is_visible()
    assert (
        page.locator("#reference-views").is_visible()
        and rows[0].reference in page.locator("#reference-views").inner_text()
    )
    heights = page.evaluate("() => Array.from(document.querySelectorAll('#views img'), i => i.naturalHeight)")
    assert heights == [256, 256, 128, 256]
    assert "red LEFT" in page.locator("#legend").inner_text() and "blue TOP" in page.locator("#legend").inner_text()
    save_screenshot(page, tmp_path, "verify_second_opinion.png")
    page.keyboard.press("o")
    _settle(page)
    d = ws.decision(1, first)
    assert (d.decision, d.reason, d.who) == ("accept", SECOND_OPINION_REASON, "ann")
    np.testing.assert_allclose(ws.pose(1, first).world_from_obj.matrix, second.world_from_obj.matrix, atol=1e-9)
    np.testing.assert_allclose(
        ws.second_opinion(1, first).world_from_obj.matrix, shown.world_from_obj.matrix, atol=1e-9
    )
    assert page.evaluate("() => window.every9d.shown()") == [queue[1]]
    page.keyboard.press("u")
    _settle(page)
    assert ws.decision(1, first) is None
    np.testing.assert_allclose(ws.pose(1, first).world_from_obj.matrix, shown.world_from_obj.matrix, atol=1e-9)
    assert ws.second_opinion(1, first).kind == "top reversed"
    assert page.evaluate("() => window.every9d.shown()") == [first]
    page.close()
    sid = "second-opinion-test"
    _post(srv, "items", {"session": sid, "want": 1})
    err = _error(
        srv,
        "/api/decide",
        {"session": sid, "decisions": [{"video_id": first, "decision": "skip", "placement": "second"}]},
    )
    assert err[0] == 400 and "placement" in err[1]
    assert ws.decision(1, first) is None


def test_decisions_while_the_server_is_down_are_held_then_recorded_once_and_undo_survives_a_restart(browser, tmp_path):
    ws = aligned_workspace(tmp_path / "ws")
    queue = [r.video_id for r in verification_queue(ws)]
    srv = VerifyServer(ws.path, VerifyConfig(port=0, user="ann"))
    port = srv.port
    page = _open(browser, srv.url)
    page.keyboard.press("a")
    _settle(page)
    srv.stop()  # the server goes away (a crash, a restart)
    page.keyboard.press("s")  # decided while nobody answers: held on the page, said so, nothing more advances
    page.wait_for_function("() => window.every9d.offline()")
    banner = page.locator("#offline")
    assert banner.is_visible() and "1 decision held on this page, NOT recorded yet" in banner.inner_text()
    shown = page.evaluate("() => window.every9d.shown()")
    page.keyboard.press("a")
    page.keyboard.press("u")
    assert page.evaluate("() => window.every9d.shown()") == shown and page.evaluate("() => window.every9d.held()") == 1
    assert set(_mine(ws, "ann")) == {queue[0]}
    save_screenshot(page, tmp_path, "verify_offline.png")
    srv = VerifyServer(ws.path, VerifyConfig(port=port, user="ann"))  # a new process: no page state survives
    try:
        page.wait_for_function("() => !window.every9d.offline()", timeout=20000)
        _settle(page)
        assert not banner.is_visible() and "1 held decision recorded" in page.locator("#msg").inner_text()
        assert {v: d.decision for v, d in _mine(ws, "ann").items()} == {queue[0]: "accept", queue[1]: "skip"}
        ledger = [(e.video_id, e.outcome) for e in ws.effort_entries() if e.action == "decision"]
        assert ledger == [(queue[0], "accept"), (queue[1], "skip")]  # each once
        # undo is the person's and stored: after the restart, U takes back the held-then-sent skip, then the accept
        page.keyboard.press("u")
        _settle(page)
        assert set(_mine(ws, "ann")) == {queue[0]}
        other = _open(browser, srv.url, user="bob")
        other.keyboard.press("u")  # bob decided nothing: his undo does not touch ann's
        _settle(other)
        assert "nothing to undo for bob" in other.locator("#msg").inner_text() and set(_mine(ws, "ann")) == {queue[0]}
        page.keyboard.press("u")
        _settle(page)
        assert _mine(ws, "ann") == {} and [e.action for e in ws.effort_entries()][-2:] == ["undo", "undo"]
    finally:
        srv.stop()
        ws.close()


def test_a_resent_decision_is_answered_and_not_recorded_twice(tool):
    ws, start = tool
    srv = start(user="ann")
    [item] = _post(srv, "items", {"session": "page-aaaa-1", "want": 1})["items"]
    body = {
        "session": "page-aaaa-1",
        "request": "req-0001-xyz",
        "decisions": [{"video_id": item["video_id"], "decision": "accept"}],
    }
    first, again = _post(srv, "decide", body), _post(srv, "decide", body)
    assert (first["repeated"], again["repeated"]) == (False, True)
    assert [e.video_id for e in ws.effort_entries() if e.action == "decision"] == [item["video_id"]]
    assert _error(srv, "/api/decide", {**body, "request": "x"})[0] == 400
    # the seconds on screen are measured by the server and land with the decision
    d = ws.decision(1, item["video_id"])
    assert d.mode == "single" and d.seconds is not None and 0 <= d.seconds <= 120


def test_audit_items_come_first_labelled_and_their_verdicts_are_recorded_as_audit(browser, tool):
    from every9d.pipeline.stages import draw_audit

    ws, start = tool
    with ws.transaction():
        ws.db.execute("UPDATE alignments SET cycle_flagged = 0")  # the tiny world flags most: audit them all
    draw_audit(ws, 3, seed=1)
    sample = [v for v, _ in ws.audit_sample(1)]
    srv = start(user="ann")
    page = _open(browser, srv.url)
    assert page.evaluate("() => window.every9d.shown()") == [sample[0]]
    assert "audit item" in page.locator("#caption [data-flag=audit]").inner_text()
    bar = page.evaluate("() => [document.getElementById('bar').value, document.getElementById('bar').title]")
    assert bar[0] == 0 and "0 of 9 decided" in bar[1]
    for key in "asa":
        page.keyboard.press(key)
        _settle(page)
    assert [ws.decision(1, v).decision for v in sample] == ["accept", "skip", "accept"]
    assert {ws.decision(1, v).mode for v in sample} == {"audit"}
    assert "audit item" not in page.locator("#caption").inner_text()  # the sample is done: the queue goes on
    assert "min left at your pace" in page.locator("#eta").inner_text()


def test_the_second_opinion_says_which_placement_it_is(browser, tool):
    """Another channel set's placement (`alignment.pooled_choice`) is captioned as that, not as a TOP
    reversal: the verifier is told what the alternative is before pressing O."""
    from dataclasses import replace

    ws, start = tool
    first = verification_queue(ws)[0].video_id
    ws.write_second_opinion(replace(ws.second_opinion(1, first), kind="other channels", total=None))
    page = _open(browser, start(user="ann").url)
    text = page.locator("#second-opinion").inner_text()
    assert "other appearance channels" in text and "TOP reversed" not in text
    page.close()
