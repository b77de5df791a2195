"""The physics group's day in the system Chromium, against ``trackqa serve --demo``: the run
form uses a device's defaults and shows the expected duration, a reload reconnects to a
running session, the Sessions page finds failed and aborted sessions with filters kept in
the URL, and an overdue schedule is on the overview.

Sessions in the past (a QA done three days ago, a failed import) are written straight
into the server's database with the project's own repository, as a long-running clinic
would have them; everything else goes through the API and the pages.
"""

from __future__ import annotations

import datetime as dt
import re
from collections.abc import Callable, Iterator

import pytest
from playwright.sync_api import Page, expect

from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.models import utcnow
from tests.browser.conftest import Dashboard, wait_for_demo
from tests.db_factories import fake_document

pytestmark = pytest.mark.browser


def _post(d: Dashboard, path: str, body: dict, status: int = 201) -> dict:
    r = d.context.request.post(f"{d.server.base_url}/api/v1/{path}", data=body)
    assert r.status == status, f"POST {path}: HTTP {r.status} {r.text()[:300]}"
    return r.json()


@pytest.fixture(scope="module")
def db(dash: Dashboard) -> Iterator[Database]:
    wait_for_demo(dash)
    database = Database(dash.server.db_url)
    try:
        yield database
    finally:
        database.dispose()


@pytest.fixture(scope="module")
def setup(dash: Dashboard, db: Database) -> dict:
    """Two phantoms (the spare sorts first) and a device whose defaults name the other."""
    spare = _post(dash, "phantoms", {"name": "AAA spare hexapod", "port_url": "sim://"})
    mine = _post(dash, "phantoms", {"name": "room 7 hexapod", "port_url": "sim://"})
    dev = _post(dash, "devices", {
        "name": "Room 7 Polaris", "kind": "ir", "room": "7", "tracker_source": "sim:polaris-like",
        "default_phantom_id": mine["id"], "default_protocol_name": "paper-2016-corners",
        "default_profile_name": "conventional",
    })  # fmt: skip
    return {"device": dev, "phantom": mine, "spare": spare}


def test_the_run_form_uses_the_device_defaults_and_reconnects_after_a_reload(
    dash: Dashboard, setup: dict
) -> None:
    page = dash.page
    dev, mine = setup["device"], setup["phantom"]
    dash.goto(f"/run?device={dev['id']}")
    expect(page.locator("#run-defaults")).to_contain_text("default phantom, protocol, profile")
    assert page.locator("#run-phantom").input_value() == str(mine["id"])
    assert page.locator("#run-protocol").input_value() == "paper-2016-corners"
    assert page.locator("#run-profile").input_value() == "conventional"
    # The expected duration is the server's, for this protocol on this phantom.
    est = dash.api(f"protocols/paper-2016-corners/duration?phantom_id={mine['id']}")
    minutes = int(est["expected_duration_s"] // 60)
    assert 40 <= minutes < 55  # the corners: 168 poses of 15 s
    expect(page.locator("#run-duration")).to_contain_text(f"Expected duration: {minutes} min")
    assert float(page.locator("#run-duration").get_attribute("data-seconds")) == pytest.approx(
        est["expected_duration_s"]
    )
    # Another device without defaults: the form does not keep this one's.
    demo = next(d for d in dash.api("devices")["items"] if d["id"] != dev["id"])
    page.select_option("#run-device", str(demo["id"]))
    expect(page.locator("#run-defaults")).not_to_contain_text("default phantom")
    page.select_option("#run-device", str(dev["id"]))
    expect(page.locator("#run-phantom")).to_have_value(str(mine["id"]))

    page.click("#run-start")
    page.wait_for_url(re.compile(r"#/run\?session=\d+$"))
    sid = int(page.url.rsplit("=", 1)[1])
    s = dash.api(f"sessions/{sid}")
    assert (s["phantom_id"], s["protocol_name"], s["profile_name"]) == (
        mine["id"], "paper-2016-corners", "conventional")  # fmt: skip
    expect(page.locator("#run-progress-text")).to_contain_text("pose")
    # The overview shows the running session, with a link back to its progress.
    dash.goto("/")
    link = page.locator(f".card[data-device-id='{dev['id']}'] a[data-running='{sid}']")
    expect(link).to_be_visible()
    expect(page.locator("#overview-summary [data-summary='running']")).to_be_visible()
    link.click()
    page.wait_for_url(f"**/#/run?session={sid}")
    expect(page.locator("#run-progress-text")).to_contain_text("pose")
    # A reload of the run page reconnects to the live progress of the same session.
    page.reload()
    expect(page.locator("#run-live h2")).to_have_text(f"Session {sid}")
    before = int(page.locator("#run-progress").get_attribute("aria-valuenow"))
    expect(page.locator("#run-progress-text")).to_contain_text("pose")
    page.wait_for_function(
        "n => Number(document.querySelector('#run-progress').getAttribute('aria-valuenow')) > n",
        arg=before,
        timeout=60_000,
    )
    assert page.locator("#run-start").is_disabled()
    page.once("dialog", lambda d: d.accept())  # the abort asks for confirmation
    page.click("#run-abort")
    expect(page.locator("#run-live")).to_contain_text("aborted", timeout=60_000)
    assert dash.api(f"sessions/{sid}")["status"] == "aborted"
    setup["aborted"] = sid


def test_the_sessions_page_finds_failed_and_aborted_sessions(
    dash: Dashboard, setup: dict, db: Database
) -> None:
    dev = setup["device"]
    aborted = setup.get("aborted")
    assert aborted, "the run-form test aborts a session first"
    with db.transaction() as s:
        failed = repo.create_session(
            s, device_id=dev["id"], profile_name="srs", profile_version=1, source="import",
            status="failed", created_at=utcnow() - dt.timedelta(hours=2),
        )  # fmt: skip
        failed.failure_reason = "frames.csv row 12: x_mm is not a number"
        failed_id = failed.id
    page = dash.page
    # From the navigation, then a filter by device.
    dash.goto("/")
    page.click("nav [data-nav='sessions']")
    page.wait_for_selector("#sessions-table")
    page.select_option("#f-device", str(dev["id"]))
    page.wait_for_url(f"**/#/sessions?device={dev['id']}")
    rows = page.locator("#sessions-table tbody tr")
    expect(rows).to_have_count(2)
    assert [r.get_attribute("data-status") for r in rows.all()] == ["aborted", "failed"]
    expect(page.locator(f"tr[data-session-id='{failed_id}']")).to_contain_text("row 12")
    expect(page.locator(f"tr[data-session-id='{aborted}']")).to_contain_text("aborted by")
    # A status filter goes into the URL and survives a reload.
    page.select_option("#f-status", "failed")
    page.wait_for_url(f"**/#/sessions?device={dev['id']}&status=failed")
    expect(rows).to_have_count(1)
    page.reload()
    page.wait_for_selector("#sessions-table")
    assert page.locator("#f-status").input_value() == "failed"
    assert page.locator("#f-device").input_value() == str(dev["id"])
    expect(rows).to_have_count(1)
    assert rows.first.get_attribute("data-session-id") == str(failed_id)
    page.click(f"tr[data-session-id='{failed_id}'] a")
    page.wait_for_url(f"**/#/sessions/{failed_id}")
    expect(page.locator("main h1")).to_have_text(f"Session {failed_id}")
    # A verdict filter that nothing matches says so; clearing brings all back.
    dash.goto(f"/sessions?device={dev['id']}&verdict=action")
    expect(page.locator("#sessions-count")).to_have_text("No sessions match")
    page.click("#f-clear")
    page.wait_for_url("**/#/sessions")
    page.wait_for_selector("#sessions-table")
    assert page.locator("#f-device").input_value() == ""


# The badge colours of app.css: --none-bg (neutral), --tol-bg (tolerance), --act-bg (red).
_NEUTRAL_BG, _TOLERANCE_BG, _RED_BG = (
    "rgb(234, 238, 242)",
    "rgb(255, 248, 197)",
    "rgb(255, 235, 233)",
)


def _badge_look(page: Page, selector: str) -> tuple[str, str]:
    el = page.locator(selector).first
    el.wait_for()
    return el.get_attribute("class") or "", el.evaluate("e => getComputedStyle(e).backgroundColor")


def test_an_aborted_session_is_never_styled_as_a_tolerance(
    dash: Dashboard, setup: dict, db: Database
) -> None:
    """Aborted and interrupted are neutral and failed is red, on the sessions list, the session
    page and the run page; the device's overview card is not a tolerance either."""
    dev, aborted = setup["device"], setup.get("aborted")
    assert aborted, "the run-form test aborts a session first"
    with db.transaction() as s:
        interrupted = repo.create_session(
            s, device_id=dev["id"], profile_name="srs", profile_version=1, source="import",
            status="interrupted", created_at=utcnow() - dt.timedelta(hours=1),
        ).id  # fmt: skip
    # A page of its own: the next test opens "#/" on dash.page, which must then be a load.
    page = dash.context.new_page()

    def goto(path: str) -> None:
        page.goto(f"{dash.server.base_url}/#{path}")

    try:
        _check_session_badges(page, goto, dev, aborted, interrupted)
    finally:
        page.close()


def _check_session_badges(
    page: Page, goto: Callable[[str], None], dev: dict, aborted: int, interrupted: int
) -> None:
    goto(f"/sessions?device={dev['id']}")
    page.wait_for_selector("#sessions-table")
    looks = {}
    for row in page.locator("#sessions-table tbody tr").all():
        status = row.get_attribute("data-status")
        badge = row.locator("[data-session-status]")
        looks[status] = (
            badge.get_attribute("class"),
            badge.evaluate("e => getComputedStyle(e).backgroundColor"),
        )
    assert looks == {
        "aborted": ("status none", _NEUTRAL_BG),
        "interrupted": ("status none", _NEUTRAL_BG),
        "failed": ("status failed", _RED_BG),
    }
    for sid in (aborted, interrupted):
        goto(f"/sessions/{sid}")
        assert _badge_look(page, "main h1 + p [data-session-status]") == (
            "status none",
            _NEUTRAL_BG,
        )
        expect(page.locator("#no-result")).to_have_class("notice")
    # The run page that reopens a finished session (#/run?session=) shows the same badge.
    goto(f"/run?session={aborted}")
    assert _badge_look(page, "#run-live [data-session-status]") == ("status none", _NEUTRAL_BG)
    # The overview: the device's last sessions were aborted, interrupted, failed; it has no
    # QA today, which is "not done today", not a tolerance.
    goto("/")
    card = page.locator(f"#device-cards .card[data-device-id='{dev['id']}']")
    expect(card).to_have_attribute("data-status", "pending")
    cls, bg = _badge_look(page, f"#device-cards .card[data-device-id='{dev['id']}'] .status")
    assert "tolerance" not in (card.get_attribute("class") or "") and bg != _TOLERANCE_BG
    assert (cls, bg) == ("status pending", _NEUTRAL_BG)


def test_an_overdue_schedule_is_on_the_overview(dash: Dashboard, db: Database) -> None:
    dev = _post(dash, "devices", {"name": "Weekly AlignRT", "kind": "surface", "room": "9"})
    sch = _post(dash, f"devices/{dev['id']}/schedules",
                {"name": "Weekly", "kind": "weekly", "window_days": 1})  # fmt: skip
    with db.transaction() as s:  # its last QA was ten days ago, with an ACTION verdict
        sid = repo.create_session(
            s, device_id=dev["id"], profile_name="srs", profile_version=1, source="import",
            status="completed", created_at=utcnow() - dt.timedelta(days=10),
        ).id  # fmt: skip
        repo.save_result(s, sid, fake_document([0.9, 0.2, 0.2, 0.1, 0.1, 0.1], "action"))
    due = dash.api(f"due?device_id={dev['id']}")
    [item] = due["items"]
    assert (item["schedule_id"], item["status"], item["days_overdue"]) == (sch["id"], "overdue", 2)
    summary = dash.api("overview")["summary"]
    assert summary["overdue"] >= 1

    page = dash.page
    dash.goto("/")
    card = page.locator(f".card[data-device-id='{dev['id']}']")
    expect(card).to_have_attribute("data-status", "overdue")
    assert card.get_attribute("data-due") == "overdue"
    assert "Overdue" in card.locator(".status-slot .status").inner_text()
    expect(card.locator(".due")).to_have_text(f"Weekly: overdue since {item['window_end']}")
    # The last verdict is there although this week's QA is not done.
    expect(card.locator("[data-last-verdict='action']")).to_have_text("(action)")
    expect(card.locator(f"a[href='#/sessions/{sid}']")).to_be_visible()
    line = page.locator("#overview-summary")
    expect(line.locator("[data-summary='overdue']")).to_have_text(f"{summary['overdue']} overdue")
    expect(line.locator("[data-summary='action']")).to_have_text(f"{summary['action']} action")
    expect(line.locator("[data-summary='unreviewed']")).to_have_text(
        f"{summary['unreviewed']} unreviewed"
    )
    assert re.fullmatch(r"\d+ overdue( · \d+ [a-z ]+)* · \d+ unreviewed", line.inner_text())
    dash.shot("overview-overdue")


def test_schedules_and_defaults_are_edited_on_the_device_page(dash: Dashboard, setup: dict) -> None:
    dev = next(d for d in dash.api("devices")["items"] if d["name"] == "Weekly AlignRT")
    [sch] = dash.api(f"devices/{dev['id']}/schedules")
    page = dash.page
    dash.goto("/")
    page.click(f".card[data-device-id='{dev['id']}'] a.schedules-link")
    page.wait_for_url(f"**/#/devices/{dev['id']}/schedules")
    row = page.locator(f"tr[data-schedule-id='{sch['id']}']")
    expect(row.locator(".status[data-status='overdue']")).to_have_text("◷overdue")
    # A wider window: the same QA is now due, not overdue.
    row.locator(".s-window").fill("5")
    row.locator(".s-save").click()
    expect(row.locator(".status[data-status='pending']")).to_have_text("○due")
    assert dash.api(f"schedules/{sch['id']}")["window_days"] == 5
    assert dash.api(f"due?device_id={dev['id']}")["items"][0]["status"] == "due"
    # A bad value is refused with the server's words, and nothing is added.
    new = page.locator("tr[data-schedule-id='new']")
    new.locator(".s-kind").select_option("interval")
    new.locator(".s-every").fill("400")
    new.locator(".s-add").click()
    expect(new.locator(".error")).to_contain_text("every_n_days")
    assert len(dash.api(f"devices/{dev['id']}/schedules")) == 1
    new.locator(".s-every").fill("14")
    new.locator(".s-add").click()
    expect(page.locator("#device-schedules tbody tr")).to_have_count(3)
    kinds = [(s["kind"], s["every_n_days"]) for s in dash.api(f"devices/{dev['id']}/schedules")]
    assert kinds == [("weekly", None), ("interval", 14)]
    # The run-form defaults, saved here, are what the run form then proposes.
    page.select_option("#def-phantom", str(setup["phantom"]["id"]))
    page.select_option("#def-profile", "conventional")
    page.click("#def-save")
    expect(page.locator("#def-saved")).to_be_visible()
    got = dash.api(f"devices/{dev['id']}")
    assert (got["default_phantom_id"], got["default_profile_name"]) == (
        setup["phantom"]["id"], "conventional")  # fmt: skip
    dash.goto(f"/run?device={dev['id']}")
    expect(page.locator("#run-profile")).to_have_value("conventional")
    assert page.locator("#run-phantom").input_value() == str(setup["phantom"]["id"])
