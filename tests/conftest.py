"""Shared fixtures: a demo server on a free port, websocket clients acting as browser tabs, and
Debian's Chromium driven by Playwright.

The Chromium fixture skips only when ``/usr/bin/chromium`` is absent and the ``CI`` environment
variable is not set; under ``CI`` a missing browser is a failure.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from app.wsclient import CHROMIUM_FLAGS

CHROMIUM = "/usr/bin/chromium"


@pytest.fixture(scope="module")
def one_blas_thread() -> Iterator[None]:
    """One BLAS thread (as the demo runs); used by the demo's test modules."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        yield


@pytest.fixture(scope="module")
def demo_server(tmp_path_factory: pytest.TempPathFactory, one_blas_thread: None) -> Iterator[Any]:
    """A :class:`app.server.DemoServer` on 127.0.0.1 and a free port (light robot meshes)."""
    from app.server import DemoServer

    srv = DemoServer(
        host="127.0.0.1",
        port=0,
        sessions_dir=tmp_path_factory.mktemp("sessions"),
        meshes="collision",
    )
    yield srv
    srv.stop()


@pytest.fixture
def connect(demo_server: Any) -> Iterator[Callable[[], tuple[Any, Any]]]:
    """``connect()`` opens a websocket tab and returns ``(client, tab app)`` once it is ready."""
    from app.wsclient import BrowserClient, wait_until

    opened: list[Any] = []

    def _connect(timeout: float = 90.0) -> tuple[Any, Any]:
        before = set(demo_server.apps)
        c = BrowserClient(demo_server.port)
        opened.append(c)
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            new = set(demo_server.apps) - before
            if new:
                app = demo_server.apps[new.pop()]
                assert app.wait_idle(max(1.0, t_end - time.monotonic())), "tab never got ready"
                # The server sends asynchronously: ready means the scene has reached the client.
                assert wait_until(
                    lambda: any(m.get("name") == "/traj/main/adapted" for _, m in c.messages),
                    max(1.0, t_end - time.monotonic()),
                ), "the tab's scene never reached the client"
                return c, app
            time.sleep(0.02)
        raise TimeoutError("the server did not create a tab")

    yield _connect
    for c in opened:
        c.close()


def _chromium_or_skip() -> None:
    if not os.path.exists(CHROMIUM):
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} is missing and CI is set: browser tests must run in CI")
        pytest.skip(f"{CHROMIUM} not installed (apt-get install -y chromium)")


@pytest.fixture(scope="module")
def chromium() -> Iterator[Any]:
    """A Playwright persistent Chromium context (fresh profile), pages at 1280x800."""
    _chromium_or_skip()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        if os.environ.get("CI"):
            pytest.fail("playwright is not installed and CI is set")
        pytest.skip("playwright not installed")
    profile = Path(tempfile.mkdtemp(prefix="ikmp-chromium-"))
    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            str(profile),
            executable_path=CHROMIUM,
            headless=True,
            args=CHROMIUM_FLAGS,
            viewport={"width": 1280, "height": 800},
        )
        try:
            yield ctx
        finally:
            ctx.close()
    shutil.rmtree(profile, ignore_errors=True)
