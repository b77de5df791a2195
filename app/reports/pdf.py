"""The session report as a PDF: identification, verdict, sign-off, tables, plots, hashes.

Layout is reportlab's platypus (flowing paragraphs and tables, a header and page numbers
on every page). Figures are drawn by matplotlib's Agg renderer in this process, with no
browser and no network, so a report renders the same on a closed hospital server as on a
laptop. Text is set in DejaVu Sans, which matplotlib ships: the report needs δ, σ, ×, °
and the status glyphs, which the PDF base-14 fonts cannot show.

``write_pdf(target, document, context)`` is the one entry point; ``document`` is a result
document (``docs/architecture.md``) and ``context`` what the document does not hold.
Fields added to the document later (``warnings``, ``timing``, ``content_sha256``) are
shown when present.
"""

from __future__ import annotations

import datetime as dt
import io
import json
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from app import __version__
from app.core.vocab import AXES
from app.records import document_sha256

AXIS_LABEL = {
    "lr_mm": "LR mm",
    "si_mm": "SI mm",
    "ap_mm": "AP mm",
    "pitch_deg": "pitch °",
    "roll_deg": "roll °",
    "yaw_deg": "yaw °",
}
STATE_ORDER = ("none", "pitch1", "pitch5", "roll1", "roll5", "yaw1", "yaw5")
STATE_LABEL = {
    "none": "No rotation",
    "pitch1": "Pitch 1°",
    "pitch5": "Pitch 5°",
    "roll1": "Roll 1°",
    "roll5": "Roll 5°",
    "yaw1": "Yaw 1°",
    "yaw5": "Yaw 5°",
}
STATUS_TEXT = {"ok": "✔ OK", "tolerance": "▲ TOLERANCE", "action": "✖ ACTION"}
STATUS_BG = {"ok": "#dafbe1", "tolerance": "#fff8c5", "action": "#ffebe9"}
DEFAULT_MAGNIFICATION = 20.0

_FONT = "TrackQASans"
_FONT_BOLD = "TrackQASans-Bold"
_fonts_lock = threading.Lock()


@dataclass
class Review:
    """A review record as the report shows it."""

    decision: str  # approve | reject | comment
    by: str
    at: dt.datetime
    comment: str = ""
    role: str = ""
    own_work: bool = False


@dataclass
class ReportContext:
    """What the result document does not hold: where, what and who."""

    site: str = ""
    device: str = ""
    device_kind: str = ""
    vendor_model: str = ""
    serial: str = ""
    room: str = ""
    phantom: str = ""
    session_id: int | None = None
    result_id: int | None = None
    session_time: dt.datetime | None = None
    operator: str = ""
    source: str = ""
    conditions: dict[str, Any] = field(default_factory=dict)
    reviews: Sequence[Review] = ()
    magnification: float = DEFAULT_MAGNIFICATION
    generated_at: dt.datetime | None = None


# --------------------------------------------------------------------------- helpers


def _num(v: Any, digits: int = 3) -> str:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return "—"
    return f"{v:.{digits}f}"


def _vec(v: Any, unit: str, digits: int = 3) -> str:
    if not isinstance(v, list | tuple) or not v:
        return "—"
    return "[" + ", ".join(_num(x, digits) for x in v) + f"] {unit}"


def _with_interval(value: Any, interval: Any) -> str:
    if not isinstance(value, int | float):
        return "—"
    if isinstance(interval, list | tuple) and len(interval) == 2:
        return f"{_num(value)} [{_num(interval[0])}, {_num(interval[1])}]"
    return _num(value)


def _when(t: dt.datetime | None) -> str:
    if t is None:
        return "—"
    if t.tzinfo is None:
        t = t.replace(tzinfo=dt.UTC)
    return t.astimezone(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")


def _classify(value: Any, tol: Any, act: Any) -> str | None:
    if not isinstance(value, int | float) or not isinstance(tol, int | float):
        return None
    if isinstance(act, int | float) and value > act:
        return "action"
    return "tolerance" if value > tol else "ok"


def _levels(profile: dict[str, Any], axis: str) -> tuple[Any, Any]:
    if axis.endswith("_mm"):
        return profile.get("translation_tolerance_mm"), profile.get("translation_action_mm")
    return profile.get("rotation_tolerance_deg"), profile.get("rotation_action_deg")


def _warning_text(w: Any) -> str:
    if isinstance(w, str):
        return w
    if isinstance(w, dict):
        msg = w.get("message") or w.get("detail")
        if isinstance(msg, str):
            code = w.get("code")
            return f"{msg} ({code})" if isinstance(code, str) else msg
    return json.dumps(w, sort_keys=True, default=str)


def eval_states(document: dict[str, Any]) -> list[str]:
    poses = (document.get("evaluation") or {}).get("poses") or []
    present = {p.get("angular_state") for p in poses if p.get("angular_state")}
    return [s for s in STATE_ORDER if s in present] + sorted(present - set(STATE_ORDER))


def _register_fonts() -> None:
    from matplotlib import get_data_path
    from reportlab.pdfbase import pdfmetrics
    from reportlab.pdfbase.ttfonts import TTFont

    with _fonts_lock:
        if _FONT in pdfmetrics.getRegisteredFontNames():
            return
        ttf = Path(get_data_path()) / "fonts" / "ttf"
        pdfmetrics.registerFont(TTFont(_FONT, str(ttf / "DejaVuSans.ttf")))
        pdfmetrics.registerFont(TTFont(_FONT_BOLD, str(ttf / "DejaVuSans-Bold.ttf")))
        pdfmetrics.registerFontFamily(_FONT, normal=_FONT, bold=_FONT_BOLD)


# --------------------------------------------------------------------------- figures


def plot_png(document: dict[str, Any], state: str, magnification: float, dpi: int = 120) -> bytes:
    """The intended-vs-measured 3D plot of one angular state, as PNG bytes.

    The dashboard's plot, drawn statically: intended positions (×), measured positions
    with their error magnified (o), the error vectors (red), untracked poses (◆).
    Matplotlib's object API (no pyplot) keeps concurrent renders independent.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    poses = [
        p
        for p in (document.get("evaluation") or {}).get("poses") or []
        if p.get("angular_state") == state
    ]
    k = float(magnification)
    fig = Figure(figsize=(4.2, 3.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")

    def xyz(p: dict[str, Any], scale: float) -> tuple[float, float, float]:
        i, e = p["intended"], p.get("error") or {}
        return tuple(i[a] + scale * (e.get(a) or 0.0) for a in ("lr_mm", "si_mm", "ap_mm"))

    tracked = [
        p for p in poses if p.get("tracked") and (p.get("error") or {}).get("lr_mm") is not None
    ]
    untracked = [p for p in poses if p not in tracked]
    if poses:
        pts = [xyz(p, 0.0) for p in poses]
        ax.scatter(*zip(*pts, strict=True), marker="x", s=36, c="#24292f", label="intended (×)")
    if tracked:
        shown = [xyz(p, k) for p in tracked]
        ax.scatter(
            *zip(*shown, strict=True),
            marker="o",
            s=30,
            facecolors="none",
            edgecolors="#1f6feb",
            label=f"measured (o), errors × {k:g}",
        )
        for p, q in zip(tracked, shown, strict=True):
            a = xyz(p, 0.0)
            ax.plot([a[0], q[0]], [a[1], q[1]], [a[2], q[2]], color="#cf222e", linewidth=1.5)
    if untracked:
        pts = [xyz(p, 0.0) for p in untracked]
        ax.scatter(*zip(*pts, strict=True), marker="D", s=36, c="#cf222e", label="untracked (◆)")
    ax.set_xlabel("LR (mm)")
    ax.set_ylabel("SI (mm)")
    ax.set_zlabel("AP (mm)")
    ax.set_title(f"{STATE_LABEL.get(state, state)} · errors × {k:g}", fontsize=10)
    ax.tick_params(labelsize=7)
    ax.legend(loc="upper left", fontsize=7, frameon=False)
    fig.subplots_adjust(left=0.0, right=0.95, bottom=0.04, top=0.93)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


# --------------------------------------------------------------------------- the document


def write_pdf(
    target: str | Path | IO[bytes], document: dict[str, Any], context: ReportContext | None = None
) -> None:
    """Write the report of ``document`` to ``target`` (a path or a binary file)."""
    from xml.sax.saxutils import escape

    from reportlab.lib import colors
    from reportlab.lib.enums import TA_LEFT
    from reportlab.lib.pagesizes import A4
    from reportlab.lib.styles import ParagraphStyle
    from reportlab.lib.units import mm
    from reportlab.platypus import (
        Image,
        KeepTogether,
        Paragraph,
        SimpleDocTemplate,
        Spacer,
        Table,
        TableStyle,
    )
    from reportlab.platypus.flowables import HRFlowable

    _register_fonts()
    ctx = context or ReportContext()
    doc = document
    generated = ctx.generated_at or dt.datetime.now(dt.UTC)
    digest = document_sha256(doc)

    base = ParagraphStyle("base", fontName=_FONT, fontSize=9, leading=11.5, alignment=TA_LEFT)
    small = ParagraphStyle("small", parent=base, fontSize=7.5, leading=9)
    h1 = ParagraphStyle("h1", parent=base, fontName=_FONT_BOLD, fontSize=15, leading=19)
    h2 = ParagraphStyle(
        "h2",
        parent=base,
        fontName=_FONT_BOLD,
        fontSize=11.5,
        leading=15,
        spaceBefore=8,
        spaceAfter=3,
    )
    big = ParagraphStyle("big", parent=base, fontName=_FONT_BOLD, fontSize=14, leading=18)

    def p(text: str, style: ParagraphStyle = base) -> Paragraph:
        return Paragraph(escape(text), style)

    grid = colors.HexColor("#d0d7de")

    def table(
        rows: list[list[Any]],
        widths: list[float] | None = None,
        header: bool = True,
        size: float = 8,
        extra: list[Any] | None = None,
    ) -> Table:
        t = Table(rows, colWidths=widths, repeatRows=1 if header else 0, hAlign="LEFT")
        style = [
            ("FONTNAME", (0, 0), (-1, -1), _FONT),
            ("FONTSIZE", (0, 0), (-1, -1), size),
            ("LEADING", (0, 0), (-1, -1), size + 2),
            ("GRID", (0, 0), (-1, -1), 0.4, grid),
            ("VALIGN", (0, 0), (-1, -1), "MIDDLE"),
            ("TOPPADDING", (0, 0), (-1, -1), 1.5),
            ("BOTTOMPADDING", (0, 0), (-1, -1), 1.5),
        ]
        if header:
            style += [
                ("FONTNAME", (0, 0), (-1, 0), _FONT_BOLD),
                ("BACKGROUND", (0, 0), (-1, 0), colors.HexColor("#f6f8fa")),
            ]
        t.setStyle(TableStyle(style + (extra or [])))
        return t

    def kv(rows: list[tuple[str, str]]) -> Table:
        cells = [[p(k, small), p(v, small)] for k, v in rows]
        return table(
            cells,
            widths=[45 * mm, 130 * mm],
            header=False,
            extra=[("BACKGROUND", (0, 0), (0, -1), colors.HexColor("#f6f8fa"))],
        )

    story: list[Any] = []
    title = "6DOF tracking QA report" + (
        f" — session {ctx.session_id}" if ctx.session_id is not None else ""
    )
    story.append(p(title, h1))
    story.append(Spacer(1, 3 * mm))

    # --- identification
    proto = doc.get("protocol") or {}
    cal = doc.get("calibration") or {}
    ident = [
        ("Site", ctx.site or "—"),
        (
            "Device",
            " · ".join(x for x in (ctx.device, ctx.device_kind, ctx.vendor_model) if x) or "—",
        ),
        ("Serial number", ctx.serial or "—"),
        ("Room", ctx.room or "—"),
        ("Phantom", ctx.phantom or "—"),
        ("Protocol", f"{proto.get('name')} v{proto.get('version')}" if proto else "—"),
        (
            "Session",
            _when(ctx.session_time)
            + (f" · by {ctx.operator}" if ctx.operator else "")
            + (f" · {ctx.source}" if ctx.source else ""),
        ),
        (
            "Analysis",
            f"method {cal.get('method', '—')} · reference {doc.get('reference', '—')}"
            f" · time offset {_num(doc.get('time_offset_s'))} s",
        ),
    ]
    if ctx.conditions:
        ident.append(
            ("Conditions", ", ".join(f"{k}: {v}" for k, v in sorted(ctx.conditions.items())))
        )
    story.append(kv(ident))

    # --- verdict, reasons, warnings
    verdict = doc.get("verdict") or {}
    status = str(verdict.get("status"))
    story.append(p("Verdict", h2))
    vt = Table(
        [
            [
                Paragraph(escape(STATUS_TEXT.get(status, str(status).upper())), big),
                p(
                    f"Profile {verdict.get('profile')} v{verdict.get('profile_version')} · "
                    f"{verdict.get('n_judged')} poses judged, "
                    f"{verdict.get('n_not_judged')} outside the judged workspace",
                    small,
                ),
            ]
        ],
        colWidths=[50 * mm, 125 * mm],
        hAlign="LEFT",
    )
    vt.setStyle(
        TableStyle(
            [
                ("BACKGROUND", (0, 0), (0, 0), colors.HexColor(STATUS_BG.get(status, "#ffffff"))),
                ("BOX", (0, 0), (-1, -1), 0.6, grid),
                ("VALIGN", (0, 0), (-1, -1), "MIDDLE"),
            ]
        )
    )
    story.append(vt)

    def bullets(title: str, style: str, items: list[str], empty: str) -> None:
        story.append(
            p(title, ParagraphStyle(style, parent=base, fontName=_FONT_BOLD, spaceBefore=4))
        )
        story.extend(p(f"• {t}", small) for t in items)
        if not items:
            story.append(p(empty, small))

    reasons = verdict.get("reasons") or []
    bullets(
        "Reasons", "h3", [r.get("message", "") for r in reasons],
        "Every judged pose is inside the tolerance.",
    )  # fmt: skip
    warnings = doc.get("warnings")
    if isinstance(warnings, list):
        bullets("Warnings", "h3w", [_warning_text(w) for w in warnings], "None.")

    # --- sign-off
    story.append(p("Review and sign-off", h2))
    signs = [r for r in ctx.reviews if r.decision in ("approve", "reject")]
    if signs:
        s0 = signs[0]
        word = "Approved" if s0.decision == "approve" else "Rejected"
        line = f"{word} by {s0.by}" + (f" ({s0.role})" if s0.role else "") + f" at {_when(s0.at)}"
        if s0.own_work:
            line += " — own session, with the self-approval permission"
        story.append(p(line, ParagraphStyle("sign", parent=base, fontName=_FONT_BOLD)))
        if s0.comment:
            story.append(p(f"“{s0.comment}”", small))
    else:
        story.append(
            p(
                "Not reviewed: this result has no sign-off yet.",
                ParagraphStyle("unsigned", parent=base, fontName=_FONT_BOLD),
            )
        )
    notes = [r for r in ctx.reviews if r.decision == "comment"]
    for r in notes:
        story.append(p(f"Comment by {r.by} at {_when(r.at)}: {r.comment}", small))
    story.append(p(f"Result content hash (SHA-256): {digest}", small))

    # --- Table I
    ev = doc.get("evaluation") or {}
    prof = doc.get("profile") or {}
    story.append(p("RMSE per position and axis (Table I)", h2))
    rows: list[list[Any]] = [["Position (mm)", *(f"RMSE {AXIS_LABEL[a]}" for a in AXES), "Poses"]]
    marks: list[Any] = []

    def rmse_cells(values: dict[str, Any], r: int) -> list[str]:
        out = []
        for c, a in enumerate(AXES, start=1):
            st = _classify(values.get(a), *_levels(prof, a))
            v = values.get(a)
            out.append(
                _num(v) + ({"ok": " ✔", "tolerance": " ▲", "action": " ✖"}.get(st or "", ""))
            )
            if st:
                marks.append(("BACKGROUND", (c, r), (c, r), colors.HexColor(STATUS_BG[st])))
        return out

    for i, row in enumerate(ev.get("table_i") or [], start=1):
        n = str(row.get("n_poses", ""))
        if row.get("n_untracked"):
            n += f" ({row['n_untracked']} untracked)"
        rows.append([row.get("label", row.get("group")), *rmse_cells(row.get("rmse") or {}, i), n])
    if ev.get("max_rmse"):
        rows.append(["Maximum", *rmse_cells(ev["max_rmse"], len(rows)), ""])
    story.append(table(rows, extra=[("ALIGN", (1, 1), (-1, -1), "RIGHT"), *marks]))
    if prof:
        story.append(
            p(
                f"Against {prof.get('name')} v{prof.get('version')}: ✔ ≤ "
                f"{prof.get('translation_tolerance_mm')} mm / "
                f"{prof.get('rotation_tolerance_deg')}° · "
                f"▲ tolerance ≤ {prof.get('translation_action_mm')} mm / "
                f"{prof.get('rotation_action_deg')}° · ✖ action above.",
                small,
            )
        )
    untracked = ev.get("untracked") or []
    if untracked:
        story.append(p(f"Not tracked ({len(untracked)}): " + ", ".join(map(str, untracked)), small))

    # --- the 3D plots
    states = eval_states(doc)
    if states:
        story.append(p("Intended vs measured positions", h2))
        imgs = [
            Image(io.BytesIO(plot_png(doc, s, ctx.magnification)), width=86 * mm, height=73.7 * mm)
            for s in states
        ]
        pairs = [
            imgs[i : i + 2] + [""] * (2 - len(imgs[i : i + 2])) for i in range(0, len(imgs), 2)
        ]
        story.append(Table(pairs, colWidths=[88 * mm, 88 * mm], hAlign="LEFT"))
        story.append(
            p(
                f"×: intended position · o: measured position with its error magnified × "
                f"{ctx.magnification:g} (the axes are in mm; the errors are not to scale) · "
                "red: error vector · ◆: not tracked.",
                small,
            )
        )

    # --- calibration
    res = cal.get("residuals") or {}
    u = cal.get("uncertainty") or {}
    story.append(p("Calibration", h2))
    calib = [
        ("Method", str(cal.get("method", "—"))),
        (
            "Poses used",
            ", ".join(f"{k}: {n}" for k, n in (cal.get("n_poses") or {}).items()) or "—",
        ),
        ("Lever arm |δHN|", f"{_num(cal.get('lever_arm_mm'), 2)} mm"),
        (
            "Residual translation RMS / max",
            f"{_num(res.get('translation_rms_mm'))} / {_num(res.get('translation_max_mm'))} mm",
        ),
        (
            "Residual rotation RMS / max",
            f"{_num(res.get('rotation_rms_deg'))} / {_num(res.get('rotation_max_deg'))} °",
        ),
        ("δHN", _vec(cal.get("delta_HN_mm"), "mm")),
        ("δAM", _vec(cal.get("delta_AM_mm"), "mm")),
        ("δBM", _vec(cal.get("delta_BM_mm"), "mm")),
        ("R_HA", " ".join(_vec(r, "", 5) for r in cal.get("R_HA") or []) or "—"),
        ("u(R_HA) (1σ)", _vec(u.get("R_HA_deg"), "°", 4)),
        ("u(δHN) (1σ)", _vec(u.get("delta_HN_mm"), "mm")),
        ("u(δAM) (1σ)", _vec(u.get("delta_AM_mm"), "mm")),
        ("u(R_AM) (1σ)", _vec(u.get("R_AM_deg"), "°", 4)),
        ("Condition number", _num(cal.get("condition_number"), 2)),
    ]
    if cal.get("chi2_per_dof") is not None:
        calib.append(("χ² per degree of freedom", _num(cal.get("chi2_per_dof"), 2)))
    story.append(kv(calib))
    timing = doc.get("timing")
    if isinstance(timing, dict) and timing:
        story.append(p("Timing", h2))
        story.append(kv([(str(k), json.dumps(v, default=str)) for k, v in timing.items()]))

    # --- per-pose table (with the 95 % intervals of the 3D errors, when the result has them)
    poses = ev.get("poses") or []
    story.append(p(f"Evaluation poses ({len(poses)})", h2))
    intervals = any("vector_error_mm" in q for q in poses)
    extra_head = ["|Δ| mm (95 %)", "angle ° (95 %)"] if intervals else []
    prow: list[list[Any]] = [
        ["Pose", "State", "Frames", *(f"Err {AXIS_LABEL[a]}" for a in AXES), *extra_head, "Status"]
    ]
    pmarks: list[Any] = []
    for i, q in enumerate(poses, start=1):
        err = q.get("error") or {}
        st = q.get("status") if q.get("tracked") else "untracked"
        extra_cells = (
            [
                _with_interval(q.get("vector_error_mm"), q.get("vector_error_ci95_mm")),
                _with_interval(q.get("angle_error_deg"), q.get("angle_error_ci95_deg")),
            ]
            if intervals
            else []
        )
        prow.append(
            [
                Paragraph(escape(str(q.get("pose_id"))), small),
                q.get("angular_state") or "",
                f"{q.get('n_frames')}/{q.get('n_expected', q.get('n_total'))}",
                *(_num(err.get(a)) for a in AXES),
                *(Paragraph(escape(c), small) for c in extra_cells),
                {
                    "ok": "✔ ok",
                    "tolerance": "▲ tol.",
                    "action": "✖ action",
                    "untracked": "✖ untracked",
                }.get(st or "", "not judged"),
            ]
        )
        if st in STATUS_BG or st == "untracked":
            bg = STATUS_BG.get(st or "", STATUS_BG["action"])
            pmarks.append(("BACKGROUND", (-1, i), (-1, i), colors.HexColor(bg)))
    widths = (
        [30 * mm, 11 * mm, 12 * mm] + [11 * mm] * 6 + [21 * mm, 21 * mm] + [14 * mm]
        if intervals
        else [38 * mm, 14 * mm, 14 * mm] + [15 * mm] * 6 + [19 * mm]
    )
    story.append(
        table(
            prow,
            widths=widths,
            size=6 if intervals else 6.5,
            extra=[("ALIGN", (2, 1), (-2, -1), "RIGHT"), *pmarks],
        )
    )
    if intervals:
        story.append(
            p(
                "|Δ|: length of the translation error, angle: rotation error angle, each with "
                "its 95 % interval from the frame noise and the calibration's uncertainty.",
                small,
            )
        )

    # --- profile snapshot
    story.append(p("Tolerance profile (snapshot used for this verdict)", h2))
    story.append(
        kv(
            [
                (str(k), json.dumps(v, ensure_ascii=False) if not isinstance(v, str) else v)
                for k, v in prof.items()
            ]
            or [("—", "no profile in this result")]
        )
    )

    # --- software and hashes
    story.append(
        KeepTogether(
            [
                p("Software and integrity", h2),
                kv(
                    [
                        ("Analysed by", f"trackqa {doc.get('software_version', '—')}"),
                        ("Report drawn by", f"trackqa {__version__}"),
                        ("Result schema", str(doc.get("schema", "—"))),
                        ("Rotation convention", str(doc.get("euler_convention", "—"))),
                        ("Result id", str(ctx.result_id) if ctx.result_id is not None else "—"),
                        ("Content hash (SHA-256)", digest),
                        ("Report generated", _when(generated)),
                    ]
                ),
                Spacer(1, 2 * mm),
                HRFlowable(width="100%", color=grid),
            ]
        )
    )

    header = f"{ctx.site + ' · ' if ctx.site else ''}{ctx.device or 'trackqa'}" + (
        f" · session {ctx.session_id}" if ctx.session_id is not None else ""
    )

    def decorate(canvas: Any, d: Any) -> None:
        canvas.saveState()
        canvas.setFont(_FONT, 7)
        canvas.setFillColor(colors.HexColor("#57606a"))
        canvas.drawString(15 * mm, A4[1] - 10 * mm, header)
        canvas.drawRightString(A4[0] - 15 * mm, 8 * mm, f"page {d.page}")
        canvas.drawString(
            15 * mm,
            8 * mm,
            f"sha256 {digest[:16]}… · analysed by trackqa {doc.get('software_version', '')}"
            f" · drawn by trackqa {__version__}",
        )
        canvas.restoreState()

    pdf = SimpleDocTemplate(
        target if not isinstance(target, Path) else str(target),
        pagesize=A4,
        leftMargin=15 * mm,
        rightMargin=15 * mm,
        topMargin=15 * mm,
        bottomMargin=14 * mm,
        title=title,
        author="trackqa",
        subject=f"6DOF tracking QA, result sha256 {digest}",
    )
    pdf.build(story, onFirstPage=decorate, onLaterPages=decorate)


def pdf_bytes(document: dict[str, Any], context: ReportContext | None = None) -> bytes:
    buf = io.BytesIO()
    write_pdf(buf, document, context)
    return buf.getvalue()
