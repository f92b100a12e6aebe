"""Headless Chromium for the tools' browser tests: Debian's /usr/bin/chromium driven by Playwright's
Python API (Playwright's own browser download is not used). `make test` / `.ci/run` install both; a
machine without them skips these tests, except under CI, where that is a failure."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

CHROMIUM = os.environ.get("EVERY9D_CHROMIUM", "/usr/bin/chromium")
ARGS = [
    "--no-sandbox",
    "--use-gl=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
DOCS = Path(__file__).resolve().parents[1] / "docs"


def _missing() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install playwright)"
    if not Path(CHROMIUM).exists():
        return f"{CHROMIUM} is missing (apt-get install -y chromium)"
    return None


def launched_browser():
    """Headless Chromium, closed when the generator ends (the `browser` fixture of tests/conftest.py)."""
    why = _missing()
    if why:
        if os.environ.get("CI"):
            pytest.fail(f"browser tests need a browser: {why}")
        pytest.skip(why)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            yield b
        finally:
            b.close()


def save_screenshot(page, tmp_path: Path, name: str, docs: bool = False) -> Path:
    """Screenshot under the test's tmp dir; with docs=True (and EVERY9D_DOCS_SCREENSHOTS=1) also to docs/."""
    out = tmp_path / name
    for close in page.locator(".mantine-Notification-closeButton").all():  # e.g. viser's "software WebGL" notice
        try:
            close.click(timeout=1000)
        except Exception:
            pass
    page.wait_for_timeout(300)
    page.screenshot(path=str(out))
    if docs and os.environ.get("EVERY9D_DOCS_SCREENSHOTS") == "1":
        shutil.copy(out, DOCS / name)
    return out
