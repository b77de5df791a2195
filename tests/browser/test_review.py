"""Sign-off and the session report in the system Chromium, against ``trackqa serve --demo``.

Two physicists log in with their own tokens (``trackqa user add``, the real CLI on the
server's database). The one who ran a session is refused when approving it; the other
approves it, the overview's Unreviewed queue lets it go, a comment is appended after
the lock, the report downloads as a PDF whose text and images are read back, and the
print style shows the record without the controls and with the 3D plot as an image.
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
from pypdf import PdfReader

from tests.browser.conftest import SCREENSHOTS, Server, _trackqa, show_3d

pytestmark = pytest.mark.browser


@dataclass
class User:
    name: str
    context: object
    page: object

    def api(self, method: str, path: str, **kw: object) -> dict:
        r = getattr(self.context.request, method)(f"{self.base}/api/v1/{path}", **kw)
        assert r.ok, f"{method} {path}: HTTP {r.status} {r.text()[:300]}"
        return r.json()

    @property
    def base(self) -> str:
        return self.page.url.split("/#")[0].split("/?")[0].rstrip("/")


def _login(browser: object, server: Server, name: str, role: str) -> User:
    out = subprocess.run(
        [*_trackqa(), "user", "add", name, "--role", role, "--db", server.db_url],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    token = out.stdout.strip().splitlines()[-1]
    context = browser.new_context(viewport={"width": 1280, "height": 900}, accept_downloads=True)
    page = context.new_page()
    page.set_default_timeout(30_000)
    page.goto(f"{server.base_url}/?token={token}")
    page.wait_for_selector("#who:not(:empty)")
    assert page.locator("#who").inner_text().startswith(f"{name} · {role}")
    return User(name, context, page)


@pytest.fixture(scope="module")
def people(server: Server, browser: object) -> Iterator[tuple[User, User]]:
    users = (_login(browser, server, "dr-runner", "physicist"),
             _login(browser, server, "dr-second", "physicist"))  # fmt: skip
    try:
        yield users
    finally:
        for u in users:
            u.context.close()


def _wait_demo(server: Server) -> None:
    deadline = time.monotonic() + 240
    while not any("demo data ready" in line for line in server.output):
        assert time.monotonic() < deadline, "the demo backfill did not finish"
        time.sleep(0.5)


@pytest.fixture(scope="module")
def session_by_runner(people: tuple[User, User], server: Server) -> int:
    """A daily-quick session that dr-runner starts, run to completion."""
    runner, _ = people
    _wait_demo(server)
    devices = runner.api("get", "devices")["items"]
    phantom = runner.api("get", "phantoms")["items"][0]
    sess = runner.api("post", "sessions", data={
        "device_id": devices[0]["id"], "phantom_id": phantom["id"], "protocol": "daily-quick",
    })  # fmt: skip
    deadline = time.monotonic() + 120
    while (s := runner.api("get", f"sessions/{sess['id']}"))["status"] != "completed":
        assert s["status"] in ("queued", "running", "analyzing"), s["failure_reason"]
        assert time.monotonic() < deadline, f"session {sess['id']} did not finish: {s}"
        time.sleep(0.5)
    assert s["requested_by_name"] == "dr-runner" and s["review"] == "unreviewed"
    return int(sess["id"])


def test_sign_off_refuses_your_own_session_and_takes_a_second_physicist(
    people: tuple[User, User], session_by_runner: int
) -> None:
    runner, second = people
    sid = session_by_runner
    # The overview's queue holds the new result.
    runner.page.goto(f"{runner.base}/#/")
    runner.page.wait_for_selector(f"#review-queue li[data-session-id='{sid}']")
    total = int(runner.page.locator("#review-queue").get_attribute("data-total"))
    assert total == runner.api("get", "sessions?review=unreviewed&limit=1")["total"] >= 1

    # The runner may not approve their own session: the page says why, nothing changes.
    page = runner.page
    page.goto(f"{runner.base}/#/sessions/{sid}")
    page.wait_for_selector("#review[data-review='unreviewed']")
    assert "Unreviewed" in page.locator("#review h2").inner_text()
    page.fill("#review-comment", "all fine")
    page.click("#review-approve")
    err = page.locator("#review-out .error")
    err.wait_for()
    assert "may approve own" in err.inner_text() and "HTTP 403" in err.inner_text()
    assert page.locator("#review-approve").is_enabled()
    assert runner.api("get", f"sessions/{sid}")["review"] == "unreviewed"
    assert runner.api("get", f"sessions/{sid}/reviews") == []

    # A rejection without a reason is refused, with the server's words.
    page2 = second.page
    page2.goto(f"{second.base}/#/sessions/{sid}")
    page2.wait_for_selector("#review[data-review='unreviewed']")
    page2.click("#review-reject")
    page2.locator("#review-out .error:has-text('rejection needs')").wait_for()

    # The second physicist approves; the page shows the lock and no sign-off buttons.
    page2.fill("#review-comment", "checked: within srs")
    page2.click("#review-approve")
    page2.wait_for_selector("#review[data-review='approved']")
    signed = page2.locator("#review-signed").inner_text()
    assert "Approved by dr-second" in signed and "locked" in signed
    assert page2.locator("#review-approve").count() == 0
    assert "checked: within srs" in page2.locator("#review-records").inner_text()
    assert "null" not in page2.locator("#review").inner_text()
    s = second.api("get", f"sessions/{sid}")
    assert s["review"] == "approved" and s["reviewed_by_name"] == "dr-second"
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    page2.locator("#review").screenshot(path=str(SCREENSHOTS / "review-approved.png"))

    # After the lock a comment is appended, and the sign-off stays as it was.
    page2.fill("#comment-text", "marker cleaned afterwards")
    page2.click("#comment-add")
    page2.wait_for_selector("#review-records li[data-decision='comment']")
    records = second.api("get", f"sessions/{sid}/reviews")
    assert [(r["decision"], r["user_name"], r["comment"]) for r in records] == [
        ("approve", "dr-second", "checked: within srs"),
        ("comment", "dr-second", "marker cleaned afterwards"),
    ]
    # The queue no longer lists it.
    page.goto(f"{runner.base}/#/")
    page.wait_for_selector("#review-queue h2")
    assert page.locator(f"#review-queue li[data-session-id='{sid}']").count() == 0


def test_the_report_downloads_and_holds_the_sign_off(
    people: tuple[User, User], session_by_runner: int, tmp_path
) -> None:
    _, second = people
    sid = session_by_runner
    page = second.page
    page.goto(f"{second.base}/#/sessions/{sid}")
    page.wait_for_selector("#report-pdf")
    with page.expect_download() as info:
        page.click("#report-pdf")
    download = info.value
    assert download.suggested_filename == f"session-{sid}-report.pdf"
    path = tmp_path / "report.pdf"
    download.save_as(path)
    reader = PdfReader(path)
    text = "\n".join(p.extract_text() for p in reader.pages)
    s = second.api("get", f"sessions/{sid}")
    device = second.api("get", f"devices/{s['device_id']}")
    result = second.api("get", f"sessions/{sid}/result")
    for want in (f"session {sid}", device["name"], "daily-quick", "Approved by dr-second",
                 "checked: within srs", "marker cleaned afterwards",
                 f"{result['calibration']['lever_arm_mm']:.2f} mm"):  # fmt: skip
        assert want in text, want
    states = {p["angular_state"] for p in result["evaluation"]["poses"]}
    assert sum(len(p.images) for p in reader.pages) == len(states) > 1


def test_printing_the_result_page_shows_the_record_not_the_controls(
    people: tuple[User, User], session_by_runner: int, tmp_path
) -> None:
    _, second = people
    page = second.page
    page.goto(f"{second.base}/#/sessions/{session_by_runner}")
    # Selectors, not wait_for_function: the page's CSP forbids the eval that polling needs.
    show_3d(page)
    # The paper copy of the 3D plot is taken when printing starts, not with every draw.
    assert page.locator("#plot3d-print").count() == 0
    page.evaluate("() => window.dispatchEvent(new Event('beforeprint'))")
    page.wait_for_selector("#plot3d-print[src^='data:image/png']", state="attached")
    assert page.locator("#plot3d-unprinted").count() == 0
    page.emulate_media(media="print")
    try:
        img = page.locator("#plot3d-print")
        assert img.is_visible()
        assert img.evaluate("i => i.complete && i.naturalWidth") > 300
        for hidden in ("header.top", "#downloads", "#state-tabs", "#plot3d", "#comment-add"):
            assert not page.locator(hidden).first.is_visible(), hidden
        assert page.locator("#verdict").is_visible() and page.locator("#rmse-table").is_visible()
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SCREENSHOTS / "session-print.png"), full_page=True)
        # Chromium's own print to PDF: the navigation is not in it, the plot image is.
        pdf = tmp_path / "print.pdf"
        page.pdf(path=str(pdf))
        reader = PdfReader(pdf)
        text = "\n".join(p.extract_text() for p in reader.pages)
        assert "Run daily QA" not in text and "Reanalyze" not in text
        assert "Approved by dr-second" in text and "Table I" in text
        assert sum(len(p.images) for p in reader.pages) >= 1
    finally:
        page.emulate_media(media="screen")
