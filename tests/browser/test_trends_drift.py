"""Trends in the real Chromium against ``trackqa serve --demo``: the demo's HD unit, whose SI
scale drifts over the 60 days, is flagged before its SI RMSE crosses the tolerance."""

from __future__ import annotations

import csv
import io

import pytest

from tests.browser.conftest import Dashboard, wait_for_demo

pytestmark = pytest.mark.browser

HD = "HD surface (simulated)"
IR = "Polaris-like IR (simulated)"


def _device(devices: list[dict], name: str) -> dict:
    return next(d for d in devices if d["name"] == name)


def _plot(dash: Dashboard, metric: str):  # type: ignore[no-untyped-def]
    el = dash.page.locator(f".trend-plot[data-metric='{metric}']")
    el.locator(".main-svg").first.wait_for()
    dash.page.wait_for_function(
        "m => document.querySelector(`.trend-plot[data-metric='${m}']`)?.dataset.points", arg=metric
    )
    return el


def _trend(dash: Dashboard, device: dict, metric: str):  # type: ignore[no-untyped-def]
    """Open ``device``'s trends: ``metric``'s plot, and the API answer it was drawn from."""
    dash.goto(f"/devices/{device['id']}/trends")
    el = _plot(dash, metric)
    return el, dash.api(f"devices/{device['id']}/trends{el.get_attribute('data-query')}")


def test_the_hd_units_drift_is_flagged_before_the_tolerance(dash: Dashboard) -> None:
    devices = wait_for_demo(dash)
    hd = _device(devices, HD)
    el, answer = _trend(dash, hd, "max_rmse.si_mm")
    first = answer["first_drift_session_id"]
    assert first is not None, "the HD unit's SI drift is not flagged"
    pts = answer["points"]
    i_drift = next(i for i, p in enumerate(pts) if p["drift"])
    assert pts[i_drift]["session_id"] == first
    i_tol = next((i for i, p in enumerate(pts) if p["status"] != "ok"), len(pts))
    assert i_drift < i_tol, "the drift must be flagged before the tolerance is crossed"
    assert pts[i_drift]["value"] < answer["tolerance"]
    # The page says so, links the first flagged session and rings the flagged points.
    banner = dash.page.locator("#trend-drift")
    assert "max_rmse.si_mm" in (banner.get_attribute("data-drift") or "")
    assert banner.locator(f"a[href='#/sessions/{first}']").count() >= 1
    ringed = el.evaluate("e => e.data.filter(t => t.meta === 'drift').flatMap(t => t.customdata)")
    assert ringed == [p["session_id"] for p in pts if p["drift"]]
    # The control limits are drawn from the answer's baseline.
    lines = el.evaluate(
        "e => Object.fromEntries(e.layout.shapes.filter(s => s.type === 'line')"
        ".map(s => [s.name, s.y0]))"
    )
    assert lines["ucl"] == pytest.approx(answer["control_limits"]["ucl"])
    assert lines["baseline mean"] == pytest.approx(answer["baseline"]["mean"])
    dash.shot("trends-drift")

    # The CSV export carries the same flags.
    href = dash.page.locator(".trend-csv[data-metric='max_rmse.si_mm']").get_attribute("href")
    body = dash.page.evaluate("async (u) => (await fetch(u)).text()", href)
    rows = list(csv.DictReader(io.StringIO(body)))
    assert [r["drift"] == "true" for r in rows] == [bool(p["drift"]) for p in pts]


def test_points_are_coloured_by_the_metric_and_the_axis_fits_the_data(dash: Dashboard) -> None:
    devices = wait_for_demo(dash)
    hd = _device(devices, HD)
    el, answer = _trend(dash, hd, "max_rmse.lr_mm")
    drawn = el.evaluate(
        "e => e.data.filter(t => t.meta === 'points')"
        ".flatMap(t => t.customdata.map(id => [id, t.name.split(' · ')[0], t.marker.color]))"
    )
    status = {p["session_id"]: p["status"] for p in answer["points"]}
    assert {sid: st for sid, st, _ in drawn} == status
    # The HD unit's LR stays inside the tolerance although many sessions end in TOLERANCE.
    assert set(status.values()) == {"ok"}
    assert {p["verdict"] for p in answer["points"]} - {"ok"}
    assert {c for _, _, c in drawn} == {"#1a7f37"}

    # The IR unit's 0.1 mm data is not flattened under a 1.3 x action axis.
    ir = _device(devices, IR)
    el, answer = _trend(dash, ir, "max_rmse.si_mm")
    lo, hi = el.evaluate("e => e.layout.yaxis.range")
    values = [p["value"] for p in answer["points"]]
    assert hi < answer["tolerance"]
    assert lo <= min(values) and max(values) <= hi
    assert (max(values) - min(values)) / (hi - lo) > 0.3


def test_device_picker_and_metric_names(dash: Dashboard) -> None:
    devices = wait_for_demo(dash)
    hd, ir = _device(devices, HD), _device(devices, IR)
    dash.goto(f"/devices/{hd['id']}/trends")
    page = dash.page
    page.wait_for_selector("#trend-device")
    names = dash.api(f"devices/{hd['id']}/trend-metrics")["metrics"]
    listed = page.locator("#trend-metric-names option").evaluate_all("os => os.map(o => o.value)")
    assert set(names) <= set(listed) and "table_i.si5.si_mm" in listed
    page.locator("#trend-metric-list summary").click()
    page.locator("#trend-metric-list button[data-metric='table_i.si5.si_mm']").click()
    _plot(dash, "table_i.si5.si_mm")
    page.select_option("#trend-device", str(ir["id"]))
    page.wait_for_url(f"**/#/devices/{ir['id']}/trends**")
    page.wait_for_function(f"document.querySelector('h1')?.textContent.includes({IR!r})")


def test_the_trends_filters_are_kept_in_the_url(dash: Dashboard) -> None:
    devices = wait_for_demo(dash)
    hd = _device(devices, HD)
    dash.goto(f"/devices/{hd['id']}/trends")
    _plot(dash, "max_rmse.si_mm")
    dash.page.select_option("#trend-metric", "max_rmse.lr_mm")
    dash.page.fill("#trend-baseline-n", "12")
    dash.page.dispatch_event("#trend-baseline-n", "change")
    _plot(dash, "max_rmse.lr_mm")
    url = dash.page.evaluate("location.hash")
    assert "metric=max_rmse.lr_mm" in url and "baseline_n=12" in url
    # A reload (or the link sent to a colleague) shows the same chart and baseline.
    dash.page.reload()
    el = _plot(dash, "max_rmse.lr_mm")
    assert dash.page.input_value("#trend-metric") == "max_rmse.lr_mm"
    assert dash.page.input_value("#trend-baseline-n") == "12"
    assert "baseline_n=12" in (el.get_attribute("data-query") or "")
    assert dash.page.locator(".trend-plot").count() == 1


def test_every_trend_plot_is_drawn_those_in_view_first(dash: Dashboard) -> None:
    """The six charts are drawn in turn, those in the first screen first; the others follow
    without any scrolling (the page draws them when the browser is idle)."""
    devices = wait_for_demo(dash)
    hd = _device(devices, HD)
    page = dash.context.new_page()
    page.set_viewport_size({"width": 1280, "height": 700})
    # The order in which the charts get their data-points (set once a chart is drawn).
    page.add_init_script(
        """window.__drawn = [];
        new MutationObserver((ms) => {
          for (const m of ms) window.__drawn.push(m.target.dataset.metric);
        }).observe(document, {subtree: true, attributes: true, attributeFilter: ['data-points']})
        """
    )
    try:
        page.goto(f"{dash.server.base_url}/#/devices/{hd['id']}/trends")
        page.wait_for_function(
            "[...document.querySelectorAll('.trend-plot')].filter("
            "(e) => e.dataset.points && e.querySelector('.main-svg')).length === 6",
            timeout=60_000,
        )
        assert page.evaluate("window.scrollY") == 0
        drawn = page.evaluate("window.__drawn")
        in_view = page.evaluate(
            """[...document.querySelectorAll('.trend-plot')].filter((e) => {
                const r = e.getBoundingClientRect(); return r.top < innerHeight && r.bottom > 0;
            }).map((e) => e.dataset.metric)"""
        )
        everything = [
            f"max_rmse.{a}" for a in ("lr_mm", "si_mm", "ap_mm", "pitch_deg", "roll_deg", "yaw_deg")
        ]
        assert sorted(drawn) == sorted(everything), drawn  # each once
        assert 0 < len(in_view) < 6, in_view  # the test needs charts below the first screen
        assert drawn[: len(in_view)] == in_view, (drawn, in_view)
    finally:
        page.close()


def test_titles_and_the_session_list_are_html_built_from_the_answer(dash: Dashboard) -> None:
    """Each chart's title is a heading beside it (plotly draws no title or legend), and the
    closed session list, built when first opened, lists the answer's points newest first
    with their drift flags."""
    devices = wait_for_demo(dash)
    hd = _device(devices, HD)
    el, answer = _trend(dash, hd, "max_rmse.si_mm")
    page = dash.page
    panel = page.locator(".panel", has=el)
    assert panel.locator("h3.trend-title").inner_text() == "Max RMSE SI (mm)"
    assert el.evaluate("e => [e.layout.showlegend, e.layout.title?.text ?? '']") == [False, ""]
    assert el.locator(".legend").count() == 0
    assert el.get_attribute("data-points") == str(
        sum(p["value"] is not None for p in answer["points"])
    )
    assert "drift flagged" in page.locator("#trend-key").inner_text()

    # Built on opening: its rows are the answer's points of the first chart, newest first.
    first = page.locator(".trend-plot").first
    first_answer = dash.api(f"devices/{hd['id']}/trends{first.get_attribute('data-query')}")
    sessions = page.locator("#trend-sessions")
    assert sessions.locator("table").count() == 0
    sessions.locator("summary").click()
    rows = sessions.locator("tbody tr")
    rows.first.wait_for()
    pts = [p for p in first_answer["points"] if p["value"] is not None][::-1]
    assert rows.count() == len(pts) > 0
    links = sessions.locator("tbody tr td:first-child a").evaluate_all(
        "as => as.map(a => a.getAttribute('href'))"
    )
    assert links == [f"#/sessions/{p['session_id']}" for p in pts]
    flags = rows.evaluate_all("rs => rs.map(r => r.dataset.drift)")
    assert flags == [{True: "true", False: "false", None: "null"}[p["drift"]] for p in pts]
    # A second opening does not build it again.
    sessions.locator("summary").click()
    sessions.locator("summary").click()
    assert sessions.locator("table").count() == 1


def test_the_six_charts_are_asked_for_in_one_request(dash: Dashboard) -> None:
    devices = wait_for_demo(dash)
    hd = _device(devices, HD)
    page = dash.context.new_page()
    asked: list[str] = []
    page.on("request", lambda r: asked.append(r.url) if "/api/v1/devices/" in r.url else None)
    try:
        page.goto(f"{dash.server.base_url}/#/devices/{hd['id']}/trends")
        page.wait_for_function(
            "document.querySelectorAll('.trend-plot[data-points]').length === 6", timeout=60_000
        )
        charts = [u for u in asked if "/trends" in u]
        assert len(charts) == 1 and "/trends/batch?" in charts[0], asked
        # Each chart is drawn from the batch's answer for its own metric.
        for el in page.locator(".trend-plot").all():
            answer = dash.api(f"devices/{hd['id']}/trends{el.get_attribute('data-query')}")
            assert el.get_attribute("data-points") == str(
                sum(p["value"] is not None for p in answer["points"])
            )
            assert el.get_attribute("data-drift") == str(
                sum(bool(p["drift"]) for p in answer["points"])
            )
    finally:
        page.close()
