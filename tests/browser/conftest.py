"""A real ``trackqa serve --demo`` on a free port, and the system Chromium driving it.

The browser is Debian's ``chromium`` (``playwright install`` cannot download browsers on
closed networks). When it is missing these tests fail with a message; they never skip.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.live_servers import (
    CHROMIUM,
    CHROMIUM_ARGS,
    DemoServer,
    chromium_missing,
    demo_server,
    trackqa_command,
)

REPO = Path(__file__).resolve().parents[2]
SCREENSHOTS = REPO / "test-artifacts" / "screenshots"
DEMO_TIMEOUT_S = 120.0
#: The browser tests' server (``tests.live_servers.DemoServer``).
Server = DemoServer
_trackqa = trackqa_command

pytestmark = pytest.mark.browser


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with demo_server(tmp_path_factory.mktemp("serve")) as srv:
        yield srv


@pytest.fixture(scope="session")
def browser() -> Iterator[object]:
    missing = chromium_missing()
    if missing:
        pytest.fail(f"{missing} (`make test` does it when run as root), or set TRACKQA_CHROMIUM")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


@dataclass
class Dashboard:
    """One logged-in browser page on the server, with every request it made recorded."""

    server: Server
    context: object
    page: object
    requests: list[str]
    console_errors: list[str]

    def goto(self, hash_path: str) -> None:
        self.page.goto(f"{self.server.base_url}/#{hash_path}")

    def api(self, path: str) -> object:
        """GET an API path with the browser's own cookie; returns the JSON."""
        r = self.context.request.get(f"{self.server.base_url}/api/v1/{path}")
        assert r.ok, f"GET {path}: HTTP {r.status} {r.text()[:300]}"
        return r.json()

    def shot(self, name: str) -> None:
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        self.page.screenshot(path=str(SCREENSHOTS / f"{name}.png"), full_page=True)

    def shot_wide(self, name: str) -> None:
        """A screenshot at 1920 × 1080, then back to the tests' 1280 × 800."""
        self.page.set_viewport_size({"width": 1920, "height": 1080})
        self.shot(name)
        self.page.set_viewport_size({"width": 1280, "height": 800})


@pytest.fixture(scope="session")
def dash(server: Server, browser: object) -> Iterator[Dashboard]:
    """Log in once with the printed one-time URL (it works once): every test shares the page."""
    # The tests' own probes (wait_for_function("...")) use eval() in the page, which the
    # Content-Security-Policy forbids; test_csp.py checks the policy in a context without
    # this bypass.
    context = browser.new_context(viewport={"width": 1280, "height": 800}, bypass_csp=True)
    page = context.new_page()
    page.set_default_timeout(30_000)
    requests: list[str] = []
    errors: list[str] = []
    page.on("request", lambda req: requests.append(req.url))
    page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(server.login_url)
    page.wait_for_selector("#who:not(:empty)")
    try:
        yield Dashboard(server, context, page, requests, errors)
    finally:
        context.close()


def show_3d(page: object) -> None:
    """Scroll a result page's 3D plot into view, as a reader does, and wait until it is drawn
    (it is below the first screen and drawn only when it comes into view)."""
    page.wait_for_selector("#plot3d")
    page.locator("#plot3d").scroll_into_view_if_needed()
    # A selector, not a JavaScript predicate, so that it also works under the page's CSP.
    page.wait_for_selector("#plot3d[data-drawn] .main-svg")


def wait_for_demo(d: Dashboard) -> list[dict]:
    """Wait until the demo backfill is done (the server logs it), then list the devices."""
    deadline = time.monotonic() + DEMO_TIMEOUT_S
    while not any("demo data ready" in line for line in d.server.output):
        if any("demo seeding failed" in line for line in d.server.output):
            pytest.fail(f"the demo backfill failed:\n{d.server.log()}")
        if time.monotonic() > deadline:
            pytest.fail(f"the demo backfill did not finish in {DEMO_TIMEOUT_S} s")
        time.sleep(0.5)
    devices = d.api("devices")
    devices = devices["items"] if isinstance(devices, dict) else devices
    assert len(devices) >= 3, devices
    return devices
