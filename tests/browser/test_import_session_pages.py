"""The import page's idempotency key covers every option, and the result page's history,
reanalysis, Table I and 3D plot, in the real Chromium against ``trackqa serve --demo``."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from tests.browser.conftest import Dashboard, _trackqa, show_3d, wait_for_demo

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rec")
    subprocess.run(
        [*_trackqa(), "simulate", "--protocol", "daily-quick", "--out", str(out), "--seed", "21"],
        check=True, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    return out


def _submit(dash: Dashboard, poses: Path, frames: Path) -> None:
    page = dash.page
    page.set_input_files("#import-poses", str(poses))
    page.set_input_files("#import-frames", str(frames))
    page.click("#import-submit")


def _done(dash: Dashboard) -> int:
    done = dash.page.locator("#import-done")
    done.wait_for(timeout=60_000)
    return int(done.get_attribute("data-session-id"))


def _open_import(dash: Dashboard, ready: str) -> object:
    """The import page for the first demo device, once ``ready`` (a selector) is shown."""
    devices = wait_for_demo(dash)
    dash.goto(f"/import?device={devices[0]['id']}")
    dash.page.wait_for_selector(ready)
    return dash.page


def test_an_import_retried_with_a_changed_option_is_a_new_session(
    dash: Dashboard, recording: Path
) -> None:
    page = _open_import(dash, "#import-profile")
    _submit(dash, recording / "poses.csv", recording / "frames.csv")
    first = _done(dash)
    # The same click again: the first session, said so.
    page.click("#import-submit")
    page.wait_for_selector("#import-replayed")
    assert _done(dash) == first
    assert f"Already imported as session {first}" in page.locator("#import-done h2").inner_text()
    # Another profile (and then another method) is another import: a new session each.
    conventional = page.locator("#import-profile option", has_text="conventional").first
    page.select_option("#import-profile", conventional.get_attribute("value"))
    page.click("#import-submit")
    page.wait_for_function(
        f"document.querySelector('#import-done')?.dataset.sessionId !== '{first}'"
    )
    second = _done(dash)
    assert second != first
    assert dash.api(f"sessions/{second}")["profile_name"] == "conventional"
    page.select_option("#import-method", "sequential")
    page.click("#import-submit")
    page.wait_for_function(
        f"!['{first}', '{second}']"
        ".includes(document.querySelector('#import-done')?.dataset.sessionId)"
    )
    third = _done(dash)
    s3 = dash.api(f"sessions/{third}")
    assert s3["analysis_options"]["method"] == "sequential"
    assert len({first, second, third}) == 3


def test_a_failed_import_links_its_session_and_the_time_offset_field(
    dash: Dashboard, recording: Path, tmp_path: Path
) -> None:
    lines = (recording / "frames.csv").read_text().splitlines()
    rows = [r.split(",") for r in lines[1:]]
    shifted = tmp_path / "frames-late.csv"
    shifted.write_text(
        "\n".join([lines[0]] + [",".join([repr(float(r[0]) + 50_000.0), *r[1:]]) for r in rows])
        + "\n"
    )
    page = _open_import(dash, "#import-time-offset")
    _submit(dash, recording / "poses.csv", shifted)
    err = page.locator("#import-result .error")
    err.wait_for(timeout=60_000)
    assert "time_offset_s" in err.inner_text()
    link = page.locator("#import-error-session")
    sid = int(link.get_attribute("href").rsplit("/", 1)[-1])
    assert dash.api(f"sessions/{sid}")["status"] == "failed"
    page.click("#import-error-offset")
    assert page.evaluate("document.activeElement.id") == "import-time-offset"
    page.fill("#import-time-offset", "-50000")
    page.click("#import-submit")
    fixed = _done(dash)
    assert fixed != sid and dash.api(f"sessions/{fixed}")["status"] == "completed"
    # The failed session's page offers no Result JSON and is an error, with raw data.
    dash.goto(f"/sessions/{sid}")
    page.wait_for_selector("#downloads")
    assert page.locator("#downloads a[href$='/result']").count() == 0
    assert page.locator("#downloads a[href$='/frames.csv']").count() == 1


def test_history_reanalysis_and_3d_plot_on_the_result_page(
    dash: Dashboard, recording: Path
) -> None:
    page = _open_import(dash, "#import-method")
    page.select_option("#import-method", "sequential")
    page.fill("#import-time-offset", "0")
    _submit(dash, recording / "poses.csv", recording / "frames.csv")
    sid = _done(dash)
    dash.goto(f"/sessions/{sid}")
    show_3d(page)
    assert page.locator("#result-history tbody tr").count() == 1
    # Magnification: the axes say what it does; below 1 is refused, not drawn.
    title = page.evaluate("document.getElementById('plot3d').layout.scene.xaxis.title.text")
    assert title == "LR (mm; errors ×20)"
    page.fill("#magnify", "0.5")
    page.dispatch_event("#magnify", "change")
    assert page.evaluate("document.getElementById('magnify').validity.valid") is False
    assert page.evaluate("document.getElementById('plot3d').dataset.factor") == "20"
    page.fill("#magnify", "5")
    page.dispatch_event("#magnify", "change")
    page.wait_for_function("document.getElementById('plot3d').dataset.factor === '5'")
    # The camera stays where the user left it when the angular-state tab changes.
    page.evaluate(
        """async () => { const el = document.getElementById('plot3d');
        await window.Plotly.relayout(el, {'scene.camera.eye': {x: 0.3, y: -2.1, z: 0.4}}); }"""
    )
    second = page.locator("#state-tabs button").nth(1).get_attribute("data-state")
    page.click(f"#state-tabs button[data-state='{second}']")
    page.wait_for_function(f"document.getElementById('plot3d').dataset.state === '{second}'")
    page.wait_for_function("document.getElementById('plot3d')._fullLayout?.scene?.camera")
    eye = page.evaluate("document.getElementById('plot3d')._fullLayout.scene.camera.eye")
    assert eye == pytest.approx({"x": 0.3, "y": -2.1, "z": 0.4})
    legend = page.evaluate(
        "document.getElementById('plot3d').data.filter(t => t.showlegend !== false)"
        ".map(t => [t.name, t.mode, t.marker && t.marker.symbol])"
    )
    assert ["intended (×)", "markers", "x"] in legend

    # Reanalysis asks for a reason and a confirmation, with reference and profile.
    page.select_option("#reanalyze-reference", "achieved")
    page.select_option("#reanalyze-method", "joint")
    page.click("#reanalyze")
    assert page.evaluate("document.getElementById('reanalyze-reason').validity.valid") is False
    assert len(dash.api(f"sessions/{sid}/history")) == 1
    page.fill("#reanalyze-reason", "encoder read-back as the reference")
    messages: list[str] = []
    page.once("dialog", lambda d: (messages.append(d.message), d.dismiss()))
    page.click("#reanalyze")
    page.wait_for_function("true")
    assert messages and "reference achieved" in messages[0]
    assert len(dash.api(f"sessions/{sid}/history")) == 1  # dismissed: nothing happened
    page.once("dialog", lambda d: d.accept())
    page.click("#reanalyze")
    page.wait_for_selector("#result-history tbody tr:nth-child(2)", timeout=60_000)
    hist = dash.api(f"sessions/{sid}/history")
    assert [h["is_current"] for h in hist] == [False, True]
    assert hist[1]["reference"] == "achieved" and hist[1]["method"] == "joint"
    assert hist[1]["reason"] == "encoder read-back as the reference"
    shown = page.locator("#result-history tr[data-current='true']")
    assert shown.get_attribute("data-result-id") == str(hist[1]["id"])
    assert "encoder read-back" in shown.inner_text() and "shown here" in shown.inner_text()
