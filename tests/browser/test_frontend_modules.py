"""The dashboard's own modules in the real Chromium: lazy Plotly, and text that Plotly renders."""

from __future__ import annotations

from tests.browser.conftest import Dashboard

HOSTILE_ID = '<img src=x onerror="window.__pwned=1">&amp;'


def test_a_page_without_plots_does_not_download_plotly(dash: Dashboard) -> None:
    page = dash.context.new_page()
    seen: list[str] = []
    page.on("request", lambda req: seen.append(req.url))
    try:
        page.goto(f"{dash.server.base_url}/#/admin")
        page.wait_for_selector("#admin-devices table")
        assert not [u for u in seen if "plotly" in u], seen
        assert page.evaluate("typeof window.Plotly") == "undefined"
        # The first plot loads it, once, and a second call reuses the same promise.
        same = page.evaluate(
            """async () => {
                const ui = await import('/js/ui.js');
                const a = ui.loadPlotly(), b = ui.loadPlotly();
                await a;
                return a === b && typeof window.Plotly.newPlot === 'function';
            }"""
        )
        assert same is True
        assert sum(u.endswith("/vendor/plotly-basic.min.js") for u in seen) == 1
    finally:
        page.close()


def test_uploaded_pose_ids_stay_text_in_plotly_hover(dash: Dashboard) -> None:
    page = dash.page
    texts = page.evaluate(
        """async (id) => {
            const { plotTraces } = await import('/js/pages/session.js');
            const six = { lr_mm: 1, si_mm: 2, ap_mm: 3, pitch_deg: 0, roll_deg: 0, yaw_deg: 0 };
            const pose = (pid, tracked) => ({ pose_id: pid, angular_state: 'none', tracked,
                intended: six, error: tracked ? six : null, status: 'ok' });
            const r = { evaluation: { poses: [pose(id, true), pose(id, false)] } };
            const t = plotTraces(r, 'none', 1);
            return [t[0].hovertext[0], t[1].text[0], t[3].text[0]];
        }""",
        HOSTILE_ID,
    )
    escaped = '&lt;img src=x onerror="window.__pwned=1">&amp;amp;'
    assert [t.split(":")[0].split("<br>")[0] for t in texts] == [escaped] * 3


def test_a_page_that_answers_late_does_not_cover_the_page_navigated_to(dash: Dashboard) -> None:
    """The overview's data is held back 2 s (a route in the browser delays the real
    server's answer; nothing is faked): a click on Sessions meanwhile shows the sessions
    page, and the overview's late render does not replace it."""
    page = dash.context.new_page()
    release: list[object] = []
    page.route("**/api/v1/overview?*", lambda route: release.append(route))
    try:
        page.goto(f"{dash.server.base_url}/#/")
        page.wait_for_function("() => document.querySelector('#main .loading')")
        page.wait_for_timeout(300)
        assert release, "the overview asked for its data"
        page.click("nav [data-nav='sessions']")
        page.wait_for_selector("#sessions-table")
        for route in release:
            route.continue_()  # the overview's answer arrives now, after the navigation
        page.wait_for_timeout(2000)
        assert page.locator("#main h1").inner_text() == "Sessions"
        assert page.locator("#sessions-table").count() == 1
        assert page.locator("#device-cards").count() == 0
    finally:
        page.close()


def test_a_page_module_that_arrives_late_does_not_start(dash: Dashboard) -> None:
    """The overview's module is held back (a browser route delays the real file): the user
    moves on to Sessions meanwhile, and the overview, once its module arrives, neither
    starts nor covers the sessions page. A fresh context, so no cache serves the module."""
    context = dash.context.browser.new_context(viewport={"width": 1280, "height": 800})
    context.add_cookies(dash.context.cookies())
    held: list[object] = []
    context.route("**/js/pages/overview.js", lambda route: held.append(route))
    try:
        page = context.new_page()
        page.goto(f"{dash.server.base_url}/#/")
        page.wait_for_function("() => document.querySelector('#main .loading')")
        page.wait_for_timeout(300)
        assert held, "the overview's module was asked for"
        page.evaluate("() => { window.location.hash = '#/sessions'; }")
        page.wait_for_selector("#sessions-table")
        for route in held:
            route.continue_()  # the module arrives now, after the navigation
        page.wait_for_timeout(2000)
        assert page.locator("#main h1").inner_text() == "Sessions"
        assert page.locator("#device-cards").count() == 0
    finally:
        context.close()
