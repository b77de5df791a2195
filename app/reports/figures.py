"""Interactive figures of one analysed session, with the plotly Python package.

The paper's Fig. 5 kind (intended against measured positions in 3D, one figure per
angular state, errors magnified so they can be seen) and Fig. 6 kind (each evaluation
pose's error per axis against the profile's tolerance and action levels). They read a
plain result document, like the PDF report, so a notebook (``TrackingQA.plot()``) and any
other caller draw the same thing. plotly is imported here, when a figure is made.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from app.core.vocab import ROTATION_AXES, TRANSLATION_AXES

if TYPE_CHECKING:
    from plotly.graph_objects import Figure

#: How much the 3D figures magnify the errors (as the dashboard and the PDF do).
MAGNIFICATION = 20.0
_LABEL = {"lr_mm": "LR", "si_mm": "SI", "ap_mm": "AP", "pitch_deg": "pitch",
          "roll_deg": "roll", "yaw_deg": "yaw"}  # fmt: skip
_COLOUR = {"lr_mm": "#1f6feb", "si_mm": "#1a7f37", "ap_mm": "#8250df",
           "pitch_deg": "#1f6feb", "roll_deg": "#1a7f37", "yaw_deg": "#8250df"}  # fmt: skip


def plot_text(value: Any) -> str:
    """``value`` as text Plotly shows as written: it parses a subset of HTML in labels and
    hover text, and pose ids come from uploaded files."""
    return str(value).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def analysis_figures(
    document: dict[str, Any], magnification: float = MAGNIFICATION
) -> list[Figure]:
    """One 3D figure per angular state (Fig. 5 kind), then the error chart (Fig. 6 kind)."""
    poses = (document.get("evaluation") or {}).get("poses") or []
    states: list[str] = []
    for p in poses:
        s = p.get("angular_state") or "none"
        if s not in states:
            states.append(s)
    figs = [positions_figure(poses, s, magnification) for s in states]
    figs.append(errors_figure(poses, document.get("profile") or {}))
    return figs


def positions_figure(poses: list[dict[str, Any]], state: str, magnification: float) -> Figure:
    """Intended positions (×) and measured ones with the error × ``magnification`` (o)."""
    import plotly.graph_objects as go

    mine = [p for p in poses if (p.get("angular_state") or "none") == state]
    tracked = [
        p for p in mine if p.get("tracked") and (p.get("error") or {}).get("lr_mm") is not None
    ]
    lost = [p for p in mine if p not in tracked]
    k = float(magnification)

    def coords(ps: list[dict[str, Any]], scale: float) -> dict[str, list[float]]:
        out: dict[str, list[float]] = {"x": [], "y": [], "z": []}
        for p in ps:
            for c, a in zip("xyz", TRANSLATION_AXES, strict=True):
                out[c].append(p["intended"][a] + scale * ((p.get("error") or {}).get(a) or 0.0))
        return out

    def hover(p: dict[str, Any]) -> str:
        e = p.get("error") or {}
        err = " ".join(f"{_LABEL[a]} {e[a]:+.3f}" for a in TRANSLATION_AXES if e.get(a) is not None)
        return f"{plot_text(p['pose_id'])}<br>error (mm): {err or 'not tracked'}"

    def markers(points: list[dict[str, Any]], scale: float, name: str, **marker: Any) -> Any:
        return go.Scatter3d(
            **coords(points, scale),
            mode="markers",
            name=name,
            marker=marker,
            text=[hover(p) for p in points],
            hoverinfo="text",
        )

    fig = go.Figure()
    fig.add_trace(markers(mine, 0.0, "intended", symbol="x", size=4, color="#24292f"))
    if tracked:
        measured = f"measured, errors × {k:g}"
        fig.add_trace(markers(tracked, k, measured, symbol="circle-open", size=5, color="#1f6feb"))
        seg: dict[str, list[float | None]] = {"x": [], "y": [], "z": []}
        a0, a1 = coords(tracked, 0.0), coords(tracked, k)
        for i in range(len(tracked)):
            for c in "xyz":
                seg[c] += [a0[c][i], a1[c][i], None]
        fig.add_trace(
            go.Scatter3d(
                **seg,
                mode="lines",
                name="error",
                hoverinfo="skip",
                line={"color": "#cf222e", "width": 3},
            )
        )
    if lost:
        fig.add_trace(markers(lost, 0.0, "untracked", symbol="diamond", size=5, color="#cf222e"))
    fig.update_layout(
        title=f"Intended vs measured positions · {plot_text(state)} · errors × {k:g}",
        scene={"xaxis_title": "LR (mm)", "yaxis_title": "SI (mm)", "zaxis_title": "AP (mm)"},
    )
    return fig


def errors_figure(poses: list[dict[str, Any]], profile: dict[str, Any]) -> Figure:
    """Each evaluation pose's mean error per axis (top: mm, bottom: degrees), with the
    profile's tolerance and action levels as dashed and solid lines."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    fig = make_subplots(
        rows=2,
        cols=1,
        shared_xaxes=True,
        vertical_spacing=0.08,
        subplot_titles=("Translation error (mm)", "Rotation error (°)"),
    )
    ids = [plot_text(p["pose_id"]) for p in poses]
    for row, axes, unit in ((1, TRANSLATION_AXES, "mm"), (2, ROTATION_AXES, "deg")):
        for a in axes:
            ys = [(p.get("error") or {}).get(a) for p in poses]
            fig.add_trace(
                go.Scatter(
                    x=ids,
                    y=ys,
                    mode="markers",
                    name=_LABEL[a],
                    marker={"color": _COLOUR[a], "size": 7},
                    legendgroup=unit,
                ),
                row=row,
                col=1,
            )
        for level, dash in (("tolerance", "dash"), ("action", "solid")):
            v = profile.get(f"{'translation' if unit == 'mm' else 'rotation'}_{level}_{unit}")
            if isinstance(v, int | float):
                for sign in (1, -1):
                    fig.add_hline(
                        y=sign * v,
                        line={
                            "dash": dash,
                            "color": "#bf8700" if level == "tolerance" else "#cf222e",
                            "width": 1,
                        },
                        row=row,
                        col=1,
                    )
    fig.update_layout(title="Errors per evaluation pose", height=600)
    return fig
