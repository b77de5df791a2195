"""The PDF session report: size and time to render, against the analysis it reports on.

For daily-quick (4 angular states) and paper-2016 (7): the report's bytes and pages,
the time to render it, and that time as a ratio of the analysis time of the same
session measured in the same run (the report should not cost much more than the maths).
The 3D figures dominate; their share is printed too.
"""

from __future__ import annotations

import io
import time

from app.core.protocols import BUILTIN_PROTOCOLS
from app.core.simulator import simulate_session
from app.qa import TrackingQA


def _best(fn, repeat: int = 3) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def run() -> None:
    from app.reports.pdf import ReportContext, pdf_bytes

    pdf_bytes(  # first use: fonts registered, matplotlib imported
        TrackingQA(*_session("daily-quick")).analyze().to_dict(), ReportContext()
    )
    for name in ("daily-quick", "paper-2016"):
        _one(name)


def _one(name: str) -> None:
    from pypdf import PdfReader

    from app.reports.pdf import ReportContext, eval_states, pdf_bytes, plot_png

    poses, frames = _session(name)
    t_analysis = _best(lambda: TrackingQA(poses, frames).analyze(), repeat=2)
    doc = TrackingQA(poses, frames).analyze().to_dict()
    out: list[bytes] = []
    t_pdf = _best(lambda: out.append(pdf_bytes(doc, ReportContext(site="bench"))))
    states = eval_states(doc)
    t_plots = _best(lambda: [plot_png(doc, s, 20.0) for s in states], repeat=2)
    pages = len(PdfReader(io.BytesIO(out[-1])).pages)
    print(
        f"   {name:<12} report {len(out[-1]) / 1e6:.2f} MB, {pages} pages, "
        f"{len(states)} plots: {t_pdf:.2f} s ({t_plots / t_pdf:.0%} in the plots); "
        f"analysis {t_analysis:.2f} s; report/analysis = {t_pdf / t_analysis:.1f}"
    )


def _session(name: str):  # type: ignore[no-untyped-def]
    sim = simulate_session(BUILTIN_PROTOCOLS[name], "polaris-like", seed=2016)
    return sim.poses, sim.frames
