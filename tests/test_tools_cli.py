"""`every9d annotate` / `every9d verify` without --from-file/--simulate start the browser tools and print
their URL (on a wildcard host, the machine's name and addresses); where they would listen unsafely, or on
a port in use, they refuse with one line (exit 2)."""

import os
import re
import signal
import socket
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from tools_fixtures import aligned_workspace, clustered_workspace

SRC = str(Path(__file__).resolve().parents[1] / "src")


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = SRC + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _start(*args):
    """`every9d ARGS` as a running process (a tool's server), its output piped."""
    return subprocess.Popen(
        [sys.executable, "-m", "every9d.cli.app", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )


def _every9d(*args, timeout=120):
    return subprocess.run(
        [sys.executable, "-m", "every9d.cli.app", *map(str, args)],
        capture_output=True,
        text=True,
        env=_env(),
        timeout=timeout,
    )


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ws_path(tmp_path_factory):
    ws = aligned_workspace(tmp_path_factory.mktemp("cli") / "ws")
    ws.close()
    return ws.path


def test_non_loopback_host_needs_a_token_and_a_port_in_use_is_an_error(ws_path):
    for tool in ("annotate", "verify"):
        res = _every9d(tool, ws_path, "--host", "0.0.0.0")
        assert res.returncode == 2 and "give --token" in res.stderr and "Traceback" not in res.stderr, res.stderr
        res = _every9d(tool, ws_path, "--token", "short")
        assert res.returncode == 2 and "--token" in res.stderr
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        for tool in ("annotate", "verify"):
            res = _every9d(tool, ws_path, "--port", port)
            assert res.returncode == 2 and f"port {port} on 127.0.0.1 is in use" in res.stderr, res.stderr
    res = _every9d("verify", ws_path.parent / "nope")
    assert res.returncode == 2 and "not an every9d workspace" in res.stderr
    res = _every9d("annotate", ws_path, "--simulate", "--review")
    assert res.returncode == 2 and "--review apply to the browser tool" in res.stderr


@pytest.mark.parametrize("tool", ["verify", "annotate"])
def test_the_command_starts_the_tool_prints_its_url_and_stops_on_ctrl_c(ws_path, tool):
    port = _free_port()
    proc = _start(tool, ws_path, "--port", port, "--token", "cli-token-123")
    try:
        line = proc.stdout.readline()
        url = f"http://127.0.0.1:{port}/?token=cli-token-123"
        assert url in line, (line, proc.stderr.read() if proc.poll() is not None else "")
        browser_like = urllib.request.build_opener(urllib.request.HTTPCookieProcessor())  # keeps the token cookie
        with browser_like.open(url, timeout=30) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=30)
            raise AssertionError("served without the token")
        except urllib.error.HTTPError as e:
            assert e.code == 401
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert f"every9d {tool} stopped" in out


def test_require_review_setting_and_align_refusal(tmp_path):
    ws = clustered_workspace(tmp_path / "ws")
    ws.close()
    res = _every9d("annotate", ws.path, "--require-review")
    assert res.returncode == 0 and "now waits for a review" in res.stdout
    assert _every9d("annotate", ws.path, "--simulate").returncode == 0
    res = _every9d("align", ws.path, "--workers", "1")
    assert res.returncode == 0 and "refused to align 9 videos" in res.stdout and "0 done" in res.stdout, res.stdout
    res = _every9d("annotate", ws.path, "--no-require-review")
    assert res.returncode == 0 and "no longer waits" in res.stdout


def test_a_wildcard_host_prints_addresses_other_people_can_open(ws_path):
    port = _free_port()
    token = "wildcard-token-42"
    proc = _start("verify", ws_path, "--host", "0.0.0.0", "--port", port, "--token", token)
    try:
        line = proc.stdout.readline()
        urls = re.findall(r"http://\S+?\?token=[\w-]+", line)
        assert urls and "0.0.0.0" not in line, (line, proc.stderr.read() if proc.poll() is not None else "")
        assert urls[0] == f"http://{socket.gethostname()}:{port}/?token={token}"
        for url in urls[1:]:  # each printed address answers (the token cookie kept, as a browser does)
            browser_like = urllib.request.build_opener(urllib.request.HTTPCookieProcessor())
            with browser_like.open(url, timeout=30) as r:
                assert r.status == 200 and b"<html" in r.read(2000).lower(), url
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
