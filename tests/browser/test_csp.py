"""The Content-Security-Policy holds in real Chromium, and the pages still work under it.

A browser context of its own (logged in with an API token) records every CSP violation the page
reports (``securitypolicyviolation`` events and console messages) and every request, while
it visits each page, draws plots and opens the API docs. Nothing may be refused, nothing
may be fetched from another origin, and no plot toolbar may offer to send data away.
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Iterator

import pytest

from tests.browser.conftest import DEMO_TIMEOUT_S, Server, _trackqa, show_3d

pytestmark = pytest.mark.browser
# Predicates are functions, not expression strings: Playwright evaluates a string with
# eval() inside the page, which this very policy forbids.
_ANY_TREND = "() => document.querySelectorAll('.trend-plot[data-points]').length > 0"

_RECORD_VIOLATIONS = """
window.__csp = [];
document.addEventListener("securitypolicyviolation", (e) => {
  window.__csp.push(`${e.violatedDirective} ${e.blockedURI} ${e.sourceFile}:${e.lineNumber}`);
});
"""


@pytest.fixture(scope="module")
def guarded(server: Server, browser: object) -> Iterator[dict[str, object]]:
    """A context of its own, logged in with an API token (the printed one-time link is the
    dashboard fixture's), recording requests and console messages."""
    out = subprocess.run(
        [*_trackqa(), "user", "add", "csp-admin", "--role", "admin", "--db", server.db_url],
        capture_output=True, text=True, timeout=60, cwd=server.tmp,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    token = out.stdout.strip().splitlines()[-1]
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    context.add_init_script(_RECORD_VIOLATIONS)
    login = context.request.post(f"{server.base_url}/api/v1/auth/login", data={"token": token})
    assert login.ok, login.text()
    page = context.new_page()
    page.set_default_timeout(30_000)
    seen: dict[str, object] = {"page": page, "requests": [], "console": [], "context": context}
    page.on("request", lambda r: seen["requests"].append(r.url))  # type: ignore[union-attr]
    page.on("console", lambda m: seen["console"].append(m.text))  # type: ignore[union-attr]
    try:
        yield seen
    finally:
        context.close()


def _api(server: Server, guarded: dict, path: str) -> object:
    r = guarded["context"].request.get(f"{server.base_url}/api/v1/{path}")
    assert r.ok, r.text()
    return r.json()


def _devices_after_demo(server: Server, guarded: dict) -> list[dict]:
    deadline = time.monotonic() + DEMO_TIMEOUT_S
    while not any("demo data ready" in line for line in server.output):
        assert time.monotonic() < deadline, "the demo backfill did not finish"
        time.sleep(0.5)
    return _api(server, guarded, "devices")["items"]


def _violations(page: object, console: list[str]) -> list[str]:
    events = page.evaluate("() => window.__csp || []")
    logged = [c for c in console if "Content Security Policy" in c or "Content-Security" in c]
    return [*events, *logged]


def test_pages_work_under_the_csp_with_no_violation(server: Server, guarded: dict) -> None:
    page = guarded["page"]
    base = server.base_url
    devices = _devices_after_demo(server, guarded)
    done = _api(server, guarded, "sessions?status=completed&limit=1")["items"]
    assert done, "the demo has completed sessions"
    response = page.goto(f"{base}/#/")
    csp = response.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "frame-ancestors 'none'" in csp
    assert response.headers["referrer-policy"] == "no-referrer"
    page.wait_for_selector(".card[data-device-id]")
    page.goto(f"{base}/#/devices/{devices[0]['id']}/trends")
    page.wait_for_function(_ANY_TREND)
    page.goto(f"{base}/#/sessions/{done[0]['id']}")
    show_3d(page)
    for where in ("/admin", "/import", "/run"):
        page.goto(f"{base}/#{where}")
        page.wait_for_selector("main h1, main h2")
    assert _violations(page, guarded["console"]) == []
    foreign = [u for u in guarded["requests"] if not u.startswith((base, "data:", "blob:"))]
    assert foreign == []


def test_plot_toolbars_offer_no_cloud_button(server: Server, guarded: dict) -> None:
    page = guarded["page"]
    devices = _devices_after_demo(server, guarded)
    page.goto(f"{server.base_url}/#/devices/{devices[0]['id']}/trends")
    page.wait_for_function(_ANY_TREND)
    page.hover(".trend-plot")
    page.wait_for_selector(".modebar-btn", state="attached")
    titles = page.evaluate(
        "() => [...document.querySelectorAll('.modebar-btn')]"
        ".map(b => b.getAttribute('data-title'))"
    )
    assert titles, "the modebar is there"
    assert any("png" in (t or "").lower() for t in titles)  # local download stays
    for t in titles:
        low = (t or "").lower()
        assert "cloud" not in low and "chart studio" not in low and "edit" not in low, t
    assert page.locator(".modebar-btn--logo, a[href*='plotly.com']").count() == 0
    assert page.locator("[data-attr='sendDataToCloud'], [data-val='sendDataToCloud']").count() == 0
    # every plot on the page was drawn with the same config
    configs = page.evaluate(
        "() => [...document.querySelectorAll('.js-plotly-plot')].map(p => ({"
        " cloud: p._context.showSendToCloud, studio: p._context.showEditInChartStudio,"
        " logo: p._context.displaylogo }))"
    )
    assert configs
    for c in configs:  # (plotly.js 3 dropped Chart Studio: its option is then undefined)
        assert c["cloud"] is False and c["logo"] is False and c["studio"] is not True, c


def test_api_docs_render_offline_under_the_csp(server: Server, guarded: dict) -> None:
    page = guarded["page"]
    base = server.base_url
    before = len(guarded["requests"])
    response = page.goto(f"{base}/api/v1/docs")
    assert "script-src 'self'" in response.headers["content-security-policy"]
    page.wait_for_selector(".swagger-ui .info .title", timeout=30_000)
    assert "trackqa" in page.locator(".swagger-ui .info .title").inner_text()
    page.wait_for_selector(".opblock-tag", timeout=30_000)
    assert page.locator(".opblock").count() >= 40
    new = guarded["requests"][before:]
    assert new and all(u.startswith(base) or u.startswith("data:") for u in new), new
    assert _violations(page, guarded["console"]) == []
