"""Page benchmark: each dashboard page's first load, cold cache, in the system Chromium.

A real ``trackqa serve --demo`` process on a free local port; Playwright drives Debian's
Chromium and measures through a Chrome DevTools Protocol session (``Network.*`` events):

* **time**: from navigation start until the page is usable, read as the page's
  ``performance.now()`` in the first animation frame where it is: its content is shown (its
  own marker element, and no "Loading…") and every plot that is in the first screen
  (1280 × 800) is drawn; on the trends page, whose plots are its content, its first plot
  too. A plot counts as drawn once plotly.js (or the overview's sparkline) has put its SVG
  in it, or a sentence in words such as "no data"; a placeholder waiting to draw
  (``.plot-pending``) does not count. Plots below the first screen may still be drawing
  then (the pages draw them in turn, when the browser is idle, or when they come into
  view);
* **session, 3D drawn**: the session page's 3D plot (WebGL) is below its first screen and
  drawn when it comes into view, so it is measured on its own: as soon as the first screen
  is usable the benchmark scrolls the plot into view, as a reader would, and this row's time
  is from navigation start until the plot is drawn (``#plot3d[data-drawn]``); "+N ms" is
  the wait after the scroll. The 3D plot's PNG copy for printing is made only when printing
  starts, so no load waits for it;
* **bytes**: the sum of ``encodedDataLength`` over every response of the load (until the
  network is idle, the gl3d bundle fetched after the session page's first screen included),
  i.e. what crossed the wire, headers included;
* **requests**, and whether plotly.js was among them.

The browser cache is cleared and disabled over CDP before each load. Chromium runs with
``--disable-gpu``, so WebGL (the session page's 3D plot) is drawn by its software
renderer: that plot's cost here is CPU time, and more than on a workstation with a GPU.
Each page is loaded ``REPEATS`` times and the median is shown. The baseline of the same
run is the same load with ``Accept-Encoding: identity`` (no compression), so the ratios
say what compression buys; the goal is a first load under 1 s on localhost.
"""

from __future__ import annotations

import re
import shutil
import statistics
import subprocess
import tempfile
from pathlib import Path
from typing import Any

from tests.live_servers import (
    CHROMIUM,
    CHROMIUM_ARGS,
    chromium_missing,
    demo_server,
    trackqa_command,
)

REPEATS = 3
GOAL_S = 1.0

#: true once the page's content is shown
_SHOWN = "document.querySelector('#main h1') && !document.querySelector('#main .loading')"


#: true once every plot in the first screen is drawn, and with ``first`` the page's first
#: plot too (a plot that says "no data" in words counts as drawn; a placeholder does not)
def _plotted(first: bool) -> str:
    return """(() => {
  const plots = [...document.querySelectorAll('#main .plot, #main .spark')];
  const drawn = (p) => (p.querySelector('svg') || p.textContent.trim())
    && !p.querySelector('.plot-pending');
  const shown = (p) => { const r = p.getBoundingClientRect();
    return r.width > 0 && r.top < window.innerHeight && r.bottom > 0; };
  return %s plots.filter(shown).every(drawn);
})()""" % ("plots.length > 0 && drawn(plots[0]) &&" if first else "")


#: what the session page's 3D row waits for, once #plot3d is scrolled into view
_DRAWN_3D = "document.querySelector('#plot3d[data-drawn] .main-svg')"


def _pages(device: int, session: int) -> dict[str, tuple[str, str, str | None]]:
    """page -> (hash path, JS true once it is usable, JS true once its 3D plot is drawn)."""
    return {
        "sign-in": ("/", "document.querySelector('#token-input')", None),
        "overview": (
            "/",
            f"{_SHOWN} && document.querySelector('#device-cards .card') && {_plotted(True)}",
            None,
        ),
        "run": ("/run", f"{_SHOWN} && document.querySelector('#run-start')", None),
        "import": ("/import", f"{_SHOWN} && document.querySelector('#import-submit')", None),
        "admin": ("/admin", f"{_SHOWN} && document.querySelector('#admin-users table')", None),
        "trends": (f"/devices/{device}/trends", f"{_SHOWN} && {_plotted(True)}", None),
        "session": (
            f"/sessions/{session}",
            f"{_SHOWN} && document.querySelector('#verdict') && "
            f"document.querySelector('#rmse-table') && {_plotted(False)}",
            _DRAWN_3D,
        ),
    }


def _admin_token(db_url: str) -> str:
    done = subprocess.run(
        [*trackqa_command(), "user", "add", "bench-pages", "--role", "admin", "--db", db_url],
        check=True, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    return done.stdout.strip().splitlines()[-1]


def _load(
    context: Any, url: str, shown: str, encoding: str | None, drawn_3d: str | None = None
) -> dict[str, Any]:
    """One cold-cache first load of ``url``, measured over CDP; with ``drawn_3d``, then the
    3D plot scrolled into view and drawn."""
    page = context.new_page()
    cdp = context.new_cdp_session(page)
    cdp.send("Network.enable")
    cdp.send("Network.clearBrowserCache")
    cdp.send("Network.setCacheDisabled", {"cacheDisabled": True})
    if encoding is not None:
        cdp.send("Network.setExtraHTTPHeaders", {"headers": {"Accept-Encoding": encoding}})
    urls: dict[str, str] = {}
    sizes: dict[str, float] = {}
    cdp.on(
        "Network.requestWillBeSent", lambda e: urls.__setitem__(e["requestId"], e["request"]["url"])
    )
    cdp.on(
        "Network.loadingFinished",
        lambda e: sizes.__setitem__(e["requestId"], e["encodedDataLength"]),
    )
    page.goto(url, wait_until="commit")
    handle = page.wait_for_function(f"() => ({shown}) ? performance.now() : false", polling="raf",
                                    timeout=60_000)  # fmt: skip
    ready_ms = float(handle.json_value())
    drawn_ms = None
    if drawn_3d is not None:
        page.locator("#plot3d").scroll_into_view_if_needed()
        handle = page.wait_for_function(f"() => ({drawn_3d}) ? performance.now() : false",
                                        polling="raf", timeout=60_000)  # fmt: skip
        drawn_ms = float(handle.json_value())
    page.wait_for_load_state("networkidle")
    page.close()
    return {
        "time_s": ready_ms / 1000.0,
        "drawn_3d_s": None if drawn_ms is None else drawn_ms / 1000.0,
        "bytes": int(sum(sizes.values())),
        "requests": len(urls),
        "plotly": any("plotly" in u for u in urls.values()),
    }


def _median(runs: list[dict[str, Any]]) -> dict[str, Any]:
    drawn = [r["drawn_3d_s"] for r in runs if r["drawn_3d_s"] is not None]
    after = [r["drawn_3d_s"] - r["time_s"] for r in runs if r["drawn_3d_s"] is not None]
    return {
        "time_s": statistics.median(r["time_s"] for r in runs),
        "drawn_3d_s": statistics.median(drawn) if drawn else None,
        "after_3d_s": statistics.median(after) if after else None,
        "bytes": int(statistics.median(r["bytes"] for r in runs)),
        "requests": max(r["requests"] for r in runs),
        "plotly": any(r["plotly"] for r in runs),
    }


def run() -> dict[str, Any]:
    missing = chromium_missing()
    if missing:
        print(f"   skipped: {missing}")
        return {}
    from playwright.sync_api import sync_playwright

    tmp = Path(tempfile.mkdtemp(prefix="trackqa-bench-pages-"))
    results: dict[str, dict[str, Any]] = {}
    try:
        ready = re.compile("demo data ready")
        with (
            demo_server(tmp, db_name="pages.db", ready=ready, timeout_s=180) as srv,
            sync_playwright() as pw,
        ):
            base = srv.base_url
            token = _admin_token(srv.db_url)
            browser = pw.chromium.launch(
                executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True
            )
            try:
                # The readiness probes are strings evaluated in the page, which the CSP
                # forbids; bypass_csp lets them run and changes nothing that is loaded.
                anon = browser.new_context(viewport={"width": 1280, "height": 800}, bypass_csp=True)
                signed = browser.new_context(
                    viewport={"width": 1280, "height": 800}, bypass_csp=True
                )
                r = signed.request.post(f"{base}/api/v1/auth/login", data={"token": token})
                assert r.ok, r.text()
                listing = signed.request.get(f"{base}/api/v1/sessions?status=completed&limit=1")
                session = listing.json()["items"][0]
                pages = _pages(session["device_id"], session["id"])
                for name, (path, shown, drawn_3d) in pages.items():
                    ctx = anon if name == "sign-in" else signed
                    row = {}
                    for label, enc in (("gzip", None), ("identity", "identity")):
                        url = f"{base}/#{path}"
                        runs = [_load(ctx, url, shown, enc, drawn_3d) for _ in range(REPEATS)]
                        row[label] = _median(runs)
                    results[name] = row
                    if drawn_3d is not None:
                        results[f"{name}, 3D drawn"] = {
                            k: {**v, "time_s": v["drawn_3d_s"]} for k, v in row.items()
                        }
            finally:
                browser.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    print(f"   cold-cache first load, median of {REPEATS}; baseline: the same load uncompressed")
    print(f"   {'page':<18} {'time':>8} {'bytes':>10} {'req':>4} {'plotly':>6}   "
          f"{'uncompressed':>20}   {'time ×':>6} {'bytes ×':>7}  goal {GOAL_S:g} s")  # fmt: skip
    for name, row in results.items():
        g, u = row["gzip"], row["identity"]
        t_ms, t0_ms = g["time_s"] * 1000, u["time_s"] * 1000
        kb, kb0 = g["bytes"] / 1024, u["bytes"] / 1024
        plotly = "yes" if g["plotly"] else "no"
        verdict = "ok" if g["time_s"] < GOAL_S else "SLOW"
        if name.endswith("3D drawn"):  # not a first load: the wait after scrolling to it
            verdict = f"+{g['after_3d_s'] * 1000:.0f} ms after the scroll"
        print(
            f"   {name:<18} {t_ms:>6.0f} ms {kb:>7.0f} kB {g['requests']:>4} {plotly:>6}   "
            f"{t0_ms:>6.0f} ms {kb0:>7.0f} kB   {t_ms / t0_ms:>6.2f} {kb / max(kb0, 1e-9):>7.2f}  "
            f"{verdict}"
        )
    return results


if __name__ == "__main__":
    run()
