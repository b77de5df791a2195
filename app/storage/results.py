"""A session's analysis history: every result with who made it, how, and why.

The reason of a reanalysis is recorded in its audit event (``session.reanalyze``,
``detail.reason``), the append-only place for it; the history reads it from there.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.storage.models import AnalysisResult, AuditEvent, User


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
