"""`every9d verify WS`: the verification tool, a small HTTP server (standard library) and one page.

The page shows the verification queue (audit items first, then the most confident alignment) one item
at a time: the front/top/right views of `every9d.tools.views` with an axis legend, the pose's box drawn
on three of the video's own frames by their cameras, its reference's views (is this the same canonical
frame?), the category and its rule. Keys: A accept, S skip, F filter (then 1 bad reconstruction,
2 several objects, 3 other), O accept the second opinion (shown under the item's views where the align
stage placed it another way too: its TOP reversed, its own alignment where its cluster's cycle vote placed
it, or by the other appearance channels), U undo the
person's last decision, G grid mode (one
reference's members a page, the reference's tile first, each tile with its confidence and the cycle
checks' flag: click or press a tile's key to mark it wrong, Enter accepts the rest). A progress bar
estimates the time left at the person's own pace; an empty queue says which command comes next.

Speed: the page holds leases on the current item and the next few, and the server renders their
views as soon as they are leased; the page decodes them ahead, so a key press shows the next item
from memory while its decision goes to the server (< 100 ms; `benchmarks/bench_tools.py`).

Human effort: each decision is recorded with its mode (single, grid, audit) and the seconds since the
page's previous decision (pauses capped at IDLE_CAP_S), and goes to the workspace's effort ledger.
Undo is the person's, read from the ledger: it works across reloads, tabs and restarts of the tool.

Several verifiers: every page (a browser tab; its id lives in the tab's sessionStorage and so
survives a reload) leases the items it shows, so no item is shown to two pages; a page's leases are
renewed by its heartbeat and expire `lease_s` after its browser goes away. Every decision (or grid
page) is one transaction, committed before the server answers. A malformed or out-of-turn request
(unknown video, an item leased to another page, an unknown decision) is answered 4xx with one line and
writes nothing.

When the server does not answer, the page stops: it says so, holds the decisions not confirmed, and
re-sends them (each request with its id: one that had reached the server is not recorded twice) once
the server answers again.
"""

from __future__ import annotations

import io
import json
import re
import sys
import threading
import time
import traceback
import uuid
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from typing import Literal
from urllib.parse import parse_qs, quote, urlsplit

from every9d.errors import InputError
from every9d.tools.server import (
    DEFAULT_HOST,
    DEFAULT_VERIFY_PORT,
    Access,
    WorkspaceThread,
    check_access,
    check_port,
    tool_url,
)

FILTER_REASONS = ("bad reconstruction", "several objects", "other")
Render = Literal["shown", "second", "frames"]  # what a render shows: the views of a pose, or its box on frames
SKIP_REASON = "pose wrong (verification tool)"
NO_POSE_REASON = "no propagated pose (verification tool)"
MAX_BODY = 1 << 20
_SESSION_RE = re.compile(r"^[A-Za-z0-9_-]{8,64}$")
IDLE_CAP_S = 120.0  # a pause longer than this is not counted as time spent on a decision


@dataclass
class VerifyConfig:
    """Options of the verification tool (the CLI's --host/--port/--token/--user)."""

    host: str = DEFAULT_HOST
    port: int = DEFAULT_VERIFY_PORT
    token: str | None = None
    user: str = "verifier"
    lease_s: float = 30.0  # a page's leases end this long after its last heartbeat
    prefetch: int = 4  # items leased and rendered ahead of the current one
    grid: int = 12  # items per grid page
    size: int = 256  # pixels of each view
    grid_size: int = 128  # pixels of each view in a grid tile
    render_workers: int = 2


class ToolError(Exception):
    """A request the tool refuses: HTTP `status` and one line saying why (nothing was written)."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


@dataclass
class _Session:
    """One page's counters (kept in the server: they survive a reload of the page; undo is the person's,
    read from the workspace's effort ledger)."""

    who: str
    decided: int = 0
    seconds: float = 0.0
    last_event: float = field(default_factory=time.monotonic)

    def elapsed(self) -> float:
        """Seconds since the page's last decision (or undo, or its first request), capped at IDLE_CAP_S: the
        time the person spent on what they decide now (the next item is on screen the moment one is decided)."""
        return min(time.monotonic() - self.last_event, IDLE_CAP_S)

    def record(self, n: int, seconds: float) -> None:
        self.seconds += seconds
        self.decided += n
        self.last_event = time.monotonic()

    def stats(self) -> dict:
        per = self.seconds / self.decided if self.decided else None
        return {"decided": self.decided, "seconds": round(self.seconds, 3), "seconds_per_decision": per}


def _placeholder_png(text: str, size: int) -> bytes:
    """A gray panel saying why there are no views (an alignment that failed has no pose to show)."""
    from PIL import Image, ImageDraw

    im = Image.new("RGB", (3 * size, size), (36, 36, 40))
    ImageDraw.Draw(im).multiline_text((12, size // 2 - 20), "no pose to show\n" + text[:120], fill=(230, 180, 80))
    buf = io.BytesIO()
    im.save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


class Renderer:
    """Renders the canonical views of items as PNG bytes on worker threads (each with its own
    workspace connection), ahead of time; keeps the latest `capacity` renders."""

    def __init__(self, ws_path: Path, size: int, workers: int, capacity: int = 256):
        self.ws_path, self.size, self.capacity = Path(ws_path), size, capacity
        self._local = threading.local()
        self._pool = ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="every9d-render")
        self._cache: OrderedDict[tuple[int, str, int, bool], Future] = OrderedDict()
        self._lock = threading.Lock()
        self._open: list = []

    def _ws(self):
        if not hasattr(self._local, "ws"):
            from every9d.pipeline.workspace import Workspace

            self._local.ws = Workspace.open(self.ws_path)
            with self._lock:
                self._open.append(self._local.ws)
        return self._local.ws

    def _render(
        self, iteration: int | None, video_id: str, ok: bool, why: str, size: int, what: Render = "shown"
    ) -> bytes:
        from PIL import Image

        from every9d.tools.views import frame_overlays, video_views

        if not ok:
            return _placeholder_png(why, size)
        if what == "frames":
            assert iteration is not None
            img = frame_overlays(self._ws(), video_id, iteration, size)
        else:  # iteration None: the video's latest pose
            img = video_views(self._ws(), video_id, iteration, size, second=what == "second")
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="PNG", compress_level=1)
        return buf.getvalue()

    def prefetch(
        self,
        iteration: int | None,
        video_id: str,
        ok: bool = True,
        why: str = "",
        size: int | None = None,
        what: Render = "shown",
    ) -> Future:
        """The views of the shown pose, of the second opinion (`what` "second": a taken second opinion
        swaps the two, and its undo swaps them back: a cached render is never of the other pose while
        its item is on a page), or ("frames") the shown pose's box on a few of the video's own frames.
        `iteration` None: the video's latest pose (a reference shown beside its members, annotated in this
        iteration or accepted in an earlier one)."""
        size = self.size if size is None else size
        key = (iteration, video_id, size, what)
        with self._lock:
            fut = self._cache.get(key)
            if fut is None:
                fut = self._pool.submit(self._render, iteration, video_id, ok, why, size, what)
                self._cache[key] = fut
            self._cache.move_to_end(key)
            while len(self._cache) > self.capacity:
                self._cache.popitem(last=False)
        return fut

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
        for ws in self._open:
            try:
                ws.close()
            except Exception:
                pass


def _second_kind(ws, iteration: int, video_id: str) -> str | None:
    """Which placement the second opinion is ("top reversed", "other channels", "own alignment": `SecondOpinion`)."""
    sec = ws.second_opinion(iteration, video_id)
    return None if sec is None else sec.kind


def _one_cluster(rows: list, leases: list, iteration: int, session: str) -> list:
    """A grid page shows one reference's members at a time: those of the reference this page already
    holds leases in (it keeps its page), else of the first queue item that no other page holds; in
    queue order (most confident first, flagged after, failed last)."""
    others = {x.video_id for x in leases if x.iteration == iteration and x.holder != session}
    mine = {x.video_id for x in leases if x.iteration == iteration and x.holder == session}
    held = [r.reference for r in rows if r.video_id in mine]
    free = [r.reference for r in rows if r.video_id not in others]
    if not held and not free:
        return []
    ref = held[0] if held else free[0]
    return [r for r in rows if r.reference == ref]


def _next_command(ws, iteration: int) -> str:
    """What to run once the queue is empty: the next iteration when videos were skipped, else the export."""
    counts = ws.decision_counts(iteration)
    where = str(ws.path)
    if counts.get("skip"):
        return (
            f"every9d iterate {where} --budget N  ({counts['skip']} skipped "
            f"{'video is' if counts['skip'] == 1 else 'videos are'} re-clustered; "
            f"`every9d effort {where}` says what this iteration cost)"
        )
    return f"every9d export {where} --out DIR  (every video is decided; `every9d effort {where}` says what it cost)"


class VerifyApp:
    """The verification tool's logic, independent of HTTP: every method takes a page's session id and
    user, runs its workspace work on the workspace thread, and raises ToolError for what it refuses.
    `clock` is the time (seconds) that every lease is taken, checked and renewed at (tests pass a fake one)."""

    def __init__(self, ws_path: str | Path, config: VerifyConfig, clock: Callable[[], float] = time.time):
        self.config = config
        self.clock = clock
        self.ws = WorkspaceThread(ws_path)
        self.renderer = Renderer(Path(ws_path), config.size, config.render_workers)
        self.access = Access(config.host, config.token)
        self._sessions: dict[str, _Session] = {}
        self._lock = threading.Lock()
        self.stopping = False  # set by `VerifyServer.stop`: requests still arriving are answered 503
        self.page = resources.files("every9d.tools").joinpath("verify_page.html").read_text(encoding="utf-8")

    # ---- sessions ------------------------------------------------------------------------
    def session(self, session: object, user: object) -> tuple[str, _Session]:
        if not isinstance(session, str) or not _SESSION_RE.match(session):
            raise ToolError(400, "session: expected the page's id (8 to 64 letters, digits, '-' or '_')")
        who = self.config.user if user in (None, "") else user
        if not isinstance(who, str) or len(who) > 64 or not who.isprintable():
            raise ToolError(400, "user: expected a name of at most 64 printable characters")
        with self._lock:
            s = self._sessions.get(session)
            if s is None:
                s = self._sessions[session] = _Session(who)
            s.who = who
        return session, s

    # ---- queue -----------------------------------------------------------------------------
    def items(self, session: str, s: _Session, want: object, grid: object = False) -> dict:
        if (
            not isinstance(want, int)
            or isinstance(want, bool)
            or not 1 <= want <= 4 * max(self.config.grid, 1 + self.config.prefetch)
        ):
            raise ToolError(
                400, f"want: expected a whole number of items 1..{4 * max(self.config.grid, 1 + self.config.prefetch)}"
            )
        if not isinstance(grid, bool):
            raise ToolError(400, "grid: expected true or false")
        lease_s = self.config.lease_s

        def work(ws):
            from every9d.pipeline.stages import verification_queue
            from every9d.tools.annotation_math import rule_summary

            it = ws.current_iteration()
            if it is None:
                return None, [], 0, 0, None
            rows = verification_queue(ws, it)
            remaining_all = len(rows)
            if grid and rows:
                rows = _one_cluster(rows, ws.leases("verify", at=self.clock()), it, session)
            with_second = ws.second_opinion_videos(it)
            ids = ws.acquire_leases(
                "verify", it, [r.video_id for r in rows], session, s.who, want, lease_s, at=self.clock()
            )
            by_id = {r.video_id: r for r in rows}
            out = []
            for vid in ids:
                r = by_id[vid]
                cat = ws.video(vid).category
                rule = rule_summary(cat)
                out.append(
                    {
                        "video_id": vid,
                        "iteration": it,
                        "category": cat,
                        "rule": rule.text,
                        "free": rule.free,
                        "definitions": list(rule.definitions),
                        "confidence": r.confidence,
                        "ok": r.ok,
                        "flagged": bool(r.flagged),
                        "via": r.via,
                        "reason": r.reason,
                        "reference": r.reference,
                        "second_opinion": r.ok and vid in with_second,
                        "second_kind": _second_kind(ws, it, vid) if r.ok and vid in with_second else None,
                        "audit": r.audit,
                    }
                )
            statuses = ws.stage_statuses("align", it)
            total = sum(st in ("done", "failed") for st, _ in statuses.values())
            nxt = None if remaining_all else _next_command(ws, it)
            return it, out, remaining_all, total, nxt

        it, out, remaining, total, nxt = self.ws.call(work)
        size = self.config.grid_size if grid else self.config.size  # grid tiles: smaller renders
        for item in out:
            self.renderer.prefetch(it, item["video_id"], item["ok"], item["reason"] or "", size)
            item["views"] = (
                f"/api/views?session={session}&video={quote(item['video_id'], safe='')}&iteration={it}&size={size}"
            )
            item["second_views"] = None
            if item["second_opinion"] and not grid:
                self.renderer.prefetch(it, item["video_id"], True, "", size, "second")
                item["second_views"] = item["views"] + "&placement=second"
            item["frame_views"] = None
            if item["ok"] and not grid:  # the box on the video's own frames, as its cameras see it
                self.renderer.prefetch(it, item["video_id"], True, "", size, "frames")
                item["frame_views"] = item["views"] + "&placement=frames"
            item["reference_views"] = None
            if item["reference"] and item["reference"] != item["video_id"]:
                small = self.config.grid_size  # beside the item: the same views, smaller
                self.renderer.prefetch(None, item["reference"], True, "", small)
                item["reference_views"] = (
                    f"/api/views?session={session}&video={quote(item['video_id'], safe='')}&iteration={it}"
                    f"&size={small}&placement=reference"
                )
        return {
            "iteration": it,
            "items": out,
            "remaining": remaining,
            "total": total,
            "next": nxt,
            "stats": s.stats(),
            "user": s.who,
        }

    def views(
        self, session: str, video_id: object, iteration: object, size: object = None, placement: object = None
    ) -> bytes:
        if not isinstance(video_id, str) or not video_id:
            raise ToolError(400, "video: expected a video id")
        if placement not in (None, "shown", "second", "reference", "frames"):
            raise ToolError(400, f"placement: expected shown, second, reference or frames, got {placement!r}")
        second = placement == "second"
        what: Render = "second" if second else ("frames" if placement == "frames" else "shown")
        sizes = (self.config.size, self.config.grid_size)
        px = self.config.size if size is None else (int(size) if isinstance(size, str) and size.isdigit() else -1)
        if px not in sizes:
            raise ToolError(400, f"size: expected one of {', '.join(map(str, sizes))}")
        try:
            it = int(iteration)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise ToolError(400, f"iteration: expected a number, got {iteration!r}") from None

        def work(ws):
            if not ws.has_video(video_id):
                raise ToolError(404, f"unknown video {video_id!r}")
            lease = ws.lease_of("verify", it, video_id, at=self.clock())
            if lease is None or lease.holder != session:
                raise ToolError(409, f"'{video_id}' is not leased to this page (ask for items first)")
            if second and ws.second_opinion(it, video_id) is None:
                raise ToolError(404, f"'{video_id}' has no second opinion")
            if placement == "reference":  # the reference the item was aligned to, in its own pose
                a = ws.alignment(it, video_id)
                if a is None or a.reference == video_id:
                    raise ToolError(404, f"'{video_id}' has no reference to show")
                return True, "", a.reference
            if ws.pose(it, video_id) is not None:
                return True, "", video_id
            a, row = ws.alignment(it, video_id), ws.stage_row("align", video_id, it)
            return False, (a.reason if a else None) or (row.error if row else None) or "no alignment", video_id

        ok, why, shown = self.ws.call(work)
        try:
            if shown != video_id:
                return self.renderer.prefetch(None, shown, True, "", px).result()
            if what == "frames" and not ok:
                raise ToolError(404, f"'{video_id}' has no pose to draw on its frames")
            return self.renderer.prefetch(it, video_id, ok, why, px, what).result()
        except InputError as exc:
            raise ToolError(409, f"cannot render '{video_id}': {exc}") from exc

    # ---- decisions -------------------------------------------------------------------------
    def _entries(self, decisions: object) -> list[tuple[str, str, str | None, bool]]:
        if not isinstance(decisions, list) or not decisions or len(decisions) > 4 * self.config.grid:
            raise ToolError(400, f"decisions: expected a list of 1..{4 * self.config.grid} decisions")
        out, seen = [], set()
        for d in decisions:
            if not isinstance(d, dict):
                raise ToolError(400, "decisions: each must be an object {video_id, decision, reason?, placement?}")
            vid, decision, reason = d.get("video_id"), d.get("decision"), d.get("reason")
            placement = d.get("placement", "shown")
            if not isinstance(vid, str) or not vid:
                raise ToolError(400, "video_id: expected a video id")
            if vid in seen:
                raise ToolError(400, f"'{vid}' appears twice")
            seen.add(vid)
            if decision not in ("accept", "skip", "filter"):
                raise ToolError(400, f"decision for '{vid}': expected accept, skip or filter, got {decision!r}")
            if decision == "filter" and reason not in FILTER_REASONS:
                raise ToolError(400, f"filter '{vid}': the reason must be one of {', '.join(FILTER_REASONS)}")
            if decision == "skip" and reason not in (None, SKIP_REASON, NO_POSE_REASON):
                raise ToolError(400, f"skip '{vid}': unexpected reason {reason!r}")
            if decision == "accept" and reason is not None:
                raise ToolError(400, f"accept '{vid}': an acceptance has no reason")
            if placement not in ("shown", "second") or (placement == "second" and decision != "accept"):
                raise ToolError(400, f"placement of '{vid}': expected shown, or second with accept, got {placement!r}")
            out.append(
                (vid, decision, reason if decision != "skip" else (reason or SKIP_REASON), placement == "second")
            )
        return out

    def decide(
        self, session: str, s: _Session, decisions: object, grid: object = False, request: object = None
    ) -> dict:
        """Record one decision or a grid page's decisions in one transaction (all or nothing), each with
        its share of the time since the page's last decision (the effort ledger); an audit item's
        decision is recorded as an audit verdict. `request` is the page's id of this request: a re-send
        of one already recorded (its answer was lost with the connection) is answered, not written again."""
        entries = self._entries(decisions)
        if not isinstance(grid, bool):
            raise ToolError(400, "grid: expected true or false")
        if request is not None and (not isinstance(request, str) or not _SESSION_RE.match(request)):
            raise ToolError(400, "request: expected the page's id of the request (8 to 64 letters, digits, '-' or '_')")
        batch = f"{session}/{request or uuid.uuid4().hex}"
        who = s.who
        with self._lock:
            seconds = s.elapsed()
        each = seconds / len(entries)
        page_mode = "grid" if grid else "single"

        def work(ws):
            from every9d.pipeline.stages import decide, take_second_opinion

            it, now = ws.current_iteration(), self.clock()
            if ws.batch_recorded(batch):
                return it, True
            audit = ws.audit_items(it) if it is not None else set()
            with ws.transaction():
                for vid, decision, reason, second in entries:
                    if not ws.has_video(vid):
                        raise ToolError(404, f"unknown video {vid!r}; nothing was decided")
                    lease = ws.lease_of("verify", it, vid, at=now)
                    if lease is not None and lease.holder != session:
                        raise ToolError(409, f"'{vid}' is shown to another page ({lease.who}); nothing was decided")
                    if it is not None and ws.decision(it, vid) is not None:
                        raise ToolError(
                            409, f"'{vid}' is already decided ({ws.decision(it, vid).decision}); nothing was decided"
                        )
                    mode = "audit" if vid in audit else page_mode
                    problem = (
                        take_second_opinion(ws, vid, who, mode=mode, seconds=each, batch=batch)
                        if second
                        else decide(ws, vid, decision, reason, who, mode=mode, seconds=each, batch=batch)
                    )
                    if problem:
                        raise ToolError(409, f"{problem}; nothing was decided")
                    ws.release_leases(session, "verify", vid)
            return it, False

        _, repeated = self.ws.call(work)
        with self._lock:
            if not repeated:
                s.record(len(entries), seconds)
        return {"decided": [e[0] for e in entries], "repeated": repeated, "stats": s.stats()}

    def undo(self, session: str, s: _Session) -> dict:
        """Take back the person's last decision (or grid page) in this tool, whichever page made it and
        whether or not the tool was restarted since (it is read from the effort ledger), and lease its
        items back to this page."""
        who, lease_s = s.who, self.config.lease_s

        def work(ws):
            from every9d.pipeline.stages import undo_decision, undoable_decisions

            it, now = ws.current_iteration(), self.clock()
            batch = [] if it is None else undoable_decisions(ws, it, who)
            if not batch:
                raise ToolError(409, f"nothing to undo for {who} in this iteration")
            mode = "grid" if len(batch) > 1 else "single"
            with ws.transaction():
                for vid, _ in batch:
                    lease = ws.take_lease("verify", it, vid, session, who, lease_s, at=now)
                    if lease is not None and lease.holder != session:
                        raise ToolError(409, f"'{vid}' is shown to another page; nothing was undone")
                    undo_decision(ws, it, vid, who, mode)  # a taken second opinion gives the shown pose back
            return [vid for vid, _ in batch]

        undone = self.ws.call(work)
        with self._lock:
            s.decided = max(0, s.decided - len(undone))
            s.last_event = time.monotonic()
        return {"undone": undone, "stats": s.stats()}

    def heartbeat(self, session: str) -> dict:
        n = self.ws.call(lambda ws: ws.renew_leases(session, self.config.lease_s, at=self.clock()))
        return {"leases": n}

    def close(self) -> None:
        self.renderer.close()
        self.ws.close()

    # ---- the page --------------------------------------------------------------------------
    def page_html(self) -> bytes:
        cfg = {
            "user": self.config.user,
            "prefetch": self.config.prefetch,
            "grid": self.config.grid,
            "heartbeat_ms": int(1000 * self.config.lease_s / 3),
            "filter_reasons": list(FILTER_REASONS),
            "skip_reason": SKIP_REASON,
            "no_pose_reason": NO_POSE_REASON,
            "workspace": self.ws.path.name,
        }
        return self.page.replace("/*CONFIG*/{}", json.dumps(cfg).replace("</", "<\\/")).encode()


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server_version = "every9d-verify"
    sys_version = ""

    def log_message(self, format, *args):  # noqa: A002 - quiet: the tool prints its URL, not every request
        pass

    def _send(self, status: int, body: bytes, content_type: str, extra: dict | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store" if content_type != "image/png" else "private, max-age=3600")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj: dict) -> None:
        self._send(status, json.dumps(obj).encode(), "application/json")

    def _body(self) -> dict:
        try:
            n = int(self.headers.get("Content-Length", ""))
        except ValueError:
            raise ToolError(411, "a request body needs a Content-Length") from None
        if not 0 < n <= MAX_BODY:
            raise ToolError(413 if n > MAX_BODY else 400, f"request body: expected 1..{MAX_BODY} bytes of JSON")
        try:
            body = json.loads(self.rfile.read(n))
        except (ValueError, UnicodeDecodeError) as exc:
            raise ToolError(400, f"request body: not JSON ({exc})") from None
        if not isinstance(body, dict):
            raise ToolError(400, "request body: expected a JSON object")
        return body

    def _handle(self) -> None:
        app: VerifyApp = self.server.app  # type: ignore[attr-defined]
        if app.stopping:  # a kept-alive connection outlives `stop()`: it must not look like a live tool
            self.close_connection = True
            self._json(503, {"error": "the verification tool is stopping"})
            return
        verdict = app.access.check(self.path, dict(self.headers.items()))
        if verdict.status is not None:
            self._json(verdict.status, {"error": verdict.message})
            return
        url = urlsplit(self.path)
        q = {k: v[0] for k, v in parse_qs(url.query).items()}
        try:
            if self.command in ("GET", "HEAD") and url.path in ("/", "/index.html"):
                extra = {"Set-Cookie": app.access.cookie_header()} if verdict.set_cookie else None
                self._send(200, app.page_html(), "text/html; charset=utf-8", extra)
            elif self.command == "GET" and url.path == "/favicon.ico":
                self._send(204, b"", "image/x-icon")
            elif self.command == "GET" and url.path == "/api/views":
                session, _ = app.session(q.get("session"), None)
                self._send(
                    200,
                    app.views(session, q.get("video"), q.get("iteration"), q.get("size"), q.get("placement")),
                    "image/png",
                )
            elif self.command == "POST" and url.path.startswith("/api/"):
                body = self._body()
                session, s = app.session(body.get("session"), body.get("user"))
                action = url.path[len("/api/") :]
                if action == "items":
                    self._json(200, app.items(session, s, body.get("want"), body.get("grid", False)))
                elif action == "decide":
                    self._json(
                        200, app.decide(session, s, body.get("decisions"), body.get("grid", False), body.get("request"))
                    )
                elif action == "undo":
                    self._json(200, app.undo(session, s))
                elif action == "heartbeat":
                    self._json(200, app.heartbeat(session))
                else:
                    raise ToolError(404, f"no such action {action!r}")
            elif url.path.startswith("/api/") or url.path in ("/", "/index.html"):
                raise ToolError(405, f"{self.command} is not allowed on {url.path}")
            else:
                raise ToolError(404, f"no such page {url.path!r} (this tool serves only its page and its API)")
        except (ConnectionError, TimeoutError):  # the page went away mid-answer
            return
        except ToolError as exc:
            self._json(exc.status, {"error": str(exc)})
        except InputError as exc:
            self._json(409, {"error": str(exc)})
        except Exception as exc:  # a bug: say so in one line, keep serving
            traceback.print_exc(file=sys.stderr)
            self._json(500, {"error": f"internal error ({type(exc).__name__}: {exc})"})

    do_GET = do_POST = do_HEAD = do_PUT = do_DELETE = do_PATCH = _handle


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def handle_error(self, request, client_address):  # a client that went away mid-answer is not news
        exc = sys.exc_info()[1]
        if not isinstance(exc, (ConnectionError, TimeoutError)):
            super().handle_error(request, client_address)


class VerifyServer:
    """The running tool: `url`, `port`, `stop()`. Use `start_verify` to make one."""

    def __init__(self, ws_path: str | Path, config: VerifyConfig, clock: Callable[[], float] = time.time):
        self.app = VerifyApp(ws_path, config, clock)
        try:
            self.httpd = _Server((config.host.strip("[]"), config.port), _Handler)
        except OSError as exc:
            self.app.close()
            raise InputError(
                f"--port {config.port}: cannot listen on {config.host}:{config.port} ({exc.strerror or exc})"
            ) from exc
        self.httpd.app = self.app  # type: ignore[attr-defined]
        self.port = self.httpd.server_address[1]
        self.url = tool_url(config.host, self.port, config.token)
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="every9d-verify", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self.app.stopping = True
        self.httpd.shutdown()
        self.httpd.server_close()
        self._thread.join(timeout=5)
        self.app.close()


def start_verify(
    ws_path: str | Path, config: VerifyConfig | None = None, clock: Callable[[], float] = time.time
) -> VerifyServer:
    """Start the verification tool on a workspace (checks host/token/port first); returns at once.
    `clock`: the lease time (see `VerifyApp`)."""
    config = config or VerifyConfig()
    check_access(config.host, config.token)
    if config.port != 0:  # 0: any free port (tests)
        check_port(config.host, config.port)
    return VerifyServer(ws_path, config, clock)
