"""A real ``trackqa serve --demo`` on a free port, and the system Chromium driving it.

The browser is Debian's ``chromium`` (``playwright install`` cannot download browsers on
closed networks). When it is missing these tests fail with a message; they never skip.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import pytest

CHROMIUM = os.environ.get("TRACKQA_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
REPO = Path(__file__).resolve().parents[2]
SCREENSHOTS = REPO / "test-artifacts" / "screenshots"
LOGIN_URL_RE = re.compile(r"(https?://[^\s]+\?token=[^\s]+)")
STARTUP_TIMEOUT_S = 60.0
DEMO_TIMEOUT_S = 120.0

pytestmark = pytest.mark.browser


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _trackqa() -> list[str]:
    script = Path(sys.executable).with_name("trackqa")
    return [str(script)] if script.exists() else [sys.executable, "-m", "app.cli"]


@dataclass
class Server:
    base_url: str
    login_url: str
    db_url: str
    tmp: Path
    proc: subprocess.Popen[str]
    output: list[str] = field(default_factory=list)

    @property
    def netloc(self) -> str:
        return urlsplit(self.base_url).netloc

    def log(self) -> str:
        return "".join(self.output[-60:])


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("serve")
    port = _free_port()
    db_url = f"sqlite:///{tmp / 'trackqa.db'}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("TRACKQA_DATABASE_URL", None)
    proc = subprocess.Popen(
        [*_trackqa(), "serve", "--demo", "--port", str(port), "--db", db_url],
        cwd=tmp,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    output: list[str] = []
    found = threading.Event()
    login: list[str] = []

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            output.append(line)
            m = LOGIN_URL_RE.search(line)
            if m and not login:
                login.append(m.group(1))
                found.set()

    threading.Thread(target=pump, daemon=True).start()
    srv = Server(f"http://127.0.0.1:{port}", "", db_url, tmp, proc, output)
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while not found.wait(0.2):
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"trackqa serve printed no login URL; its output:\n{srv.log()}")
        srv.login_url = login[0]
        while True:
            try:
                with urllib.request.urlopen(f"{srv.base_url}/api/v1/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"trackqa serve did not answer /api/v1/health:\n{srv.log()}")
            time.sleep(0.2)
        yield srv
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


@pytest.fixture(scope="session")
def browser() -> Iterator[object]:
    if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        pytest.fail(
            f"{CHROMIUM} is missing: install Debian's 'chromium' package "
            "(`make test` does it when run as root), or set TRACKQA_CHROMIUM"
        )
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
