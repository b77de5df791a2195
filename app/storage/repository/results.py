"""Analysis results: stored as the current one, older ones kept; their summaries; a
session's analysis history.

The reason of a reanalysis is recorded in its audit event (``session.reanalyze``,
``detail.reason``), the append-only place for it; :func:`result_history` reads it from there.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import re
from collections.abc import Iterable
from typing import Any

from sqlalchemy import Text, cast, insert, select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from app import __version__
from app.core.jsonsafe import plain_json
from app.core.vocab import AXES, VerdictStatus
from app.records import canonical_json, document_sha256
from app.storage.audit import audit
from app.storage.jsoncodec import SURROGATE_ESCAPE_RE, safe_json_loads
from app.storage.models import (
    AnalysisResult,
    AuditEvent,
    MetricName,
    ProfileVersion,
    ProtocolVersion,
    QASession,
    ResultMetric,
    ResultPose,
    User,
    utcnow,
)
from app.storage.repository.base import InvalidError, get


def summarize(document: dict[str, Any]) -> dict[str, float]:
    """Flat numeric metrics of a result document, the names trends are asked for.

    ``max_rmse.<axis>``, ``table_i.<group>.<axis>``, ``calibration.lever_arm_mm``,
    ``calibration.condition_number``, ``calibration.residuals.<name>``,
    ``verdict.n_judged`` and ``time_offset_s``.
    """
    out: dict[str, float] = {}
    ev = document.get("evaluation") or {}
    for axis, v in (ev.get("max_rmse") or {}).items():
        _put(out, f"max_rmse.{axis}", v)
    for row in ev.get("table_i") or []:
        for axis, v in (row.get("rmse") or {}).items():
            _put(out, f"table_i.{row.get('group')}.{axis}", v)
    cal = document.get("calibration") or {}
    for key in ("lever_arm_mm", "condition_number"):
        _put(out, f"calibration.{key}", cal.get(key))
    for key, v in (cal.get("residuals") or {}).items():
        _put(out, f"calibration.residuals.{key}", v)
    verdict = document.get("verdict") or {}
    for key in ("n_judged", "n_not_judged"):
        _put(out, f"verdict.{key}", verdict.get(key))
    _put(out, "time_offset_s", document.get("time_offset_s"))
    ev_poses = ev.get("poses") or []
    _put(out, "evaluation.n_untracked", len(ev.get("untracked") or []) if ev_poses else None)
    return out


def _put(out: dict[str, float], key: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return
    if math.isfinite(v):
        out[key] = float(v)


def save_result(
    s: Session,
    session_id: int,
    document: dict[str, Any],
    *,
    method: str | None = None,
    protocol_snapshot: dict[str, Any] | None = None,
    created_by_id: int | None = None,
    created_at: dt.datetime | None = None,
) -> AnalysisResult:
    """Store an analysis document as the session's current result; older ones stay."""
    document = plain_json(document)
    verdict = document.get("verdict") or {}
    status = verdict.get("status")
    if status not in tuple(VerdictStatus):
        raise InvalidError(f"result document has no valid verdict status (got {status!r})")
    profile = document.get("profile") or {}
    cal = document.get("calibration") or {}
    document["content_sha256"] = content_sha256 = document_sha256(document)
    # One current result per session, under any concurrency: lock the session row
    # (PostgreSQL; SQLite's write lock already serialises writers), then flip the flag.
    # The partial unique index ux_analysis_results_one_current is the backstop.
    s.execute(select(QASession.id).where(QASession.id == session_id).with_for_update())
    s.execute(
        update(AnalysisResult)
        .where(AnalysisResult.session_id == session_id, AnalysisResult.is_current.is_(True))
        .values(is_current=False)
    )
    sess = get(s, QASession, session_id)
    protocol_ref = (
        _stored_version(s, ProtocolVersion, sess.protocol_name, sess.protocol_version,
                        protocol_snapshot)
        if protocol_snapshot is not None and sess.protocol_name is not None
        else None
    )  # fmt: skip
    profile_name = str(verdict.get("profile") or profile.get("name") or "")
    profile_version = int(verdict.get("profile_version") or profile.get("version") or 1)
    profile_ref = _stored_version(s, ProfileVersion, profile_name, profile_version, profile)
    res = AnalysisResult(
        session_id=session_id,
        created_at=created_at or utcnow(),
        created_by_id=created_by_id,
        software_version=str(document.get("software_version") or __version__),
        method=str(method or cal.get("method") or "joint"),
        reference=str(document.get("reference") or "intended"),
        document=document,
        summary=summarize(document),
        verdict_status=status,
        profile_name=profile_name,
        profile_version=profile_version,
        # A stored version is referenced, not copied (migration 0009).
        protocol_snapshot=None if protocol_ref is not None else protocol_snapshot,
        protocol_version_id=protocol_ref,
        profile_snapshot=None if profile_ref is not None else profile,
        profile_version_id=profile_ref,
        is_current=True,
        content_sha256=content_sha256,
    )
    res.poses = [_result_pose(p) for p in (document.get("evaluation") or {}).get("poses") or []]
    s.add(res)
    s.flush()
    save_result_metrics(s, {res.id: res.summary})
    audit(
        s,
        "result.create",
        "session",
        session_id,
        user_id=created_by_id,
        detail={
            "result_id": res.id,
            "verdict": status,
            "method": res.method,
            "profile": f"{res.profile_name}@{res.profile_version}",
            "content_sha256": content_sha256,
        },
    )
    return res


def metric_ids(s: Session, names: Iterable[str]) -> dict[str, int]:
    """The numbers of metric names, numbering the new ones.

    Two writers may meet a new name at once: each inserts it with ``ON CONFLICT DO
    NOTHING`` and then reads the one number the database kept.
    """
    wanted = set(names)
    if not wanted:
        return {}
    query = select(MetricName.name, MetricName.id)
    found: dict[str, int] = {
        name: i for name, i in s.execute(query.where(MetricName.name.in_(wanted)))
    }
    missing = sorted(wanted - found.keys())
    if missing:
        dialect = postgresql if s.get_bind().dialect.name == "postgresql" else sqlite
        s.execute(
            dialect.insert(MetricName)
            .values([{"name": n} for n in missing])
            .on_conflict_do_nothing(index_elements=["name"])
        )
        found.update({name: i for name, i in s.execute(query.where(MetricName.name.in_(missing)))})
    return {str(k): int(v) for k, v in found.items()}


def save_result_metrics(s: Session, summaries: dict[int, dict[str, Any]]) -> None:
    """Write ``result_metrics`` for results (``{result_id: summary}``): the rows trends
    read. Numbers only, as :func:`summarize` writes them."""
    numbers = {
        rid: {k: float(v) for k, v in (summary or {}).items()
              if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)}
        for rid, summary in summaries.items()
    }  # fmt: skip
    ids = metric_ids(s, {k for values in numbers.values() for k in values})
    rows = [
        {"result_id": rid, "metric_id": ids[k], "value": v}
        for rid, values in numbers.items()
        for k, v in values.items()
    ]
    if rows:
        s.execute(insert(ResultMetric), rows)


def _stored_version(
    s: Session,
    model: type[ProtocolVersion] | type[ProfileVersion],
    name: str,
    version: int | None,
    definition: dict[str, Any],
) -> int | None:
    """The id of the stored version whose definition is exactly ``definition``, or None."""
    if version is None:
        return None
    row = s.execute(
        select(model.id, model.definition).where(model.name == name, model.version == version)
    ).first()
    if row is None or _canonical(row.definition) != _canonical(definition):
        return None
    return int(row.id)


def _canonical(value: Any) -> str:
    return canonical_json(plain_json(value))


def _result_pose(p: dict[str, Any]) -> ResultPose:
    kw: dict[str, Any] = {}
    for what in ("rmse", "error"):
        values = p.get(what) or {}
        for axis in AXES:
            v = values.get(axis)
            kw[f"{what}_{axis}"] = (
                float(v) if isinstance(v, int | float) and math.isfinite(v) else None
            )
    return ResultPose(
        pose_id=str(p.get("pose_id")),
        phase=str(p.get("phase") or "evaluation"),
        group=p.get("group"),
        position=p.get("position"),
        angular_state=p.get("angular_state"),
        n_frames=p.get("n_frames"),
        tracked=bool(p.get("tracked")),
        judged=bool(p.get("judged")),
        status=p.get("status"),
        **kw,
    )


def current_result(s: Session, session_id: int) -> AnalysisResult | None:
    q = select(AnalysisResult).where(
        AnalysisResult.session_id == session_id, AnalysisResult.is_current.is_(True)
    )
    return s.scalars(q.order_by(AnalysisResult.id.desc()).limit(1)).first()


_CONTENT_SHA_RE = re.compile(r'"content_sha256"\s*:\s*"([0-9a-f]{64})"')


def current_document_json(s: Session, session_id: int) -> str | None:
    """The current result's document, with its ``content_sha256``, as JSON text; or None.

    The same JSON as ``{**document, "content_sha256": <the stored hash>}``, but served
    from the text the database holds: decoding a large document into Python objects
    only to encode it again was most of the time of ``GET /sessions/{id}/result``.
    Documents stored with their hash (every new one) go out as they are; an older one
    gets the key added; one whose own hash differs from the stored one is re-encoded.
    """
    q = select(cast(AnalysisResult.document, Text), AnalysisResult.content_sha256).where(
        AnalysisResult.session_id == session_id, AnalysisResult.is_current.is_(True)
    )
    row = s.execute(q.order_by(AnalysisResult.id.desc()).limit(1)).first()
    if row is None:
        return None
    text, sha = row[0].strip(), row[1]
    if SURROGATE_ESCAPE_RE.search(text):  # read as the ORM would: U+FFFD for lone ones
        return json.dumps({**safe_json_loads(text), "content_sha256": sha})
    if '"content_sha256"' not in text and text.endswith("}"):
        inner = text[:-1].rstrip()
        comma = "" if inner.endswith("{") else ", "
        return f'{inner}{comma}"content_sha256": {json.dumps(sha)}}}'
    found = _CONTENT_SHA_RE.findall(text)
    if found == [sha]:
        return text
    return json.dumps({**json.loads(text), "content_sha256": sha})


def list_results(s: Session, session_id: int) -> list[AnalysisResult]:
    q = select(AnalysisResult).where(AnalysisResult.session_id == session_id)
    return list(s.scalars(q.order_by(AnalysisResult.id)))


def result_history(s: Session, session_id: int) -> list[dict[str, Any]]:
    """Oldest first: id, time, author (id and name), method, reference, profile, verdict,
    software version, ``is_current`` (the one the result page shows) and ``reason``."""
    cols = (
        AnalysisResult.id,
        AnalysisResult.created_at,
        AnalysisResult.created_by_id,
        User.name,
        AnalysisResult.method,
        AnalysisResult.reference,
        AnalysisResult.profile_name,
        AnalysisResult.profile_version,
        AnalysisResult.verdict_status,
        AnalysisResult.software_version,
        AnalysisResult.is_current,
        AnalysisResult.content_sha256,
    )
    rows = s.execute(
        select(*cols)
        .outerjoin(User, User.id == AnalysisResult.created_by_id)
        .where(AnalysisResult.session_id == session_id)
        .order_by(AnalysisResult.id)
    ).all()
    reasons: dict[int, str] = {}
    for (detail,) in s.execute(
        select(AuditEvent.detail).where(
            AuditEvent.action == "session.reanalyze",
            AuditEvent.entity == "session",
            AuditEvent.entity_id == str(session_id),
        )
    ):
        rid, reason = (detail or {}).get("result_id"), (detail or {}).get("reason")
        if isinstance(rid, int) and isinstance(reason, str):
            reasons[rid] = reason
    keys = (
        "id", "created_at", "created_by_id", "created_by_name", "method", "reference",
        "profile_name", "profile_version", "verdict_status", "software_version", "is_current",
        "content_sha256",
    )  # fmt: skip
    out = []
    for row in rows:
        item: dict[str, Any] = dict(zip(keys, row, strict=True))
        item["session_id"] = session_id
        item["reason"] = reasons.get(item["id"])
        out.append(item)
    return out
