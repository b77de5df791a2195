"""Sign-in, roles and the phone width in the system Chromium against ``trackqa serve --demo``.

Users are made with the real ``trackqa user`` commands on the server's database; each
role signs in in a browser context of its own, through the sign-in page.
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import expect

from tests.browser.conftest import Dashboard, _trackqa, wait_for_demo

pytestmark = pytest.mark.browser
PHONE = {"width": 390, "height": 844}


def _cli(dash: Dashboard, *args: str, stdin: str | None = None) -> str:
    done = subprocess.run(
        [*_trackqa(), *args, "--db", dash.server.db_url],
        input=stdin,
        check=True,
        capture_output=True,
        text=True,
        timeout=60,
    )
    return done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""


def _user(dash: Dashboard, name: str, role: str) -> str:
    """A user of ``role``; returns its API token."""
    return _cli(dash, "user", "add", name, "--role", role)


def _context(dash: Dashboard, viewport: dict | None = None) -> object:
    # bypass_csp: the probes (wait_for_function) evaluate strings; test_csp.py checks the policy.
    ctx = dash.context.browser.new_context(
        viewport=viewport or {"width": 1280, "height": 800}, bypass_csp=True
    )
    ctx.set_default_timeout(30_000)
    return ctx


def _token_sign_in(page: object, base_url: str, token: str, path: str = "/") -> None:
    page.goto(f"{base_url}/#{path}")
    page.fill("#token-input", token)
    page.click("#token-submit")
    page.wait_for_selector("#who:not(:empty)")


@pytest.fixture(scope="module")
def world(dash: Dashboard) -> dict:
    devices = wait_for_demo(dash)
    done = dash.api("sessions?status=completed&limit=1")["items"]
    assert done, "the demo has completed sessions"
    return {"device": devices[0]["id"], "session": done[0]["id"]}


def test_password_sign_in_and_the_help_for_a_new_link(dash: Dashboard) -> None:
    _user(dash, "pat", "physicist")
    _cli(dash, "user", "set-password", "pat", "--stdin", stdin="a long enough secret\n")
    ctx = _context(dash)
    try:
        page = ctx.new_page()
        page.goto(dash.server.base_url + "/")
        expect(page).to_have_title("Sign in · trackqa")
        help_text = page.locator("#signin-help").inner_text()
        assert "trackqa token issue" in help_text and "trackqa user set-password" in help_text
        page.fill("#username-input", "pat")
        page.fill("#password-input", "not the secret")
        page.click("#password-submit")
        expect(page.locator(".error")).to_contain_text("wrong user name or password")
        assert page.locator("#who").inner_text() == ""
        page.fill("#password-input", "a long enough secret")
        page.click("#password-submit")
        expect(page.locator("#who")).to_contain_text("pat · physicist")
        # The cookie is HttpOnly: the page's script cannot read it.
        assert page.evaluate("document.cookie") == ""
        me = ctx.request.get(f"{dash.server.base_url}/api/v1/auth/me").json()
        assert me == {"id": me["id"], "name": "pat", "role": "physicist", "auth": "cookie"}
        expect(page).to_have_title("Overview · trackqa")
    finally:
        ctx.close()


def test_a_viewer_is_not_offered_start_or_import(dash: Dashboard, world: dict) -> None:
    token = _user(dash, "vic", "viewer")
    ctx = _context(dash)
    try:
        page = ctx.new_page()
        _token_sign_in(page, dash.server.base_url, token)
        page.wait_for_selector("#device-cards .card")
        hidden = (
            "[data-nav='run']",
            "[data-nav='import']",
            "[data-nav='admin']",
            "#device-cards a[href^='#/run']",
            "#device-cards a[href^='#/import']",
        )
        for sel in hidden:
            loc = page.locator(sel)
            assert loc.count() == 0 or all(
                not loc.nth(i).is_visible() for i in range(loc.count())
            ), sel
        assert page.locator("[data-nav='overview']").is_visible()
        for path, title in (("/run", "Run daily QA"), ("/import", "Import")):
            page.goto(f"{dash.server.base_url}/#{path}")
            expect(page.locator("#main .error")).to_contain_text("needs the operator role")
            assert page.locator("#run-start, #import-submit").count() == 0
            expect(page).to_have_title(f"{title} · trackqa")
        # The result page is still there to read.
        page.goto(f"{dash.server.base_url}/#/sessions/{world['session']}")
        page.wait_for_selector("#verdict")
    finally:
        ctx.close()


def _fresh(dash: Dashboard, path: str) -> None:
    """Open ``path`` anew (going to the hash the page is on already re-renders nothing)."""
    dash.goto(path)
    dash.page.reload()


def _settle(page: object) -> None:
    page.wait_for_selector("#main h1")
    page.wait_for_function("!document.querySelector('#main .loading')")
    page.wait_for_load_state("networkidle")


def _pages(world: dict) -> list[str]:
    return [
        "/",
        "/run",
        "/import",
        "/admin",
        f"/devices/{world['device']}/trends",
        f"/sessions/{world['session']}",
    ]


@pytest.fixture(scope="module")
def phone(dash: Dashboard) -> Iterator[object]:
    token = _user(dash, "phoebe", "admin")
    ctx = _context(dash, PHONE)
    try:
        page = ctx.new_page()
        _token_sign_in(page, dash.server.base_url, token)
        yield page
    finally:
        ctx.close()


def test_no_page_scrolls_sideways_at_390_px(dash: Dashboard, world: dict, phone: object) -> None:
    page = phone
    wide: dict[str, tuple[int, int, list]] = {}
    for path in _pages(world):
        page.goto(f"{dash.server.base_url}/#{path}")
        _settle(page)
        if "sessions" in path:
            page.wait_for_selector("#verdict")
        if "trends" in path:
            page.wait_for_selector(".js-plotly-plot")
        page.wait_for_timeout(300)  # plots resize to their box after a frame
        sizes = page.evaluate("[document.scrollingElement.scrollWidth, window.innerWidth]")
        if sizes[0] > sizes[1]:
            culprits = page.evaluate(
                """[...document.querySelectorAll('body *')].filter(e => {
                       const r = e.getBoundingClientRect();
                       return r.right > window.innerWidth + 0.5 && !e.closest('.table-wrap');
                   }).slice(0, 5).map(e => e.tagName + '#' + e.id + '.' + e.className)"""
            )
            wide[path] = (sizes[0], sizes[1], culprits)
        SHOTS = Path(__file__).resolve().parents[2] / "test-artifacts" / "screenshots"
        SHOTS.mkdir(parents=True, exist_ok=True)
        name = path.strip("/").replace("/", "-") or "overview"
        page.screenshot(path=str(SHOTS / f"phone-{name}.png"), full_page=True)
    assert not wide, json.dumps(wide, indent=1)


def test_every_page_has_its_own_tab_title(dash: Dashboard, world: dict) -> None:
    titles = {}
    for path in _pages(world):
        dash.goto(path)
        _settle(dash.page)
        titles[path] = dash.page.title()
    assert len(set(titles.values())) == len(titles), titles
    assert all(t.endswith("· trackqa") for t in titles.values()), titles
    assert titles[f"/sessions/{world['session']}"] == f"Session {world['session']} · trackqa"


def test_plotly_loads_only_on_pages_with_plots_and_travels_compressed(
    dash: Dashboard, world: dict
) -> None:
    ctx = _context(dash)
    try:
        page = ctx.new_page()
        token = _user(dash, "quinn", "physicist")
        seen: list[str] = []
        page.on("request", lambda r: seen.append(r.url))
        _token_sign_in(page, dash.server.base_url, token, "/admin")
        # The overview's sparklines are SVG lines: it loads no plotly.js either.
        for path in ("/admin", "/import", "/run", "/"):
            page.goto(f"{dash.server.base_url}/#{path}")
            _settle(page)
        assert not [u for u in seen if "plotly" in u], "plotly.js loaded on a page without plots"
        with page.expect_response(lambda r: r.url.endswith("/vendor/plotly-basic.min.js")) as got:
            page.goto(f"{dash.server.base_url}/#/devices/{world['device']}/trends")
        resp = got.value
        assert resp.headers.get("content-encoding") == "gzip"
        sizes = resp.request.sizes()
        assert sizes["responseBodySize"] < 500_000, sizes  # 1.2 MB uncompressed
        css = ctx.request.get(f"{dash.server.base_url}/css/app.css",
                              headers={"Accept-Encoding": "gzip"})  # fmt: skip
        assert css.headers.get("content-encoding") == "gzip"
        assert "Content-Security-Policy" in {k.title(): v for k, v in css.headers.items()} or (
            "content-security-policy" in css.headers
        )
    finally:
        ctx.close()


def test_result_page_explains_its_terms(dash: Dashboard, world: dict) -> None:
    dash.goto(f"/sessions/{world['session']}")
    help_box = dash.page.locator("#calibration .glossary")
    help_box.locator("summary").click()
    text = help_box.inner_text()
    for term in ("δHN", "δAM", "u(R_HA)", "reference: achieved"):
        assert term in text


def test_admin_deletes_refusals_and_checks_in_words(dash: Dashboard, world: dict) -> None:
    _fresh(dash, "/admin")
    page = dash.page
    page.wait_for_selector("#admin-devices table")
    # A demo device has sessions: deleting it is refused, in words, and it stays.
    page.once("dialog", lambda d: d.accept())
    page.locator(f"#admin-devices button[data-delete='{world['device']}']").click()
    expect(page.locator("#admin-devices td .error")).to_contain_text("deactivate it instead")
    assert dash.api(f"devices/{world['device']}")["id"] == world["device"]
    # A wrong axis mapping is answered in words.
    form = page.locator("#add-device")
    form.locator("input[name='name']").fill("zz-surface")
    form.locator("select[name='kind']").select_option("surface")
    form.locator("input[name='tracker_source']").fill("push:")
    form.locator("input[name='axis_mapping']").fill("x=LAT,y=LAT,z=VRT")
    form.locator("button[type='submit']").click()
    err = form.locator(".error")
    expect(err).to_contain_text("Axis mapping:")
    expect(err).to_contain_text("LAT is used twice")
    assert "axis_mapping" not in err.inner_text()
    # An NDI tracker on a host nobody listed is refused as a phantom's would be.
    form.locator("select[name='kind']").select_option("ir")
    form.locator("input[name='axis_mapping']").fill("")
    form.locator("input[name='tracker_source']").fill("ndi://vega.example.org?rom=probe.rom")
    form.locator("button[type='submit']").click()
    expect(err).to_contain_text("Tracker source:")
    expect(err).to_contain_text("tracker host 'vega.example.org' is not in TRACKQA_TRACKER_HOSTS")


def test_admin_uploads_a_protocol_and_sees_an_out_of_reach_refusal(
    dash: Dashboard, tmp_path: Path
) -> None:
    good = {"name": "zz-upload", "dwell_s": 5,
            "poses": [{"pose_id": "iso", "phase": "evaluation"},
                      {"pose_id": "up", "phase": "evaluation", "si_mm": 5.0}]}  # fmt: skip
    far = {**good, "poses": [*good["poses"], {"pose_id": "far", "phase": "evaluation",
                                              "lr_mm": 50, "si_mm": 50, "ap_mm": 50}]}  # fmt: skip
    (tmp_path / "good.json").write_text(json.dumps(good))
    (tmp_path / "far.json").write_text(json.dumps(far))
    (tmp_path / "broken.json").write_text('{"name": "zz", "poses": [')
    _fresh(dash, "/admin")
    page = dash.page
    form = page.locator("#upload-protocol")
    form.wait_for()
    form.locator("input[type='file']").set_input_files(str(tmp_path / "broken.json"))
    form.locator("button[type='submit']").click()
    expect(form.locator(".error")).to_contain_text("not valid JSON")
    form.locator("input[type='file']").set_input_files(str(tmp_path / "far.json"))
    form.locator("button[type='submit']").click()
    expect(form.locator(".error")).to_contain_text("cannot reach")
    expect(form.locator(".error")).to_contain_text("far")
    form.locator("input[type='file']").set_input_files(str(tmp_path / "good.json"))
    form.locator("button[type='submit']").click()
    expect(page.locator("#admin-protocols .notice")).to_contain_text("Stored zz-upload version 1")
    row = page.locator("#admin-protocols tr", has_text="zz-upload")
    expect(row).to_contain_text("2")
    assert dash.api("protocols/zz-upload")["version"] == 1


def test_admin_changes_a_role_and_deactivates(dash: Dashboard) -> None:
    token = _user(dash, "rita", "viewer")
    _fresh(dash, "/admin")
    page = dash.page
    sel = page.locator("select[data-role-of='rita']")
    sel.wait_for()
    sel.select_option("operator")
    expect(page.locator("#admin-users tr", has_text="rita").locator("select")).to_have_value(
        "operator", timeout=30_000
    )
    users = {u["name"]: u for u in dash.api("users?limit=500")["items"]}
    assert users["rita"]["role"] == "operator"
    page.locator("#admin-users button[aria-label='Deactivate rita']").click()
    expect(page.locator("#admin-users tr", has_text="rita")).to_contain_text("Activate")
    r = dash.context.request.get(
        f"{dash.server.base_url}/api/v1/auth/me", headers={"Authorization": f"Bearer {token}"}
    )
    assert r.status == 401


def test_a_trends_link_opened_signed_out_asks_for_sign_in_then_draws(
    dash: Dashboard, world: dict
) -> None:
    """The shell asks for a trends link's data while it checks the sign-in; signed out,
    those answers are refused (401) and dropped, so the chart after signing in is drawn from
    answers asked for again, for the same address."""
    ctx = _context(dash)
    try:
        page = ctx.new_page()
        token = _user(dash, "tess", "viewer")
        asked: list[str] = []
        page.on("request", lambda r: asked.append(r.url))
        page.goto(
            f"{dash.server.base_url}/#/devices/{world['device']}/trends?metric=max_rmse.si_mm"
        )
        page.wait_for_selector("#token-input")
        refused = [u for u in asked if "/trends?" in u]
        assert len(refused) == 1, asked  # asked for before the sign-in was known
        page.fill("#token-input", token)
        page.click("#token-submit")
        page.wait_for_selector(".trend-plot[data-metric='max_rmse.si_mm'][data-points] .main-svg")
        assert len([u for u in asked if "/trends?" in u]) == 2, "asked for again once signed in"
        plot = page.locator(".trend-plot")
        want = dash.api(f"devices/{world['device']}/trends{plot.get_attribute('data-query')}")
        shown = plot.get_attribute("data-points")
        assert int(shown) == sum(p["value"] is not None for p in want["points"]) > 0
    finally:
        ctx.close()
