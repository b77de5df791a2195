"""End-to-end: the dashboard in the system Chromium against a real ``trackqa serve --demo``.

The tests of this module share one logged-in page and run in file order: log in, look at
the overview, run a daily QA, read its result, look at trends, import a recording, and
finally check that nothing was fetched from any host but the server.
"""

from __future__ import annotations

import csv
import datetime as dt
import subprocess
from urllib.parse import urlsplit
from zoneinfo import ZoneInfo

import pytest
from playwright.sync_api import expect

from tests.browser.conftest import Dashboard, _trackqa, show_3d, wait_for_demo

pytestmark = pytest.mark.browser

AXES = ("lr_mm", "si_mm", "ap_mm", "pitch_deg", "roll_deg", "yaw_deg")
# The computed background colours of the table cells (css/app.css --ok-bg, --tol-bg, --act-bg).
STATUS_WORD = {
    "ok": "OK",
    "tolerance": "Tolerance",
    "action": "Action",
    "pending": "Not done today",
    "overdue": "Overdue",
}
CELL_BG = {
    "ok": "rgb(218, 251, 225)",
    "tolerance": "rgb(255, 248, 197)",
    "action": "rgb(255, 235, 233)",
}


def _items(x: object) -> list[dict]:
    return x["items"] if isinstance(x, dict) else x  # type: ignore[index,return-value]


def _expected_status(device: dict, newest: dict | None, due: dict) -> str:
    """Today's status by the rule the overview documents: overdue when one of the device's
    schedules is past its due window (the server's due list, ``GET /due``); else the verdict
    of its newest completed session if that ran today, in the clinic's time zone; else
    not done today."""
    if any(x["device_id"] == device["id"] and x["status"] == "overdue" for x in due["items"]):
        return "overdue"
    if newest is not None:
        stamp = newest["finished_at"] or newest["started_at"] or newest["created_at"]
        day = dt.datetime.fromisoformat(stamp).astimezone(ZoneInfo(due["timezone"])).date()
        if day.isoformat() == due["today"]:
            return newest["verdict"]
    return "pending"


def _check_overview(dash: Dashboard, devices: list[dict]) -> None:
    dash.goto("/")
    page = dash.page
    page.wait_for_function(
        "document.querySelectorAll('#device-cards .card').length > 0 && "
        "[...document.querySelectorAll('#device-cards .card')].every(c => c.dataset.status)"
    )
    assert page.locator("#device-cards .card").count() == len(devices)
    due = dash.api("due")
    for dev in devices:
        card = page.locator(f".card[data-device-id='{dev['id']}']")
        assert card.locator("h2").inner_text() == dev["name"]
        listed = _items(dash.api(f"sessions?device_id={dev['id']}&status=completed&limit=1"))
        newest = listed[0] if listed else None
        want = _expected_status(dev, newest, due)
        assert card.get_attribute("data-status") == want, dev["name"]
        # The badge carries a word, not only a colour.
        assert STATUS_WORD[want] in card.locator(".status").inner_text()
        if newest is not None:
            assert card.locator(f"a[href='#/sessions/{newest['id']}']").count() == 1


def _classify(value: float | None, tol: float, act: float) -> str:
    if value is None:
        return "none"
    return "action" if value > act else "tolerance" if value > tol else "ok"


def _check_table_i(page: object, result: dict) -> set[str]:
    """Table I: one row per group plus the maximum; each cell coloured by the profile."""
    prof = result["profile"]
    rows = result["evaluation"]["table_i"]
    page.wait_for_selector("#rmse-table")
    assert (
        page.locator("#rmse-table tbody tr:not([data-group='untracked'])").count() == len(rows) + 1
    )
    seen = set()
    for row in rows:
        for axis in AXES:
            lv = (
                (prof["translation_tolerance_mm"], prof["translation_action_mm"])
                if axis.endswith("_mm")
                else (prof["rotation_tolerance_deg"], prof["rotation_action_deg"])
            )
            want = _classify(row["rmse"][axis], *lv)
            seen.add(want)
            cell = page.locator(f"#rmse-table tr[data-group='{row['group']}'] td").nth(
                AXES.index(axis)
            )
            assert cell.get_attribute("data-status") == want
            if want != "none":
                bg = cell.evaluate("c => getComputedStyle(c).backgroundColor")
                assert bg == CELL_BG[want]
                assert f"{row['rmse'][axis]:.3f}" in cell.inner_text()
    return seen


def test_login_with_the_printed_url_sets_a_cookie_and_hides_the_token(dash: Dashboard) -> None:
    page = dash.page
    assert "token=" not in page.url, "the one-time token must leave the address bar"
    me = dash.api("auth/me")
    assert me["role"] == "admin"
    assert page.locator("#who").inner_text().startswith(f"{me['name']} · admin")
    cookies = dash.context.cookies()
    assert cookies and all(c["httpOnly"] for c in cookies), cookies
    # The one-time token is spent: a second browser presenting it is refused, with a message.
    other = dash.context.browser.new_context()
    try:
        p2 = other.new_page()
        p2.goto(dash.server.login_url)
        err = p2.locator(".error")
        err.wait_for()
        assert "refused" in err.inner_text()
    finally:
        other.close()


def test_overview_lists_every_demo_device_with_a_status(dash: Dashboard) -> None:
    devices = wait_for_demo(dash)
    _check_overview(dash, devices)
    page = dash.page
    # Every card has its line, or says in words that it has none (a device other tests add).
    page.wait_for_function(
        "[...document.querySelectorAll('.spark')].every(s => s.querySelector('svg polyline')"
        " || s.textContent.includes('No trend data'))"
    )
    demo = [d for d in devices if d["name"].endswith("(simulated)")]
    assert page.locator(".spark svg polyline").count() >= len(demo) >= 3
    # The room filter hides the cards of other rooms.
    rooms = sorted({d["room"] for d in devices if d["room"]})
    assert len(rooms) > 1, "the demo devices stand in different rooms"
    page.select_option("#filter-room", rooms[0])
    visible = page.locator("#device-cards .card:visible")
    assert visible.count() == sum(d["room"] == rooms[0] for d in devices)
    page.select_option("#filter-room", "")
    page.select_option("#filter-kind", "ir")
    assert visible.count() == sum(d["kind"] == "ir" for d in devices)
    page.select_option("#filter-kind", "")
    assert visible.count() == len(devices)
    dash.shot("overview-1280")
    dash.shot_wide("overview-1920")


def test_the_overview_loads_with_at_most_three_api_requests(dash: Dashboard) -> None:
    """A fresh load of the overview asks the API for every card at once, not per device."""
    devices = wait_for_demo(dash)
    dash.goto("/")
    page = dash.page
    page.wait_for_load_state("networkidle")
    first = len(dash.requests)
    page.reload()
    # Locators, not a JavaScript predicate: the page's CSP forbids eval.
    expect(page.locator("#device-cards .card[data-status]")).to_have_count(len(devices))
    page.wait_for_load_state("networkidle")
    api = [urlsplit(u).path for u in dash.requests[first:] if "/api/v1/" in urlsplit(u).path]
    # From the reloaded page's first request on (a late answer of the page before may
    # precede it); the app shell's own requests (who is signed in, user names) aside.
    api = api[api.index("/api/v1/auth/me") :]
    page_requests = [p for p in api if p not in ("/api/v1/auth/me", "/api/v1/users")]
    assert page.locator("#device-cards .card").count() == len(devices)
    assert len(devices) >= 3, "the check means little with fewer devices"
    assert 1 <= len(page_requests) <= 3, api
    assert page_requests.count("/api/v1/overview") == 1, api


@pytest.fixture(scope="module")
def finished_session(dash: Dashboard) -> int:
    """Run daily-quick from the form and return the session id the page went to."""
    devices = wait_for_demo(dash)
    dash.goto("/run")
    page = dash.page
    page.wait_for_selector("#run-device")
    page.select_option("#run-device", str(devices[0]["id"]))
    page.select_option("#run-protocol", "daily-quick")
    # the form shows the protocol's predicted uncertainty and time for this tracker
    page.wait_for_function(
        "document.querySelector('#run-predict')?.textContent.includes('lever arm')"
    )
    page.check("#lights-off")
    page.fill("#run-notes", "browser test")
    # Record every value the progress bar takes, from the first event on.
    page.evaluate(
        """() => {
        window.__progress = [];
        new MutationObserver((ms) => { for (const m of ms) {
          if (m.target.id === 'run-progress')
            window.__progress.push(Number(m.target.getAttribute('aria-valuenow')));
        } }).observe(document.body, {subtree: true, attributes: true,
                                     attributeFilter: ['aria-valuenow']});
        }"""
    )
    page.click("#run-start")
    page.wait_for_selector("#run-progress")
    dash.shot("run-progress")
    try:
        page.wait_for_url("**/#/sessions/*", timeout=120_000)
    except Exception:
        dash.shot("run-stuck")
        pytest.fail(
            f"the session did not finish: {page.locator('#run-live').inner_text()}\n"
            f"server output:\n{dash.server.log()}"
        )
    values = page.evaluate("window.__progress")
    sid = int(page.url.rsplit("/", 1)[1])
    page.wait_for_selector("#verdict")
    dash.finished_values = values  # type: ignore[attr-defined]
    return sid


def test_daily_qa_runs_to_completion_with_an_advancing_progress_bar(
    dash: Dashboard, finished_session: int
) -> None:
    values = dash.finished_values  # type: ignore[attr-defined]
    inside = [v for v in values if 0 < v < 100]
    assert len(set(inside)) >= 2, f"progress bar values seen: {values}"
    assert values == sorted(values), f"progress went backwards: {values}"
    s = dash.api(f"sessions/{finished_session}")
    assert s["status"] == "completed"
    assert s["conditions"]["room_lights"] == "off"
    assert s["protocol_name"] == "daily-quick"


def test_overview_shows_the_verdict_of_todays_run(dash: Dashboard, finished_session: int) -> None:
    devices = wait_for_demo(dash)
    s = dash.api(f"sessions/{finished_session}")
    _check_overview(dash, devices)
    card = dash.page.locator(f".card[data-device-id='{s['device_id']}']")
    assert card.get_attribute("data-status") == s["verdict"]


def test_the_3d_plot_is_drawn_when_asked_for_not_in_the_first_screen(
    dash: Dashboard, finished_session: int
) -> None:
    """The first screen is the verdict and Table I; the WebGL plot waits below it until it
    is scrolled to or asked for, then shows the demo session's poses of its first state."""
    page = dash.page
    result = dash.api(f"sessions/{finished_session}/result")
    poses = [p for p in result["evaluation"]["poses"] if p["angular_state"] == "none"]
    tracked = [p for p in poses if p["tracked"]]
    dash.goto(f"/sessions/{finished_session}")
    page.wait_for_selector("#rmse-table")
    page.wait_for_selector("#plot3d .plot-pending")
    assert page.evaluate("document.getElementById('plot-panel').getBoundingClientRect().top") > 800
    page.wait_for_timeout(500)  # time enough to draw by mistake
    assert page.locator("#plot3d[data-drawn]").count() == 0
    assert page.evaluate("document.getElementById('plot3d').data") is None
    page.click("#show-3d")
    page.wait_for_selector("#plot3d[data-drawn='none'] .main-svg")
    top = page.evaluate("document.getElementById('plot-panel').getBoundingClientRect().top")
    assert 0 <= top < 800, "the button brings the plot into view"
    assert page.locator("#plot3d .plot-pending").count() == 0
    traces = page.evaluate(
        "document.getElementById('plot3d').data.map(t => ({type: t.type, n: t.x.length}))"
    )
    assert {t["type"] for t in traces} == {"scatter3d"}
    assert len(traces) == 4 + (1 if len(tracked) < len(poses) else 0), traces
    assert traces[0]["n"] == len(poses) > 0 and traces[1]["n"] == len(tracked)
    assert traces[2]["n"] == 3 * len(tracked)


def test_result_page_draws_the_3d_plot_and_the_coloured_rmse_table(
    dash: Dashboard, finished_session: int
) -> None:
    page = dash.page
    result = dash.api(f"sessions/{finished_session}/result")
    poses = result["evaluation"]["poses"]
    states = list(dict.fromkeys(p["angular_state"] for p in poses))
    dash.goto(f"/sessions/{finished_session}")
    show_3d(page)
    assert page.locator("#state-tabs button").all_inner_texts()[0] == "No rotation"
    # a live run says why each dwell ended (daily-quick: fixed dwells)
    assert {p["dwell_end"] for p in poses} == {"fixed"}
    assert page.locator("#poses td.dwell-end").count() == len(poses)
    assert set(page.locator("#poses td.dwell-end").all_text_contents()) == {"fixed"}
    assert len(states) == page.locator("#state-tabs button").count() > 1
    for state in states:
        page.click(f"#state-tabs button[data-state='{state}']")
        page.wait_for_function(f"document.getElementById('plot3d').dataset.state === '{state}'")
        page.wait_for_function("document.getElementById('plot3d').data")
        in_state = [p for p in poses if p["angular_state"] == state]
        tracked = [p for p in in_state if p["tracked"]]
        # intended (text), measured, error vectors, [untracked], and the legend's × glyph
        expected = 4 + (1 if len(tracked) < len(in_state) else 0)
        traces = page.evaluate(
            "document.getElementById('plot3d').data.map(t => "
            "({name: t.name, n: t.x.length, mode: t.mode, text: t.text,"
            " symbol: t.marker && t.marker.symbol}))"
        )
        assert len(traces) == expected, traces
        assert traces[0]["n"] == len(in_state)
        assert traces[0]["mode"] == "text" and set(traces[0]["text"]) == {"×"}
        assert traces[1]["n"] == len(tracked) and traces[1]["symbol"] == "circle-open"
        assert traces[2]["n"] == 3 * len(tracked)  # one segment and a gap per error vector
        assert traces[-1]["symbol"] == "x" and traces[-1]["name"] == traces[0]["name"]
    # Magnification moves the measured marker to intended + factor × error.
    page.click("#state-tabs button[data-state='none']")
    page.fill("#magnify", "50")
    page.dispatch_event("#magnify", "change")
    page.wait_for_function("document.getElementById('plot3d').data[1].name.includes('×50')")
    p0 = next(p for p in poses if p["angular_state"] == "none" and p["tracked"])
    idx = [p["pose_id"] for p in poses if p["angular_state"] == "none" and p["tracked"]].index(
        p0["pose_id"]
    )
    x_shown = page.evaluate(f"document.getElementById('plot3d').data[1].x[{idx}]")
    assert x_shown == pytest.approx(p0["intended"]["lr_mm"] + 50 * p0["error"]["lr_mm"])

    seen = _check_table_i(page, result)
    assert "ok" in seen
    verdict = page.locator("#verdict")
    assert verdict.get_attribute("data-status") == result["verdict"]["status"]
    assert result["verdict"]["status"].upper() in verdict.locator(".big").inner_text()
    assert page.locator("#verdict-reasons li").count() == len(result["verdict"]["reasons"])
    # The page shows the document's content hash, which is the hash of what it shows.
    from app.records import document_sha256

    assert len(result["content_sha256"]) == 64
    assert result["content_sha256"] == document_sha256(result)
    assert result["content_sha256"] in page.locator("#content-hash").inner_text()
    lever = f"{result['calibration']['lever_arm_mm']:.2f} mm"
    assert lever in page.locator("#calibration").inner_text()
    for link in ("result", "frames.csv", "poses.csv"):
        href = page.locator(f"#downloads a[href$='/{link}']").get_attribute("href")
        r = dash.context.request.get(dash.server.base_url + href)
        assert r.ok, href
    dash.shot("session-result")
    dash.shot_wide("session-result-1920")


def test_a_tolerance_session_has_amber_cells_with_an_icon(dash: Dashboard) -> None:
    """The demo's drifting surface system has sessions judged ``tolerance``."""
    devices = wait_for_demo(dash)
    found = None
    for dev in devices:
        page_ = _items(dash.api(f"sessions?device_id={dev['id']}&status=completed&limit=200"))
        found = found or next((x for x in page_ if x["verdict"] == "tolerance"), None)
    assert found is not None, "the demo history holds no tolerance session"
    dash.goto(f"/sessions/{found['id']}")
    result = dash.api(f"sessions/{found['id']}/result")
    seen = _check_table_i(dash.page, result)
    assert "tolerance" in seen
    cell = dash.page.locator("#rmse-table td[data-status='tolerance']").first
    assert "▲" in cell.inner_text()
    reasons = dash.page.locator("#verdict-reasons li")
    assert reasons.count() == len(result["verdict"]["reasons"]) > 0
    assert result["verdict"]["reasons"][0]["message"] in reasons.first.inner_text()
    dash.shot("session-tolerance")


def test_reanalyze_adds_a_result_and_keeps_the_old_one(
    dash: Dashboard, finished_session: int
) -> None:
    before = dash.api(f"sessions/{finished_session}/results")
    dash.goto(f"/sessions/{finished_session}")
    page = dash.page
    page.wait_for_selector("#reanalyze")
    page.select_option("#reanalyze-method", "sequential")
    page.fill("#reanalyze-reason", "check the sequential method")
    page.once("dialog", lambda d: d.accept())
    page.click("#reanalyze")
    page.wait_for_selector(".notice:has-text('new result')")
    after = dash.api(f"sessions/{finished_session}/results")
    assert len(after) == len(before) + 1
    assert {r["id"] for r in before} < {r["id"] for r in after}
    assert dash.api(f"sessions/{finished_session}/result")["calibration"]["method"] == "sequential"
    page.wait_for_function(
        "document.getElementById('calibration')?.innerText.includes('sequential')"
    )


def test_abort_stops_a_running_session_and_says_so(dash: Dashboard) -> None:
    # A demo device (other test files add devices without a tracker or with busy phantoms).
    devices = [d for d in wait_for_demo(dash) if d["name"].endswith("(simulated)")]
    dash.goto(f"/run?device={devices[-1]['id']}")
    page = dash.page
    page.wait_for_selector("#run-device")
    page.select_option("#run-protocol", "paper-2016")
    page.click("#run-start")
    page.wait_for_function(
        "Number(document.getElementById('run-progress')?.getAttribute('aria-valuenow')) > 0"
    )
    page.once("dialog", lambda d: d.accept())
    page.click("#run-abort")
    page.wait_for_selector("#run-live .status:has-text('aborted')", timeout=60_000)
    # An abort is not a tolerance: the badge is neutral.
    assert page.locator("#run-live .status").get_attribute("class") == "status none"
    sid = int(page.locator("#run-live h2").inner_text().split()[-1])
    s = dash.api(f"sessions/{sid}")
    assert s["status"] == "aborted"
    assert page.locator(f"#run-live a[href='#/sessions/{sid}']").count() == 1
    dash.shot("run-aborted")


def test_a_running_session_page_follows_it_to_its_result(dash: Dashboard) -> None:
    devices = wait_for_demo(dash)
    phantom = _items(dash.api("phantoms"))[0]
    r = dash.context.request.post(
        f"{dash.server.base_url}/api/v1/sessions",
        data={"device_id": devices[1]["id"], "phantom_id": phantom["id"],
              "protocol": "daily-quick", "profile": "srs",
              "conditions": {"room_lights": "on"}},
    )  # fmt: skip
    assert r.status == 202, r.text()
    sid = r.json()["id"]
    dash.goto(f"/sessions/{sid}")
    page = dash.page
    page.wait_for_selector("#run-progress")
    page.wait_for_selector("#verdict", timeout=120_000)
    assert dash.api(f"sessions/{sid}")["status"] == "completed"
    assert page.url.endswith(f"#/sessions/{sid}")


def test_trends_draw_bands_and_points_and_a_click_opens_the_session(dash: Dashboard) -> None:
    devices = wait_for_demo(dash)
    dev = devices[0]
    dash.goto(f"/devices/{dev['id']}/trends")
    page = dash.page
    page.wait_for_function("document.querySelectorAll('.trend-plot[data-points]').length === 6")
    for axis in AXES:
        metric = f"max_rmse.{axis}"
        el = page.locator(f".trend-plot[data-metric='{metric}']")
        answer = dash.api(f"devices/{dev['id']}/trends{el.get_attribute('data-query')}")
        n_points = el.evaluate(
            "e => e.data.filter(t => t.meta === 'points').reduce((s, t) => s + t.x.length, 0)"
        )
        assert n_points == len(answer["points"]) > 0
        shapes = el.evaluate(
            "e => e.layout.shapes.filter(s => s.type === 'rect').map(s => [s.y0, s.y1])"
        )
        assert len(shapes) == 3  # ok, tolerance and action bands
        tol, act = shapes[0][1], shapes[1][1]
        assert (tol, act) == (answer["tolerance"], answer["action"]) or (tol, act) == (
            answer["levels"]["tolerance"],
            answer["levels"]["action"],
        )
        unit = "°" if axis.endswith("_deg") else "mm"
        assert unit in el.evaluate("e => e.layout.yaxis.title.text")
    # Lights off draws the verdict's shape open; verdicts differ by shape and colour.
    groups = page.locator(".trend-plot").first.evaluate(
        "e => e.data.filter(t => t.meta === 'points')"
        ".map(t => [t.name, t.marker.symbol, t.marker.color])"
    )
    shape = {"ok": "circle", "tolerance": "triangle-up", "action": "x"}
    suffix = {"lights on": "", "lights off": "-open", "lights unknown": "-dot"}
    for name, symbol, _ in groups:
        verdict, lights = name.split(" · ")
        assert symbol == shape[verdict] + suffix[lights]
    assert any(n.endswith("lights off") for n, _, _ in groups)
    assert any(n.endswith("lights on") for n, _, _ in groups)
    assert len({c for _, _, c in groups}) == len({n.split(" · ")[0] for n, _, _ in groups})
    dash.shot("trends")
    # Click a real point: Plotly's own pixel mapping of the first point of the first trace.
    el = page.locator(".trend-plot[data-metric='max_rmse.si_mm']")
    sid, px, py = el.evaluate(
        """e => { const fl = e._fullLayout, t = e.data[0];
        return [t.customdata[0],
                fl.xaxis._offset + fl.xaxis.d2p(t.x[0]),
                fl.yaxis._offset + fl.yaxis.d2p(t.y[0])]; }"""
    )
    box = el.bounding_box()
    page.mouse.move(box["x"] + px, box["y"] + py)
    page.mouse.click(box["x"] + px, box["y"] + py)
    page.wait_for_url(f"**/#/sessions/{sid}")
    page.wait_for_selector("#verdict")


def test_import_through_the_form_creates_an_analysed_session(dash: Dashboard, tmp_path) -> None:
    devices = wait_for_demo(dash)
    out = tmp_path / "rec"
    subprocess.run(
        [*_trackqa(), "simulate", "--protocol", "daily-quick", "--out", str(out), "--seed", "3"],
        check=True,
        capture_output=True,
        text=True,
        timeout=120,
    )
    # Lose tracking during one evaluation pose: every frame of its dwell window is invalid.
    lost = "E-iso-pitch1"
    with (out / "poses.csv").open() as f:
        row = next(r for r in csv.DictReader(f) if r["pose_id"] == lost)
    t0, t1 = float(row["t_start_s"]), float(row["t_end_s"])
    with (out / "frames.csv").open() as f:
        frames = list(csv.DictReader(f))
    fields = list(frames[0])
    for fr in frames:
        if t0 - 0.5 <= float(fr["t_s"]) <= t1 + 0.5:
            fr["valid"] = "0"
    with (out / "frames.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(frames)
    dash.goto(f"/import?device={devices[1]['id']}")
    page = dash.page
    page.wait_for_selector("#import-device")
    # A wrong file is refused with the server's one-line message, and nothing is stored.
    before = dash.api(f"sessions?device_id={devices[1]['id']}&limit=1")["total"]
    page.set_input_files("#import-poses", str(out / "poses.csv"))
    page.set_input_files("#import-frames", str(out / "poses.csv"))
    page.click("#import-submit")
    refusal = page.locator("#import-result .error")
    refusal.wait_for()
    assert "poses.csv" in refusal.inner_text() and "422" in refusal.inner_text()
    assert dash.api(f"sessions?device_id={devices[1]['id']}&limit=1")["total"] == before
    page.set_input_files("#import-frames", str(out / "frames.csv"))
    page.click("#import-submit")
    done = page.locator("#import-done")
    done.wait_for(timeout=60_000)
    sid = int(done.get_attribute("data-session-id"))
    s = dash.api(f"sessions/{sid}")
    assert s["device_id"] == devices[1]["id"] and s["source"] == "import"
    result = dash.api(f"sessions/{sid}/result")
    verdict = done.locator(".big")
    assert verdict.get_attribute("data-status") == result["verdict"]["status"]
    assert result["verdict"]["status"].upper() in verdict.inner_text()
    shown = done.locator("#import-max-rmse td").all_inner_texts()
    assert shown == [f"{result['evaluation']['max_rmse'][a]:.3f}" for a in AXES]
    assert result["evaluation"]["untracked"] == [lost]
    assert lost in done.locator(".error").inner_text()
    dash.shot("import")
    page.click("#import-done a")
    page.wait_for_selector("#verdict")
    # The result page flags the pose and draws it as a fourth trace in its angular state.
    assert lost in page.locator("#untracked").inner_text()
    # Table I is not all green: the untracked pose is counted in its row, in red.
    row = page.locator("#rmse-table tr[data-group='iso']")
    assert row.get_attribute("data-untracked") == "1"
    assert row.locator("td[data-status='action']").count() >= 1
    assert lost in page.locator("#rmse-table tr[data-group='untracked']").inner_text()
    # ... and lists the result's warnings (schema 2), the lost pose among them.
    codes = page.locator("#warnings li").evaluate_all("els => els.map(e => e.dataset.code)")
    assert codes == [w["code"] for w in result["warnings"]] and "lost_tracking" in codes
    assert lost in page.locator("#warnings").inner_text()
    page.click("#state-tabs button[data-state='pitch1']")
    page.wait_for_function("document.getElementById('plot3d').dataset.state === 'pitch1'")
    names = page.evaluate("document.getElementById('plot3d').data.map(t => t.name)")
    assert len(names) == 5 and names[3].startswith("untracked"), names
    dash.shot("session-untracked")


def test_api_errors_are_shown_not_blank(dash: Dashboard) -> None:
    dash.goto("/sessions/987654")
    err = dash.page.locator(".error")
    err.wait_for()
    assert "987654" in err.inner_text() and "404" in err.inner_text()


def test_admin_page_lists_the_catalogue(dash: Dashboard) -> None:
    dash.goto("/admin")
    page = dash.page
    page.wait_for_selector("#admin-devices table")
    page.wait_for_selector("#admin-users table")
    devices = _items(dash.api("devices"))
    text = page.locator("#admin-devices").inner_text()
    assert all(d["name"] in text for d in devices)
    assert "srs" in page.locator("#admin-tolerance").inner_text()
    dash.shot("admin")


def test_a_profile_edit_stores_a_new_version(dash: Dashboard) -> None:
    old = dash.api("profiles/conventional")
    dash.goto("/admin")
    page = dash.page
    editor = page.locator("#admin-tolerance details[data-profile='conventional']")
    editor.locator("summary").click()
    form = editor.locator("form")
    form.locator("input[name='translation_tolerance_mm']").fill("0.8")
    form.locator("button[type='submit']").click()
    version_cell = page.locator("#admin-tolerance tr", has_text="conventional").locator("td").nth(1)
    expect(version_cell).to_have_text(str(old["version"] + 1), timeout=30_000)
    assert page.locator("#admin-tolerance .error").count() == 0
    new = dash.api("profiles/conventional")
    assert new["version"] == old["version"] + 1
    assert new["definition"]["translation_tolerance_mm"] == 0.8
    versions = {v["version"]: v for v in dash.api("profiles/conventional/versions")}
    assert versions[old["version"]]["definition"] == old["definition"]  # the old one is untouched


def test_pages_are_keyboard_reachable(dash: Dashboard) -> None:
    dash.goto("/")
    page = dash.page
    page.reload()
    page.wait_for_selector("#device-cards .card")
    page.keyboard.press("Tab")  # the skip link
    assert page.evaluate("document.activeElement.textContent") == "Skip to content"
    page.keyboard.press("Enter")
    assert page.evaluate("document.activeElement.id") == "main"
    assert page.url.endswith("#/")
    page.keyboard.press("Tab")  # into the content: the summary's links, the room filter
    for _ in range(page.locator("#overview-summary a").count()):
        assert page.evaluate("document.activeElement.dataset.summary")
        page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.id") == "filter-room"
    for _ in range(page.locator("#overview-summary a").count()):
        page.keyboard.press("Shift+Tab")
    page.keyboard.press("Shift+Tab")  # back over the header: sign out, then the navigation
    assert page.evaluate("document.activeElement.id") == "sign-out"
    page.keyboard.press("Shift+Tab")
    assert page.evaluate("document.activeElement.getAttribute('href')") == "#/admin"
    page.reload()
    page.wait_for_selector("#device-cards .card")
    for _ in range(3):
        page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.getAttribute('href')") == "#/run"
    page.keyboard.press("Enter")
    page.wait_for_selector("#run-device")
    assert page.evaluate("document.activeElement.id") == "run-device"


def test_a_viewer_signs_in_with_a_token_and_is_refused_with_messages(
    dash: Dashboard, finished_session: int
) -> None:
    made = subprocess.run(
        [*_trackqa(), "user", "add", "vera", "--role", "viewer", "--db", dash.server.db_url],
        check=True,
        capture_output=True,
        text=True,
        timeout=60,
    )
    token = made.stdout.strip().splitlines()[-1]
    context = dash.context.browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        page = context.new_page()
        page.on("request", lambda req: dash.requests.append(req.url))
        page.goto(dash.server.base_url + "/")
        page.fill("#token-input", "not-a-token")
        page.click("#token-submit")
        assert "invalid" in page.locator(".error").inner_text()
        page.fill("#token-input", token)
        page.click("#token-submit")
        expect(page.locator("#who")).to_contain_text("vera · viewer")
        page.goto(f"{dash.server.base_url}/#/sessions/{finished_session}")
        page.wait_for_selector("#verdict")
        assert page.locator("#reanalyze").count() == 0  # physicists only
        page.goto(f"{dash.server.base_url}/#/admin")
        assert "viewer" in page.locator(".error").inner_text()
        page.goto(f"{dash.server.base_url}/#/run")
        refusal = page.locator("#main .error")
        refusal.wait_for()
        assert "operator role" in refusal.inner_text()
        assert page.locator("#run-start").count() == 0  # a viewer is not offered Start
        # Signing out revokes the cookie: the API refuses it afterwards.
        page.click("#sign-out")
        page.wait_for_selector("#token-input")
        assert context.request.get(f"{dash.server.base_url}/api/v1/auth/me").status == 401
    finally:
        context.close()


def test_no_request_leaves_the_server(dash: Dashboard) -> None:
    assert dash.requests, "no requests were recorded"

    # blob: and data: URLs are made in the page (Plotly's images); a blob names its origin.
    def origin(u: str) -> str:
        return urlsplit(u.removeprefix("blob:")).netloc

    foreign = [
        u for u in dash.requests if not u.startswith("data:") and origin(u) != dash.server.netloc
    ]
    assert not foreign, f"requests to other hosts: {foreign[:5]}"
    # plotly.js too comes from the server (the overview's sparklines need none; the result
    # page's 3D plot needs gl3d; test_admin_pages sees the trends page fetch basic).
    assert any(u.endswith("/vendor/plotly-gl3d.min.js") for u in dash.requests)
    # The tests provoke some HTTP errors on purpose (404, 422); the browser logs those. Any
    # other console error or an uncaught exception is a bug of the page.
    http = "Failed to load resource: the server responded with a status of"
    scripted = [e for e in dash.console_errors if not e.startswith(http)]
    assert not scripted, scripted


def test_admin_shows_who_runs_each_phantom_and_when_its_agent_was_heard(dash: Dashboard) -> None:
    dash.goto("/admin")
    page = dash.page
    page.wait_for_selector("#admin-phantoms table")
    form = page.locator("#admin-phantoms form#add-phantom")
    form.locator("input[name='name']").fill("zz-room-agent")
    form.locator("input[name='port_url']").fill("/dev/ttyUSB0")
    form.locator("select[name='attachment']").select_option("agent")
    form.locator("button[type='submit']").click()
    row = page.locator("#admin-phantoms tr", has_text="zz-room-agent")
    expect(row).to_contain_text("room agent", timeout=30_000)
    expect(row).to_contain_text("never")  # no agent has called in yet
    demo = _items(dash.api("phantoms"))[0]
    assert demo["attachment"] == "server"
    demo_row = page.locator("#admin-phantoms tr", has_text=demo["name"])
    assert demo_row.locator("[data-attachment='server']").count() == 1
