"""Fixtures shared by several test modules."""

import pytest


@pytest.fixture(scope="session")
def tiny_demo(tmp_path_factory):
    """`run_demo` on a tiny world (3 categories x 3 videos, budgets 2 + 1): (out, config, results, printed text)."""
    from every9d.demo import DemoConfig, run_demo

    out = tmp_path_factory.mktemp("demo")
    cfg = DemoConfig(categories=3, videos_per_category=3, frames=8, size=64, n_bad=0, budgets=(2, 1), workers=1)
    lines: list[str] = []
    results = run_demo(out, cfg, log=lines.append)
    return out, cfg, results, "\n".join(lines)


@pytest.fixture(scope="module")
def browser():
    """One headless Chromium per test module (tests/tools_browser.py; skipped without one, failed under CI)."""
    from tools_browser import launched_browser

    yield from launched_browser()
