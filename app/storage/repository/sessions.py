"""QA sessions: creation, status, listing, the idempotency key."""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.core.jsonsafe import plain_json
from app.core.vocab import VerdictStatus
from app.storage.models import (
    AnalysisResult,
    Device,
    QASession,
    User,
    utcnow,
)
from app.storage.repository.base import InvalidError, Page, get, in_window, page, where_given
from app.storage.repository.reviews import SessionReview, review_condition, review_states
from app.storage.vocab import (
    ACTIVE_STATUSES,
    TERMINAL_STATUSES,
    SessionSource,
    SessionStatus,
)


def create_session(
    s: Session,
    *,
    device_id: int,
    profile_name: str,
    profile_version: int,
    phantom_id: int | None = None,
    protocol_name: str | None = None,
    protocol_version: int | None = None,
    requested_by_id: int | None = None,
    conditions: dict[str, Any] | None = None,
    analysis_options: dict[str, Any] | None = None,
    source: str = SessionSource.ACQUISITION,
    status: str = SessionStatus.QUEUED,
    idempotency_key: str | None = None,
    created_at: dt.datetime | None = None,
) -> QASession:
    if source not in tuple(SessionSource):
        raise InvalidError(f"source must be one of {', '.join(SessionSource)}, got {source!r}")
    if status not in tuple(SessionStatus):
        raise InvalidError(f"status must be one of {', '.join(SessionStatus)}, got {status!r}")
    get(s, Device, device_id)
    row = QASession(
        device_id=device_id,
        phantom_id=phantom_id,
        protocol_name=protocol_name,
        protocol_version=protocol_version,
        profile_name=profile_name,
        profile_version=profile_version,
        requested_by_id=requested_by_id,
        conditions=plain_json(conditions or {}),
        analysis_options=plain_json(analysis_options or {}),
        source=source,
        status=status,
        idempotency_key=idempotency_key,
        created_at=created_at or utcnow(),
        progress=None,
    )
    s.add(row)
    s.flush()
    return row


def find_session_by_idempotency_key(s: Session, device_id: int, key: str) -> QASession | None:
    """The session an earlier request with this ``Idempotency-Key`` created for this device."""
    q = select(QASession).where(QASession.device_id == device_id, QASession.idempotency_key == key)
    return s.scalars(q).first()


def set_status(
    s: Session,
    session_id: int,
    status: str,
    *,
    reason: str | None = None,
    progress: dict[str, Any] | None = None,
) -> QASession:
    """Move a session to ``status``; stamps ``started_at`` / ``finished_at`` as it goes."""
    if status not in tuple(SessionStatus):
        raise InvalidError(f"unknown session status {status!r}")
    row = get(s, QASession, session_id)
    now = utcnow()
    row.status = status
    if status == SessionStatus.RUNNING and row.started_at is None:
        row.started_at = now
    if status in TERMINAL_STATUSES:
        row.finished_at = now
    if reason is not None:
        row.failure_reason = reason
    if progress is not None:
        row.progress = plain_json(progress)
    s.flush()
    return row


def list_sessions(
    s: Session,
    *,
    device_id: int | None = None,
    phantom_id: int | None = None,
    status: str | Sequence[str] | None = None,
    since: dt.datetime | None = None,
    until: dt.datetime | None = None,
    source: str | None = None,
    review: str | None = None,
    verdict: str | None = None,
    limit: int = 50,
    offset: int = 0,
) -> Page:
    """Sessions newest first, filtered; ``since`` is inclusive, ``until`` exclusive.

    ``review`` (``unreviewed``, ``approved``, ``rejected``) keeps sessions whose current
    result is in that review state (see :mod:`app.storage.repository.reviews`)."""
    q = where_given(
        select(QASession),
        (QASession.device_id, device_id),
        (QASession.phantom_id, phantom_id),
        (QASession.source, source),
    )
    q = in_window(q, QASession.created_at, since, until)
    if status is not None:
        statuses = [status] if isinstance(status, str) else list(status)
        bad = sorted(set(statuses) - set(tuple(SessionStatus)))
        if bad:
            raise InvalidError(
                f"unknown session status {bad[0]!r}; expected one of {', '.join(SessionStatus)}"
            )
        q = q.where(QASession.status.in_(statuses))
    if review is not None:
        q = q.where(review_condition(review))
    if verdict is not None:  # the current result's verdict
        if verdict not in set(VerdictStatus):
            raise InvalidError(f"unknown verdict {verdict!r}; expected ok, tolerance or action")
        q = q.where(
            select(AnalysisResult.id)
            .where(AnalysisResult.session_id == QASession.id, AnalysisResult.is_current.is_(True),
                   AnalysisResult.verdict_status == verdict)
            .exists()
        )  # fmt: skip
    return page(s, q, QASession.created_at.desc(), limit, offset, tiebreak=QASession.id.desc())


@dataclass(frozen=True)
class SessionFacts:
    """What a list of sessions shows beside their own columns, read for the whole list."""

    #: session id → (its current result's id, that result's verdict)
    current: dict[int, tuple[int, str]]
    #: user id → name, for the users who requested the sessions
    user_names: dict[int, str]
    #: session id → its review state (sessions with a current result)
    reviews: dict[int, SessionReview]


def session_facts(s: Session, sessions: Sequence[QASession]) -> SessionFacts:
    """The current results, requesters and review states of ``sessions``, in three queries
    whatever their number."""
    ids = [x.id for x in sessions]
    current: dict[int, tuple[int, str]] = {}
    if ids:
        rows = s.execute(
            select(AnalysisResult.session_id, AnalysisResult.id, AnalysisResult.verdict_status)
            .where(AnalysisResult.session_id.in_(ids), AnalysisResult.is_current.is_(True))
            .order_by(AnalysisResult.id)
        ).all()
        current = {sid: (rid, verdict) for sid, rid, verdict in rows}
    user_ids = {x.requested_by_id for x in sessions if x.requested_by_id is not None}
    names: dict[int, str] = {}
    if user_ids:
        named = s.execute(select(User.id, User.name).where(User.id.in_(user_ids))).all()
        names = {uid: name for uid, name in named}
    return SessionFacts(current=current, user_names=names, reviews=review_states(s, ids))


def running_sessions(s: Session, device_ids: Sequence[int]) -> dict[int, QASession]:
    """Each device's newest queued, running or analyzing session (devices without one are
    left out)."""
    if not device_ids:
        return {}
    q = (
        select(QASession)
        .where(QASession.device_id.in_(list(device_ids)), QASession.status.in_(ACTIVE_STATUSES))
        .order_by(QASession.created_at, QASession.id)
    )
    return {r.device_id: r for r in s.scalars(q)}  # the newest wins


def active_session_on_phantom(s: Session, phantom_id: int) -> QASession | None:
    q = select(QASession).where(
        QASession.phantom_id == phantom_id, QASession.status.in_(ACTIVE_STATUSES)
    )
    return s.scalars(q.limit(1)).first()
