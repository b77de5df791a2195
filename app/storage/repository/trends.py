"""Trends of one metric over a device's results, and the overview's latest data."""

from __future__ import annotations

import datetime as dt
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from sqlalchemy import Select, String, Text, cast, func, select, true
from sqlalchemy.ext.compiler import compiles
from sqlalchemy.orm import Session
from sqlalchemy.sql.functions import FunctionElement

from app.core.vocab import AXES
from app.storage.jsoncodec import safe_json_loads
from app.storage.models import (
    AnalysisResult,
    Device,
    MetricName,
    ProfileVersion,
    QASession,
    ResultMetric,
    ResultPose,
)
from app.storage.repository.base import InvalidError, get
from app.storage.vocab import (
    SessionStatus,
)

if TYPE_CHECKING:
    pass


class iso_utc(FunctionElement[str]):  # noqa: N801 (an SQL function, named as one)
    """A UTC timestamp column as ``datetime.isoformat()`` writes it (``…T07:30:00+00:00``,
    ``.ffffff`` only when there are microseconds), made by the database: parsing and
    formatting thousands of timestamps in Python was a fifth of a long trend's time."""

    type = String()
    inherit_cache = True
    name = "iso_utc"


@compiles(iso_utc, "sqlite")
def _iso_utc_sqlite(element: iso_utc, compiler: Any, **kw: Any) -> str:
    # Stored as naive UTC text, "YYYY-MM-DD HH:MM:SS.ffffff" (or without the fraction).
    c = compiler.process(element.clauses, **kw)
    return (
        f"(substr({c}, 1, 10) || 'T' || substr({c}, 12, 8) || CASE WHEN substr({c}, 21) "
        f"IN ('', '000000') THEN '' ELSE '.' || substr({c}, 21) END || '+00:00')"
    )


@compiles(iso_utc, "postgresql")
def _iso_utc_postgresql(element: iso_utc, compiler: Any, **kw: Any) -> str:
    c = f"(({compiler.process(element.clauses, **kw)}) AT TIME ZONE 'UTC')"
    return (
        f"(to_char({c}, 'YYYY-MM-DD\"T\"HH24:MI:SS') || CASE WHEN "
        f"mod(CAST(date_part('microseconds', {c}) AS bigint), 1000000) = 0 THEN '' "
        f"ELSE to_char({c}, '.US') END || '+00:00')"
    )


METRIC_RE = re.compile(
    r"^(?:max_rmse\.(?P<axis>[a-z_]+)"
    r"|table_i\.(?P<group>[a-z0-9_+\-.]+)\.(?P<taxis>[a-z_]+)"
    r"|pose\.(?P<pose>[^.]+(?:\.[^.]+)*?)\.(?P<what>rmse|error)\.(?P<paxis>[a-z_]+)"
    r"|(?P<other>(?:calibration|verdict|evaluation)\.[a-z_.]+|time_offset_s))$"
)


@dataclass
class TrendPoint:
    session_id: int
    result_id: int
    at: dt.datetime
    value: float | None
    verdict: str
    conditions: dict[str, Any]
    profile: str
    profile_version: int
    tolerance: float | None
    action: float | None

    def to_dict(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        d["at"] = self.at.isoformat()
        return d


@dataclass
class Trend:
    device_id: int
    metric: str
    unit: str | None
    points: list[TrendPoint] = field(default_factory=list)
    #: the newest point's profile levels (each point also carries its own)
    tolerance: float | None = None
    action: float | None = None
    profile: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "device_id": self.device_id,
            "metric": self.metric,
            "unit": self.unit,
            "tolerance": self.tolerance,
            "action": self.action,
            "profile": self.profile,
            "points": [p.to_dict() for p in self.points],
        }


def metric_unit(metric: str) -> str | None:
    for u in ("mm", "deg", "s"):
        if metric.endswith(f"_{u}"):
            return u
    return None


def _levels(snapshot: dict[str, Any], unit: str | None) -> tuple[float | None, float | None]:
    if unit == "mm":
        return snapshot.get("translation_tolerance_mm"), snapshot.get("translation_action_mm")
    if unit == "deg":
        return snapshot.get("rotation_tolerance_deg"), snapshot.get("rotation_action_deg")
    return None, None


def profile_levels(
    s: Session, profiles: set[tuple[str, int]], unit: str | None
) -> dict[tuple[str, int], tuple[float | None, float | None]]:
    """The (tolerance, action) levels of each (profile name, version) for a unit."""
    out: dict[tuple[str, int], tuple[float | None, float | None]] = {}
    for name, version in profiles:
        # The result's own copy, or the stored version it references (migration 0009).
        row = s.execute(
            select(AnalysisResult.profile_snapshot, ProfileVersion.definition)
            .outerjoin(ProfileVersion, ProfileVersion.id == AnalysisResult.profile_version_id)
            .where(AnalysisResult.profile_name == name, AnalysisResult.profile_version == version)
            .limit(1)
        ).first()
        snap = None if row is None else (row[0] if row[0] is not None else row[1])
        out[(name, version)] = _levels(snap or {}, unit)
    return out


#: One row of :func:`trend_rows`: session id, result id, session time (ISO 8601, as
#: ``isoformat``), verdict, the session's conditions, profile name and version, its
#: tolerance and action levels, value.
TrendRow = tuple[
    int, int, str, str, dict[str, Any], str, int, float | None, float | None, float | None
]


def check_metric(s: Session, device_id: int, metric: str) -> tuple[re.Match[str], str | None]:
    """The metric's parts and unit; an unknown metric is refused (422), an unknown device
    is 404."""
    m = METRIC_RE.match(metric or "")
    axis = (m.group("axis") or m.group("taxis") or m.group("paxis")) if m else None
    if m is None or (axis is not None and axis not in AXES):
        raise InvalidError(
            f"unknown metric {metric!r}; use e.g. max_rmse.si_mm, table_i.lr5.si_mm, "
            "pose.E-iso-none.rmse.yaw_deg or calibration.lever_arm_mm "
            f"(axes: {', '.join(AXES)})"
        )
    get(s, Device, device_id)
    return m, metric_unit(metric)


def with_metric_value(s: Session, m: re.Match[str], metric: str, cols: list[Any]) -> Select:
    """``select(*cols, value)`` over sessions joined to their results, with the metric's
    value of each result read by key: a pose column of ``result_poses`` (results without
    the pose are left out), or the ``result_metrics`` row (null when the result has no
    such number). Nothing is extracted from JSON."""
    pose_id = m.group("pose")
    q = select(*cols)
    if pose_id is not None:
        col = getattr(ResultPose, f"{m.group('what')}_{m.group('paxis')}")
        return (
            q.add_columns(col)
            .join(AnalysisResult, AnalysisResult.session_id == QASession.id)
            .join(
                ResultPose,
                (ResultPose.result_id == AnalysisResult.id) & (ResultPose.pose_id == pose_id),
            )
        )
    # The name's number first: a literal key lets every engine plan a primary-key lookup.
    metric_id = s.scalar(select(MetricName.id).where(MetricName.name == metric))
    return (
        q.add_columns(ResultMetric.value)
        .join(AnalysisResult, AnalysisResult.session_id == QASession.id)
        .outerjoin(
            ResultMetric,
            (ResultMetric.result_id == AnalysisResult.id)
            & (ResultMetric.metric_id == (-1 if metric_id is None else metric_id)),
        )
    )


def trend_rows(
    s: Session,
    device_id: int,
    metric: str,
    m: re.Match[str],
    unit: str | None,
    *,
    since: dt.datetime | None = None,
    until: dt.datetime | None = None,
    include_not_current: bool = False,
) -> Iterator[TrendRow]:
    """The rows of a trend (``m``, ``unit`` from :func:`check_metric`), oldest first:
    what :func:`trends` and :func:`.drift.drift_trend` build their points from.

    A generator over the cursor: a ten-year trend is thousands of rows, and holding each
    as a database row and a tuple beside the caller's point kept them alive through the
    garbage collector's passes, a third of the request's time.
    """
    q = with_metric_value(
        s,
        m,
        metric,
        [
            QASession.id,
            AnalysisResult.id,
            iso_utc(QASession.created_at),
            AnalysisResult.verdict_status,
            # As text: a history repeats a few conditions, each decoded once below.
            cast(QASession.conditions, Text),
            AnalysisResult.profile_name,
            AnalysisResult.profile_version,
        ],
    ).where(QASession.device_id == device_id)
    if not include_not_current:
        q = q.where(AnalysisResult.is_current == true())  # "= true" can use the index
    if since is not None:
        q = q.where(QASession.created_at >= since)
    if until is not None:
        q = q.where(QASession.created_at < until)
    q = q.order_by(QASession.created_at, QASession.id, AnalysisResult.id)

    levels: dict[tuple[str, int], tuple[float | None, float | None]] = {}
    decoded: dict[str | None, dict[str, Any]] = {}
    # Core execution: plain columns need none of the ORM's row loading.
    for sid, rid, at, verdict, conditions_text, pname, pversion, value in s.connection().execute(q):
        conditions = decoded.get(conditions_text)
        if conditions is None:
            conditions = decoded[conditions_text] = safe_json_loads(conditions_text or "{}") or {}
        key = (pname, pversion)
        level = levels.get(key)
        if level is None:  # a history has a few profile versions: one look-up each
            level = levels[key] = profile_levels(s, {key}, unit)[key]
        yield (sid, rid, at, verdict, conditions, pname, pversion, level[0], level[1],
               None if value is None else float(value))  # fmt: skip


def trends(
    s: Session,
    device_id: int,
    metric: str,
    *,
    include_not_current: bool = False,
    since: dt.datetime | None = None,
    until: dt.datetime | None = None,
) -> Trend:
    """A metric of a device's current results over time, oldest first.

    ``metric`` is a summary name (see :func:`summarize`: ``max_rmse.si_mm``,
    ``table_i.lr5.si_mm``, ...) or a pose's value, ``pose.<pose_id>.rmse.<axis>`` /
    ``pose.<pose_id>.error.<axis>``. Each point has the session time, the verdict, the
    session's conditions and the tolerance/action levels of the profile it was judged with.
    """
    m, unit = check_metric(s, device_id, metric)
    rows = trend_rows(
        s, device_id, metric, m, unit,
        since=since, until=until, include_not_current=include_not_current,
    )  # fmt: skip
    trend = Trend(device_id=device_id, metric=metric, unit=unit)
    trend.points = [
        TrendPoint(
            sid,
            rid,
            dt.datetime.fromisoformat(at),
            value,
            verdict,
            conditions,
            pname,
            pversion,
            tol,
            act,
        )
        for sid, rid, at, verdict, conditions, pname, pversion, tol, act, value in rows
    ]
    if trend.points:
        last = trend.points[-1]
        trend.tolerance, trend.action, trend.profile = last.tolerance, last.action, last.profile
    return trend


def latest_sessions(
    s: Session, device_ids: Sequence[int], status: str = SessionStatus.COMPLETED
) -> dict[int, QASession]:
    """Each device's newest session with ``status`` (newest ``created_at``, then id), in one
    query for all devices."""
    if not device_ids:
        return {}
    # Per device, the first row of a backward walk of ix_qa_sessions_device_created: a
    # window over every session of every device read a ten-year history each time.
    newest = (
        select(QASession.id)
        .where(QASession.device_id == Device.id, QASession.status == status)
        .order_by(QASession.created_at.desc(), QASession.id.desc())
        .limit(1)
        .correlate(Device)
        .scalar_subquery()
    )
    q = select(QASession).where(QASession.id.in_(select(newest).where(Device.id.in_(device_ids))))
    return {row.device_id: row for row in s.scalars(q)}


def worst_of_trends(
    s: Session, device_ids: Sequence[int], metrics: Sequence[str], since: dt.datetime
) -> dict[int, list[dict[str, Any]]]:
    """Per device, the largest of ``metrics`` (summary names) in each current result of a
    session created at or after ``since``, oldest first: ``{session_id, at, value}``.

    What the overview's sparklines draw, for every device in one query instead of one
    trend request per device and metric. Sessions with none of the metrics are left out.
    """
    if not device_ids:
        return {}
    # Read only: a name no result has yet is simply not there.
    metric_ids = list(s.scalars(select(MetricName.id).where(MetricName.name.in_(metrics))))
    if not metric_ids:
        return {d: [] for d in device_ids}
    q = (
        select(
            QASession.device_id, QASession.id, QASession.created_at, func.max(ResultMetric.value)
        )
        .join(AnalysisResult, AnalysisResult.session_id == QASession.id)
        .join(ResultMetric, ResultMetric.result_id == AnalysisResult.id)
        .where(
            QASession.device_id.in_(device_ids),
            QASession.created_at >= since,
            AnalysisResult.is_current == true(),
            ResultMetric.metric_id.in_(metric_ids),
        )
        .group_by(QASession.device_id, QASession.id, QASession.created_at, AnalysisResult.id)
        .order_by(QASession.created_at, QASession.id, AnalysisResult.id)
    )
    out: dict[int, list[dict[str, Any]]] = {d: [] for d in device_ids}
    for device_id, session_id, at, value in s.execute(q):
        out[device_id].append({"session_id": session_id, "at": at.isoformat(), "value": value})
    return out
