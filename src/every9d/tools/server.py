"""What the two browser tools share: where they listen, who may talk to them, and one thread that owns
the workspace.

- **Where.** Loopback (127.0.0.1) by default; any other host needs a token. A port in use is an error
  that says so (`check_listen`), never a silent move to another port. A wildcard host (0.0.0.0, ::)
  prints the machine's host name and addresses, which other people can open (`shareable_urls`).
- **Who.** With a token, every request must carry it: `?token=...` in the URL (the first page load; the
  answer sets an HttpOnly, SameSite=Strict cookie that the page's later requests and its websocket
  carry), the cookie, or `Authorization: Bearer ...`. Missing: 401; wrong: 403. Independent of the
  token, a request whose `Origin` is another site is refused (403: no other page may drive a tool), and
  on loopback only loopback `Host` names are accepted (no DNS rebinding).
- **What.** Nothing is served from the file system by path: the verification tool answers from memory,
  the annotation tool forwards to viser, which serves only its own client build.
- **The workspace.** SQLite connections belong to the thread that opened them, and a tool answers from
  many threads: `WorkspaceThread` opens the workspace on one thread and runs every call there (SQLite
  serialises writers anyway), so a request is one short transaction on that thread.

`TokenProxy` puts the token (and the Origin/Host checks) in front of a server that has none (viser):
it listens on the public address and forwards each connection whose first request passes to the
inner server on loopback.
"""

from __future__ import annotations

import errno
import hmac
import ipaddress
import socket
import threading
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from http.cookies import SimpleCookie
from pathlib import Path
from typing import TypeVar
from urllib.parse import parse_qs, urlsplit

from every9d.errors import InputError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_ANNOTATE_PORT = 8470
DEFAULT_VERIFY_PORT = 8471
COOKIE = "every9d_token"
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1", "[::1]")

T = TypeVar("T")


def is_loopback(host: str) -> bool:
    h = host.strip("[]")
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def check_listen(host: str, port: int, token: str | None) -> None:
    """Refuse to listen where the tool would be open to others without a token, or on a port in use."""
    check_access(host, token)
    check_port(host, port)


def check_access(host: str, token: str | None) -> None:
    """Any host but loopback needs a token; a token must be usable in a URL and a cookie."""
    if not is_loopback(host) and not token:
        raise InputError(
            f"--host {host} is reachable from other machines: give --token with 8 or more characters, e.g. "
            "--token $(python -c 'import secrets; print(secrets.token_urlsafe(16))') (every request must carry it)"
        )
    if token is not None and (len(token) < 8 or not token.isprintable() or any(c in token for c in " ;,\"'&?#%")):
        raise InputError("--token: expected at least 8 printable characters without spaces, quotes or ; , & ? # %")


def check_port(host: str, port: int) -> None:
    if not 1 <= int(port) <= 65535:
        raise InputError(f"--port {port}: expected 1..65535")
    if not port_is_free(host, port):
        raise InputError(
            f"--port {port}: port {port} on {host} is in use (another every9d tool or program?); "
            "stop it or choose another --port"
        )


def port_is_free(host: str, port: int) -> bool:
    """Whether a server could listen on (host, port) now (probed the way servers bind: SO_REUSEADDR)."""
    family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host.strip("[]"), int(port)))
        except OSError as exc:
            if exc.errno in (errno.EADDRINUSE, errno.EACCES):
                return False
            raise InputError(f"--host {host}: cannot listen there ({exc.strerror or exc})") from exc
    return True


WILDCARD_HOSTS = ("", "0.0.0.0", "::")


def _url(host: str, port: int, token: str | None, path: str) -> str:
    shown = f"[{host.strip('[]')}]" if ":" in host.strip("[]") else host
    return f"http://{shown}:{port}{path}" + (f"?token={token}" if token else "")


def _usable(address: str) -> bool:
    """Whether another machine could reach this address (not loopback or unspecified; an IPv6 link-local
    address needs a zone that browsers do not take in a URL)."""
    try:
        ip = ipaddress.ip_address(address.split("%", 1)[0])
    except ValueError:
        return False
    return not (ip.is_loopback or ip.is_unspecified or (ip.version == 6 and ip.is_link_local))


def local_addresses(ipv6: bool) -> list[str]:
    """This machine's non-loopback addresses: IPv4 (and IPv6 with `ipv6`), IPv4 first, sorted. On Linux
    every interface's (its IPv4 address by ioctl, its IPv6 ones from /proc); elsewhere, and in addition,
    the source address of the default route (connecting a UDP socket sends nothing)."""
    import sys

    found: set[str] = set()
    if sys.platform.startswith("linux"):
        import fcntl
        import struct

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _, name in socket.if_nameindex():
                try:
                    res = fcntl.ioctl(s.fileno(), 0x8915, struct.pack("256s", name.encode()[:15]))  # SIOCGIFADDR
                except OSError:  # an interface without an IPv4 address
                    continue
                found.add(socket.inet_ntoa(res[20:24]))
        if ipv6:
            try:
                with open("/proc/net/if_inet6") as f:
                    for line in f:
                        found.add(str(ipaddress.IPv6Address(bytes.fromhex(line.split()[0]))))
            except (OSError, ValueError, IndexError):
                pass
    probes = [(socket.AF_INET, "192.0.2.1")] + ([(socket.AF_INET6, "2001:db8::1")] if ipv6 else [])
    for family, probe in probes:  # documentation addresses: never reached, only routed
        try:
            with socket.socket(family, socket.SOCK_DGRAM) as s:
                s.connect((probe, 9))
                found.add(s.getsockname()[0])
        except OSError:  # no route
            pass
    ips = [ipaddress.ip_address(a) for a in found if _usable(a)]
    return [str(ip) for ip in sorted(ips, key=lambda ip: (ip.version, ip))]


def shareable_urls(host: str, port: int, token: str | None, path: str = "/") -> list[str]:
    """The URLs to print for a tool listening on (host, port): for a wildcard host (0.0.0.0, ::) the
    machine's host name and each of its non-loopback addresses (what other people can open), for any
    other host that host. IPv6 addresses are bracketed; the token is in each URL."""
    h = host.strip("[]")
    if h not in WILDCARD_HOSTS:
        return [_url(host, port, token, path)]
    names = [socket.gethostname(), *local_addresses(ipv6=h == "::")]  # "::" also takes IPv4 (dual stack)
    return [_url(n, port, token, path) for n in dict.fromkeys(n for n in names if n)]


def tool_url(host: str, port: int, token: str | None, path: str = "/") -> str:
    """The tool's URL: the first of `shareable_urls` (a wildcard host's is the host name, not 0.0.0.0)."""
    return shareable_urls(host, port, token, path)[0]


@dataclass(frozen=True)
class Verdict:
    """The access check's answer: `status` None (allowed) or the HTTP status to refuse with, a message,
    and whether the answer should set the token cookie (the token came in the URL)."""

    status: int | None
    message: str = ""
    set_cookie: bool = False


@dataclass(frozen=True)
class Access:
    """Who may talk to a tool listening on `host` (see the module docstring)."""

    host: str
    token: str | None = None

    def check(self, path: str, headers: Mapping[str, str]) -> Verdict:
        """Check one request (its path with the query string, and its headers, names in any case)."""
        h = {k.lower(): v for k, v in headers.items()}
        host_header = h.get("host", "")
        if is_loopback(self.host) and host_header:
            name = host_header.rsplit(":", 1)[0] if not host_header.endswith("]") else host_header
            if name.lower() not in LOOPBACK_NAMES:
                return Verdict(403, f"refused: host {host_header!r} is not this machine's loopback address")
        origin = h.get("origin")
        if origin and origin != "null" and urlsplit(origin).netloc.lower() != host_header.lower():
            return Verdict(403, f"refused: a page from {origin} may not use this tool")
        if not self.token:
            return Verdict(None)
        given_query = parse_qs(urlsplit(path).query).get("token", [None])[0]
        cookie = SimpleCookie()
        try:
            cookie.load(h.get("cookie", ""))
        except Exception:  # a malformed Cookie header is no token
            cookie = SimpleCookie()
        given_cookie = cookie[COOKIE].value if COOKIE in cookie else None
        auth = h.get("authorization", "")
        given_bearer = auth[7:].strip() if auth.lower().startswith("bearer ") else None
        given = [g for g in (given_query, given_cookie, given_bearer) if g]
        if not given:
            return Verdict(401, "refused: this tool needs its token (open the URL it printed, with ?token=...)")
        if not any(hmac.compare_digest(g.encode(), self.token.encode()) for g in given):
            return Verdict(403, "refused: wrong token")
        return Verdict(
            None, set_cookie=given_cookie is None or not hmac.compare_digest(given_cookie.encode(), self.token.encode())
        )

    def cookie_header(self) -> str:
        return f"{COOKIE}={self.token}; HttpOnly; SameSite=Strict; Path=/"


def http_response(
    status: int, body: bytes, content_type: str = "application/json", extra: Mapping[str, str] | None = None
) -> bytes:
    """A complete HTTP/1.1 response that closes the connection (for the proxy's refusals)."""
    from http import HTTPStatus

    lines = [
        f"HTTP/1.1 {status} {HTTPStatus(status).phrase}",
        f"Content-Type: {content_type}",
        f"Content-Length: {len(body)}",
        "Connection: close",
        "Cache-Control: no-store",
    ]
    lines += [f"{k}: {v}" for k, v in (extra or {}).items()]
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + body


class WorkspaceThread:
    """A workspace opened on, and used only from, one thread: `call(fn, *args)` runs `fn(ws, *args)`
    there and returns its result (or raises its exception) in the caller's thread."""

    def __init__(self, path: str | Path):
        from every9d.pipeline.workspace import Workspace

        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="every9d-workspace")
        self._ws = self._pool.submit(Workspace.open, path).result()
        self.path = Path(path)

    def call(self, fn: Callable[..., T], *args, **kwargs) -> T:
        return self._pool.submit(fn, self._ws, *args, **kwargs).result()

    def close(self) -> None:
        try:
            self._pool.submit(self._ws.close).result()
        finally:
            self._pool.shutdown(wait=True)


def _recv_head(conn: socket.socket, limit: int = 65536) -> bytes:
    """Bytes up to and including the end of the first request's head (b"" if the peer closed first)."""
    buf = b""
    while b"\r\n\r\n" not in buf:
        if len(buf) > limit:
            raise ValueError("request head too large")
        chunk = conn.recv(8192)
        if not chunk:
            return b""
        buf += chunk
    return buf


def _parse_head(head: bytes) -> tuple[str, str, dict[str, str]]:
    text = head.split(b"\r\n\r\n", 1)[0].decode("latin-1")
    lines = text.split("\r\n")
    parts = lines[0].split(" ")
    if len(parts) != 3 or not parts[2].startswith("HTTP/"):
        raise ValueError(f"malformed request line {lines[0][:80]!r}")
    headers: dict[str, str] = {}
    for line in lines[1:]:
        if ":" in line:
            k, v = line.split(":", 1)
            headers[k.strip()] = v.strip()
    return parts[0], parts[1], headers


class TokenProxy:
    """Listen on (host, port) and forward every connection whose first request passes `access` to
    (127.0.0.1, inner_port) byte for byte (HTTP and websockets alike). A page load that brought the token
    in its URL is answered with a redirect that sets the cookie, so that the page's own requests (and its
    websocket) carry it. A refused request gets one JSON line and the connection is closed."""

    def __init__(self, host: str, port: int, inner_port: int, access: Access):
        self.access = access
        self.inner_port = inner_port
        family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._sock.bind((host.strip("[]"), port))
        except OSError as exc:
            self._sock.close()
            raise InputError(f"--port {port}: cannot listen on {host}:{port} ({exc.strerror or exc})") from exc
        self._sock.listen(64)
        self.port = self._sock.getsockname()[1]
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._accept_loop, name="every9d-proxy", daemon=True)
        self._thread.start()

    def _accept_loop(self) -> None:
        while not self._closed.is_set():
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        import json

        upstream = None
        try:
            conn.settimeout(30)
            try:
                head = _recv_head(conn)
                if not head:
                    return
                method, path, headers = _parse_head(head)
            except (ValueError, OSError) as exc:
                conn.sendall(http_response(400, json.dumps({"error": f"bad request: {exc}"}).encode()))
                return
            verdict = self.access.check(path, headers)
            if verdict.status is not None:
                conn.sendall(http_response(verdict.status, json.dumps({"error": verdict.message}).encode()))
                return
            is_ws = headers.get("Upgrade", headers.get("upgrade", "")).lower() == "websocket"
            if verdict.set_cookie and not is_ws and method == "GET":
                # set the cookie, then load the page again without the token in the address bar
                parts = urlsplit(path)
                query = "&".join(p for p in parts.query.split("&") if p and not p.startswith("token="))
                location = parts.path + (f"?{query}" if query else "")
                conn.sendall(
                    http_response(
                        303, b"", "text/plain", {"Location": location, "Set-Cookie": self.access.cookie_header()}
                    )
                )
                return
            upstream = socket.create_connection(("127.0.0.1", self.inner_port), timeout=30)
            conn.settimeout(None)
            upstream.settimeout(None)
            upstream.sendall(head)
            pump = threading.Thread(target=_pump, args=(upstream, conn), daemon=True)
            pump.start()
            _pump(conn, upstream)
            pump.join()
        except OSError:
            pass
        finally:
            for s in (conn, upstream):
                if s is not None:
                    try:
                        s.close()
                    except OSError:
                        pass

    def close(self) -> None:
        self._closed.set()
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._sock.close()
        self._thread.join(timeout=5)


def _pump(src: socket.socket, dst: socket.socket) -> None:
    try:
        while True:
            data = src.recv(65536)
            if not data:
                break
            dst.sendall(data)
    except OSError:
        pass
    finally:
        try:
            dst.shutdown(socket.SHUT_WR)
        except OSError:
            pass


def free_loopback_port() -> int:
    """A port the OS gives out now on 127.0.0.1 (for an inner server behind `TokenProxy`)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
