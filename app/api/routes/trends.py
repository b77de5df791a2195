"""``GET /api/v1/devices/{id}/trends``: one metric of a device's results over time, with a
baseline, control limits and a drift flag per point (``repo.drift_trend``); several
metrics' answers in one request (``/trends/batch``), the CSV export and the list of metric
names.

The baseline is chosen per request (``baseline_n`` or ``baseline_sessions``), never
stored: the same query gives a hospital system the same flags as the chart.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query
from fastapi.responses import Response, StreamingResponse
from pydantic import BaseModel, Field, StringConstraints
from pydantic_core import to_json

from app.api.deps import DbSession, Viewer
from app.api.openapi import errors
from app.api.schemas import Id, SafeText, Timestamp
from app.storage import repository as repo

router = APIRouter(tags=["trends"])

MetricStatus = Literal["ok", "tolerance", "action"]
DriftRule = Literal["shewhart", "ewma", "cusum"]


class TrendPointOut(BaseModel):
    session_id: int
    result_id: int
    at: str = Field(description="the session's time (ISO 8601)")
    value: float | None
    #: the session's overall verdict
    verdict: str
    #: this metric's own status against the point's levels (null without levels)
    status: MetricStatus | None
    conditions: dict[str, Any]
    profile: str
    profile_version: int
    tolerance: float | None
    action: float | None
    in_baseline: bool
    drift: bool | None = Field(
        description="a Shewhart, EWMA or CUSUM signal; false in the baseline, null when "
        "not watched (no value, no complete baseline, or before a chosen baseline)"
    )
    drift_rules: list[DriftRule]
    ewma: float | None
    cusum_pos: float | None
    cusum_neg: float | None


class BaselineOut(BaseModel):
    kind: Literal["first_n", "sessions"]
    n_requested: int
    n: int
    session_ids: list[int]
    #: first and last baseline session times
    from_: str | None = Field(alias="from")
    to: str | None
    mean: float | None
    sigma: float | None = Field(description="moving-range estimate, MR-bar / 1.128")
    complete: bool


class ControlLimitsOut(BaseModel):
    center: float
    sigma: float
    ucl: float
    lcl: float
    ewma_ucl: float = Field(description="asymptotic EWMA limits")
    ewma_lcl: float
    cusum_h: float = Field(description="decision interval h·sigma")
    cusum_k: float = Field(description="reference value (slack) k·sigma")


class DriftSettingsOut(BaseModel):
    ewma_lambda: float
    ewma_width: float
    cusum_k: float
    cusum_h: float
    shewhart_width: float


class TrendOut(BaseModel):
    device_id: int
    metric: str
    unit: str | None
    tolerance: float | None
    action: float | None
    profile: str | None
    points: list[TrendPointOut]
    baseline: BaselineOut
    control_limits: ControlLimitsOut | None
    drift_settings: DriftSettingsOut
    first_drift_session_id: int | None
    n_drift: int


class TrendBatchOut(BaseModel):
    device_id: int
    trends: list[TrendOut] = Field(description="one answer per metric, in the order asked")


class TrendMetricsOut(BaseModel):
    device_id: int
    metrics: list[str]
    pose_ids: list[str]


MetricParam = Annotated[
    SafeText,
    Query(
        max_length=200,
        description=(
            "max_rmse.<axis>, table_i.<group>.<axis>, pose.<pose_id>.rmse.<axis>, "
            "pose.<pose_id>.error.<axis>, calibration.lever_arm_mm, ... "
            "(axes lr_mm si_mm ap_mm pitch_deg roll_deg yaw_deg)"
        ),
    ),
]
#: At most this many metrics in one batch (the page asks for six).
MAX_BATCH_METRICS = 12
BatchMetrics = Annotated[
    list[Annotated[SafeText, StringConstraints(min_length=1, max_length=200)]],
    Query(
        alias="metric",
        min_length=1,
        max_length=MAX_BATCH_METRICS,
        description=f"the metric names, repeated (1 to {MAX_BATCH_METRICS}), as in /trends",
    ),
]
BaselineN = Annotated[
    int | None,
    Query(
        ge=2,
        le=repo.MAX_BASELINE_SESSIONS,
        description=f"baseline: the first N sessions (default {repo.DEFAULT_BASELINE_N})",
    ),
]
BaselineSessions = Annotated[
    list[Id] | None,
    Query(
        max_length=repo.MAX_BASELINE_SESSIONS,
        description="baseline: these session ids (repeat the parameter); not with baseline_n",
    ),
]


@dataclass(frozen=True)
class TrendQuery:
    """The query parameters both trend routes take."""

    metric: str
    from_: dt.datetime | None
    to: dt.datetime | None
    baseline_n: int | None
    baseline_sessions: list[int] | None


def trend_query(
    metric: MetricParam = "max_rmse.si_mm",
    from_: Annotated[Timestamp | None, Query(alias="from")] = None,
    to: Timestamp | None = None,
    baseline_n: BaselineN = None,
    baseline_sessions: BaselineSessions = None,
) -> TrendQuery:
    return TrendQuery(metric, from_, to, baseline_n, baseline_sessions)


TrendParams = Annotated[TrendQuery, Depends(trend_query)]


def _answer(db: Any, device_id: int, q: TrendQuery) -> dict[str, Any]:
    return repo.drift_trend(
        db,
        device_id,
        q.metric,
        since=q.from_,
        until=q.to,
        baseline_n=q.baseline_n,
        baseline_sessions=q.baseline_sessions,
    )


@router.get(
    "/devices/{device_id}/trends",
    response_model=TrendOut,
    summary="A metric over time, with tolerance levels, baseline and drift flags",
    responses=errors(),
)
def device_trend(device_id: Id, db: DbSession, _: Viewer, q: TrendParams) -> Any:
    """Points (oldest first) with the session time ``at``, ``value``, the session's
    ``verdict``, the metric's own ``status``, ``conditions``, ``session_id``, the judging
    profile's ``tolerance`` and ``action`` levels, and the SPC charts' ``drift`` flag; the
    top level repeats the newest point's levels and gives the ``baseline`` and
    ``control_limits`` (docs/method.md, "Trends and drift")."""
    # Already plain JSON types: skip FastAPI's per-value re-encoding of every point (the
    # response model documents the answer; tests validate answers against it), and write
    # it with pydantic-core's serialiser, several times faster than json.dumps on a
    # ten-year trend's thousands of points.
    answer = _answer(db, device_id, q)
    return Response(to_json(answer), media_type="application/json")


@router.get(
    "/devices/{device_id}/trends/batch",
    response_model=TrendBatchOut,
    summary="Several metrics over time in one request, each as /trends answers it",
    responses=errors(),
)
def device_trend_batch(
    device_id: Id,
    db: DbSession,
    _: Viewer,
    metrics: BatchMetrics,
    from_: Annotated[Timestamp | None, Query(alias="from")] = None,
    to: Timestamp | None = None,
    baseline_n: BaselineN = None,
    baseline_sessions: BaselineSessions = None,
) -> Any:
    """The answers of ``/trends`` for each ``metric`` (repeated) with the same range and
    baseline, in one transaction: the trends page's six charts in one request. Any metric
    the device lacks, or a bad baseline, refuses the whole batch as ``/trends`` would."""
    answers = [
        _answer(db, device_id, TrendQuery(m, from_, to, baseline_n, baseline_sessions))
        for m in metrics
    ]
    return Response(
        to_json({"device_id": device_id, "trends": answers}), media_type="application/json"
    )


def _csv_stream(answer: dict[str, Any]) -> Iterator[bytes]:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    for row in repo.trend_csv_rows(answer):
        w.writerow(row)
        if buf.tell() > 64_000:
            yield buf.getvalue().encode()
            buf.seek(0)
            buf.truncate()
    yield buf.getvalue().encode()


@router.get(
    "/devices/{device_id}/trends.csv",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/csv": {}}}, **errors()},
    summary="The trend as CSV (streamed; formula-like text cells are neutralised)",
)
def device_trend_csv(device_id: Id, db: DbSession, _: Viewer, q: TrendParams) -> StreamingResponse:
    """The same points and flags as ``/trends``, one row each. Text cells a spreadsheet
    would run as a formula get a leading ``'``; numbers are written as numbers."""
    answer = _answer(db, device_id, q)
    db.close()  # the answer is in memory: no connection is held while streaming
    safe = "".join(c if c.isalnum() or c in "._-" else "_" for c in q.metric)[:80]
    return StreamingResponse(
        _csv_stream(answer),
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="device-{device_id}-{safe}.csv"'},
    )


@router.get(
    "/devices/{device_id}/trend-metrics",
    response_model=TrendMetricsOut,
    summary="The metric names a device's newest result offers",
    responses=errors(),
)
def device_trend_metrics(device_id: Id, db: DbSession, _: Viewer) -> Any:
    """Summary metric names (``max_rmse.si_mm``, ``table_i.lr5.si_mm``, ...) and the
    evaluation pose ids for ``pose.<pose_id>.rmse.<axis>``."""
    return repo.trend_metrics(db, device_id)
