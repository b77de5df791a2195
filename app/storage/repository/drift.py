"""Trends with a baseline, control limits and drift flags (``app.core.drift``).

:func:`drift_trend` reads the shown points from the rows of ``repository.trends`` (each
value read by key from ``result_metrics`` or ``result_poses``) and runs the SPC charts
over the device's whole history up to ``until``: an EWMA or a CUSUM at a date depends on
every earlier point, and the baseline is the device's *first* sessions, so neither may
change when the shown date range does. The
points before ``since`` are read by a lighter query (session ids and values only).

The baseline is not stored: it is the first ``baseline_n`` sessions with a value, or the
sessions named in ``baseline_sessions``; both are query parameters of the API, so a
hospital system asking with the same parameters sees the same flags as the chart.
"""

from __future__ import annotations

import datetime as dt
import re
from collections.abc import Iterator, Sequence
from typing import Any

from sqlalchemy import select, true
from sqlalchemy.orm import Session

from app.core.drift import DriftSettings, detect_drift, estimate_baseline
from app.storage.models import AnalysisResult, Device, QASession, ResultPose
from app.storage.repository.base import InvalidError, get
from app.storage.repository.trends import check_metric, trend_rows, with_metric_value

#: Pawlicki et al. (2005) build their limits on 20 or more in-control sessions.
DEFAULT_BASELINE_N = 20
MAX_BASELINE_SESSIONS = 500


def metric_status(value: float | None, tol: float | None, act: float | None) -> str | None:
    """The metric's own status against its levels (as the result page's cells are judged)."""
    if value is None or tol is None or act is None:
        return None
    if value > act:
        return "action"
    if value > tol:
        return "tolerance"
    return "ok"


def drift_trend(
    s: Session,
    device_id: int,
    metric: str,
    *,
    since: dt.datetime | None = None,
    until: dt.datetime | None = None,
    baseline_n: int | None = None,
    baseline_sessions: Sequence[int] | None = None,
    settings: DriftSettings | None = None,
) -> dict[str, Any]:
    """The trend answer: the points of ``repository.trends`` plus ``status``, ``drift``,
    ``drift_rules``, ``in_baseline``, ``ewma``, ``cusum_pos`` and ``cusum_neg`` per point,
    and the top-level ``baseline``, ``control_limits`` and ``drift_settings``.

    The shown points are read from the same rows as ``repository.trends`` but built as
    the answer's dicts directly, and the charts' results are written into them from plain
    lists: a ten-year trend is thousands of points, and per-point objects and numpy
    scalars were most of its time.
    """
    if baseline_sessions:
        if len(baseline_sessions) > MAX_BASELINE_SESSIONS:
            raise InvalidError(f"at most {MAX_BASELINE_SESSIONS} baseline sessions")
        if baseline_n is not None:
            raise InvalidError("give baseline_n or baseline_sessions, not both")
    n_wanted = DEFAULT_BASELINE_N if baseline_n is None else baseline_n
    if not 2 <= n_wanted <= MAX_BASELINE_SESSIONS:
        raise InvalidError(f"baseline_n must be 2 to {MAX_BASELINE_SESSIONS}")
    st = settings or DriftSettings()
    m, unit = check_metric(s, device_id, metric)
    shown = _shown_points(s, device_id, metric, m, unit, since, until)
    # The charts need every earlier value too, but only the value: one light query.
    prior = [] if since is None else _values_before(s, device_id, metric, m, since)
    n_prior = len(prior)
    ids = [sid for sid, _ in prior] + [p["session_id"] for p in shown]
    values: list[float | None] = [v for _, v in prior] + [p["value"] for p in shown]
    valued = [i for i, v in enumerate(values) if v is not None]

    if baseline_sessions:
        chosen = set(baseline_sessions)
        base_idx = [i for i in valued if ids[i] in chosen]
        missing = chosen - {ids[i] for i in base_idx}
        if missing:
            raise InvalidError(
                "baseline sessions without a value of this metric for this device: "
                + ", ".join(str(x) for x in sorted(missing)[:20])
            )
        kind = "sessions"
    else:
        base_idx = valued[:n_wanted]
        kind = "first_n"
    ends = _times(s, shown, n_prior, [i for i in base_idx[:1] + base_idx[-1:]], ids)

    baseline: dict[str, Any] = {
        "kind": kind,
        "n_requested": len(baseline_sessions) if baseline_sessions else n_wanted,
        "n": len(base_idx),
        "session_ids": [ids[i] for i in base_idx],
        "from": ends[0] if ends else None,
        "to": ends[-1] if ends else None,
        "mean": None,
        "sigma": None,
        # The first-N baseline is usable once it is full; chosen sessions once there are two.
        "complete": len(base_idx) >= (2 if baseline_sessions else n_wanted),
    }
    control_limits: dict[str, float] | None = None
    if baseline["complete"]:
        b = estimate_baseline(_numbers(values, base_idx))
        baseline.update(mean=b.mean, sigma=b.sigma)
        # Phase II: the charts watch the points after the baseline, starting from its
        # centre; the baseline's own points are in control by definition.
        last = base_idx[-1]
        watched = [i for i in valued if i > last]
        result = detect_drift(_numbers(values, watched), b, st)
        control_limits = result.control_limits()
        for i in base_idx:
            if i >= n_prior:
                shown[i - n_prior]["drift"] = False
        first_shown = next((j for j, i in enumerate(watched) if i >= n_prior), len(watched))
        cut = slice(first_shown, None)
        for i, drift, z, cp, cn, she, ew, cu in zip(
            watched[cut],
            result.drift[cut].tolist(),
            result.ewma[cut].tolist(),
            result.cusum_pos[cut].tolist(),
            result.cusum_neg[cut].tolist(),
            result.shewhart[cut].tolist(),
            result.ewma_signal[cut].tolist(),
            result.cusum_signal[cut].tolist(),
            strict=True,
        ):
            p = shown[i - n_prior]
            p["drift"] = drift
            p["ewma"] = z
            p["cusum_pos"] = cp
            p["cusum_neg"] = cn
            if drift:
                p["drift_rules"] = [
                    name for name, hit in (("shewhart", she), ("ewma", ew), ("cusum", cu)) if hit
                ]
    for i in base_idx:
        if i >= n_prior:
            shown[i - n_prior]["in_baseline"] = True

    newest = shown[-1] if shown else None
    flagged = next((p["session_id"] for p in shown if p["drift"]), None)
    return {
        "device_id": device_id,
        "metric": metric,
        "unit": unit,
        "tolerance": newest["tolerance"] if newest else None,
        "action": newest["action"] if newest else None,
        "profile": newest["profile"] if newest else None,
        "points": shown,
        "baseline": baseline,
        "control_limits": control_limits,
        "drift_settings": {
            "ewma_lambda": st.ewma_lambda,
            "ewma_width": st.ewma_width,
            "cusum_k": st.cusum_k,
            "cusum_h": st.cusum_h,
            "shewhart_width": st.shewhart_width,
        },
        "first_drift_session_id": flagged,
        "n_drift": sum(1 for p in shown if p["drift"]),
    }


def _shown_points(
    s: Session,
    device_id: int,
    metric: str,
    m: re.Match[str],
    unit: str | None,
    since: dt.datetime | None,
    until: dt.datetime | None,
) -> list[dict[str, Any]]:
    """The points of ``repository.trends(...).to_dict()`` plus ``status``, with the drift
    fields unset; from the same rows (``repository.trend_rows``)."""
    return [
        {
            "session_id": sid,
            "result_id": rid,
            "at": at,
            "value": value,
            "verdict": verdict,
            "conditions": conditions,
            "profile": pname,
            "profile_version": pversion,
            "tolerance": tol,
            "action": act,
            "status": metric_status(value, tol, act),
            "drift": None,
            "drift_rules": [],
            "in_baseline": False,
            "ewma": None,
            "cusum_pos": None,
            "cusum_neg": None,
        }
        for sid, rid, at, verdict, conditions, pname, pversion, tol, act, value in trend_rows(
            s, device_id, metric, m, unit, since=since, until=until
        )
    ]


def _numbers(values: list[float | None], idx: list[int]) -> list[float]:
    """The values at ``idx``, which are drawn from the indices of known values."""
    return [v for i in idx if (v := values[i]) is not None]


def _values_before(
    s: Session, device_id: int, metric: str, m: re.Match[str], before: dt.datetime
) -> list[tuple[int, float | None]]:
    """``(session_id, value)`` of the device's current results before ``before``, in
    trend order, read by the same keys as ``repository.trend_rows``."""
    q = with_metric_value(s, m, metric, [QASession.id]).where(
        QASession.device_id == device_id,
        AnalysisResult.is_current == true(),
        QASession.created_at < before,
    )
    q = q.order_by(QASession.created_at, QASession.id, AnalysisResult.id)
    # Ids and values only: decoding thousands of timestamps and building a dict per row
    # was most of the cost; the baseline's first and last times are read by _times.
    return [(sid, None if v is None else float(v)) for sid, v in s.execute(q)]


def _times(
    s: Session, shown: list[dict[str, Any]], n_prior: int, idx: list[int], ids: list[int]
) -> list[str]:
    """ISO times of the points at ``idx`` (the baseline's first and last), shown or
    earlier (these are read by id)."""
    missing = [ids[i] for i in idx if i < n_prior]
    earlier: dict[int, str] = {}
    if missing:
        rows = s.execute(
            select(QASession.id, QASession.created_at).where(QASession.id.in_(missing))
        ).all()
        earlier = {sid: t.isoformat() for sid, t in rows}
    return [earlier[ids[i]] if i < n_prior else shown[i - n_prior]["at"] for i in idx]


def trend_csv_rows(answer: dict[str, Any]) -> Iterator[list[str]]:
    """CSV rows of a trend answer, header first. Text cells are made spreadsheet-safe;
    numbers are written as numbers (``repr``)."""
    from app.importers.csvfiles import spreadsheet_safe

    unit = answer.get("unit") or ""
    yield [
        "session_id",
        "result_id",
        "at",
        "metric",
        f"value_{unit}" if unit else "value",
        "status",
        "verdict",
        "tolerance",
        "action",
        "profile",
        "profile_version",
        "in_baseline",
        "ewma",
        "cusum_pos",
        "cusum_neg",
        "drift",
        "room_lights",
    ]

    def num(v: Any) -> str:
        return "" if v is None else repr(float(v))

    def text(v: Any) -> str:
        return "" if v is None else spreadsheet_safe(str(v))

    for p in answer["points"]:
        lights = (p.get("conditions") or {}).get("room_lights")
        yield [
            str(p["session_id"]),
            str(p["result_id"]),
            p["at"],
            text(answer["metric"]),
            num(p["value"]),
            text(p["status"]),
            text(p["verdict"]),
            num(p["tolerance"]),
            num(p["action"]),
            text(p["profile"]),
            str(p["profile_version"]),
            "true" if p["in_baseline"] else "false",
            num(p["ewma"]),
            num(p["cusum_pos"]),
            num(p["cusum_neg"]),
            "" if p["drift"] is None else ("true" if p["drift"] else "false"),
            text(lights),
        ]


def trend_metrics(s: Session, device_id: int) -> dict[str, Any]:
    """The metric names a device's newest current result offers: its summary names, and
    the evaluation pose ids for ``pose.<id>.rmse.<axis>`` / ``pose.<id>.error.<axis>``."""
    get(s, Device, device_id)
    row = s.execute(
        select(AnalysisResult.id, AnalysisResult.summary)
        .join(QASession, QASession.id == AnalysisResult.session_id)
        .where(QASession.device_id == device_id, AnalysisResult.is_current.is_(True))
        .order_by(QASession.created_at.desc(), QASession.id.desc())
        .limit(1)
    ).first()
    if row is None:
        return {"device_id": device_id, "metrics": [], "pose_ids": []}
    rid, summary = row
    names = sorted(k for k, v in (summary or {}).items() if isinstance(v, int | float))
    pose_ids = list(
        s.scalars(
            select(ResultPose.pose_id)
            .where(ResultPose.result_id == rid, ResultPose.phase == "evaluation")
            .order_by(ResultPose.id)
        )
    )
    return {"device_id": device_id, "metrics": names, "pose_ids": pose_ids}
