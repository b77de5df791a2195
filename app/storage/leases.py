"""Session leases and the event relay: the rules that must hold across processes.

A lease says which process runs a session. It is taken in the transaction that creates
(or submits) the session, by one conditional statement whose row count decides, so two
processes racing for one phantom cannot both win, on SQLite or PostgreSQL:

    INSERT INTO session_leases (...) VALUES (...)
    ON CONFLICT (phantom_id) DO UPDATE SET ... WHERE session_leases.expires_at < :now
    RETURNING id                     -- a row: this session holds the phantom; none: busy

The owner renews its leases every heartbeat (:func:`renew`); a lease past ``expires_at``
belongs to a process that is gone, and whoever notices first (:func:`reap_expired`, or a
new session taking the phantom over) marks its session ``interrupted``. An abort is
written into the lease (:func:`request_abort`); the owner reads it back with its next
heartbeat and stops the phantom.

Times are the hosts' UTC clocks: processes on several hosts need NTP-synchronised clocks
to within a small fraction of the lease time.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Any

from sqlalchemy import delete, func, select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from app.storage.engine import affected_rows
from app.storage.models import (
    PoseBlock,
    QASession,
    SessionEvent,
    SessionLease,
    utcnow,
)
from app.storage.vocab import ACTIVE_STATUSES, SessionStatus

#: How long a lease lasts without a heartbeat.
DEFAULT_TTL_S = 5.0
#: Imports hold a lease too (so that a restarting process leaves them alone), but nothing
#: renews it when no worker runs in the process: give it the length of a long analysis.
IMPORT_TTL_S = 900.0


@dataclass(frozen=True)
class Held:
    """One lease as its owner sees it at a heartbeat."""

    session_id: int
    abort_reason: str | None


def _insert(s: Session) -> Any:
    return postgresql.insert if s.get_bind().dialect.name == "postgresql" else sqlite.insert


def acquire(
    s: Session,
    *,
    session_id: int,
    phantom_id: int | None,
    owner: str,
    ttl_s: float = DEFAULT_TTL_S,
    now: dt.datetime | None = None,
) -> bool:
    """Take the lease for ``session_id`` (and its phantom); False if another live lease
    holds the phantom. An expired lease on the phantom is taken over."""
    now = now or utcnow()
    values = {
        "session_id": session_id,
        "phantom_id": phantom_id,
        "owner": owner,
        "acquired_at": now,
        "heartbeat_at": now,
        "expires_at": now + dt.timedelta(seconds=ttl_s),
        "abort_reason": None,
        "abort_requested_at": None,
    }
    if phantom_id is None:
        s.add(SessionLease(**values))
        s.flush()
        return True
    stmt = _insert(s)(SessionLease).values(**values)
    stmt = stmt.on_conflict_do_update(
        index_elements=[SessionLease.phantom_id],
        set_={k: stmt.excluded[k] for k in values if k != "phantom_id"},
        where=SessionLease.expires_at < now,
    )
    # RETURNING, not the row count: drivers differ in what they report for an upsert.
    return s.execute(stmt.returning(SessionLease.id)).first() is not None


def holder(s: Session, phantom_id: int) -> SessionLease | None:
    """The lease on a phantom, live or expired."""
    return s.scalars(select(SessionLease).where(SessionLease.phantom_id == phantom_id)).first()


def lease_of(s: Session, session_id: int) -> SessionLease | None:
    return s.scalars(select(SessionLease).where(SessionLease.session_id == session_id)).first()


def renew(
    s: Session, owner: str, ttl_s: float = DEFAULT_TTL_S, now: dt.datetime | None = None
) -> list[Held]:
    """Extend every live lease ``owner`` holds; returns them, with any abort request.

    A lease that expired meanwhile is not revived (another process may already have taken
    its phantom over, or be about to): it is missing from the answer, and its owner must
    stop that session.
    """
    now = now or utcnow()
    s.execute(
        update(SessionLease)
        .where(SessionLease.owner == owner, SessionLease.expires_at >= now)
        .values(heartbeat_at=now, expires_at=now + dt.timedelta(seconds=ttl_s))
    )
    rows = s.execute(
        select(SessionLease.session_id, SessionLease.abort_reason).where(
            SessionLease.owner == owner, SessionLease.expires_at >= now
        )
    ).all()
    return [Held(sid, reason) for sid, reason in rows]


def hand_over(
    s: Session,
    session_id: int,
    from_owner: str,
    to_owner: str,
    ttl_s: float = DEFAULT_TTL_S,
    now: dt.datetime | None = None,
) -> bool:
    """Pass a live lease from ``from_owner`` to ``to_owner`` (a room agent claiming its
    queued session); one conditional update, so of two claimants exactly one wins."""
    now = now or utcnow()
    res = s.execute(
        update(SessionLease)
        .where(
            SessionLease.session_id == session_id,
            SessionLease.owner == from_owner,
            SessionLease.expires_at >= now,
        )
        .values(
            owner=to_owner,
            heartbeat_at=now,
            expires_at=now + dt.timedelta(seconds=ttl_s),
        )
    )
    return affected_rows(res) == 1


def _gone(owner: str) -> str:
    """Why a lease's session is interrupted, from who held the lease."""
    if owner.startswith("agent-queue:"):
        return "no room agent claimed it in time"
    if owner.startswith("agent:"):
        return "the room agent stopped sending heartbeats"
    return "the server stopped"


def release(s: Session, session_id: int, owner: str) -> None:
    """Give a session's lease up (its session has reached a final status)."""
    s.execute(
        delete(SessionLease).where(
            SessionLease.session_id == session_id, SessionLease.owner == owner
        )
    )


def release_any(s: Session, session_id: int) -> None:
    """Remove a session's lease whoever holds it (it is expired, or the session is over)."""
    s.execute(delete(SessionLease).where(SessionLease.session_id == session_id))


def request_abort(s: Session, session_id: int, reason: str, now: dt.datetime | None = None) -> bool:
    """Record an abort for the owner of a live lease to act on; False if there is none."""
    now = now or utcnow()
    res = s.execute(
        update(SessionLease)
        .where(SessionLease.session_id == session_id, SessionLease.expires_at >= now)
        .values(
            abort_reason=func.coalesce(SessionLease.abort_reason, reason),
            abort_requested_at=func.coalesce(SessionLease.abort_requested_at, now),
        )
    )
    return affected_rows(res) == 1


def interrupt(s: Session, session_id: int, why: str) -> bool:
    """Mark an active session ``interrupted`` (its process is gone); False if it was not
    active. The raw data recorded so far stays."""
    from app.storage import repository as repo

    sess = s.get(QASession, session_id)
    if sess is None or sess.status not in ACTIVE_STATUSES:
        return False
    n_blocks = s.scalar(select(func.count()).where(PoseBlock.session_id == session_id))
    was = sess.status
    repo.set_status(
        s,
        session_id,
        SessionStatus.INTERRUPTED,
        reason=(
            f"{why} while the session was {was}; "
            f"the {n_blocks} pose block(s) recorded so far are kept"
        ),
    )
    repo.audit(s, "session.interrupted", "session", session_id, detail={"was": was})
    return True


def reap_expired(s: Session, now: dt.datetime | None = None) -> list[int]:
    """Delete expired leases and mark their sessions ``interrupted``; returns those ids.

    Each lease is claimed by a conditional delete, so two processes reaping at once mark
    a session only once.
    """
    now = now or utcnow()
    rows = s.execute(
        select(SessionLease.id, SessionLease.session_id, SessionLease.owner).where(
            SessionLease.expires_at < now
        )
    ).all()
    marked = []
    for lease_id, sid, owner in rows:
        gone = s.execute(
            delete(SessionLease).where(SessionLease.id == lease_id, SessionLease.expires_at < now)
        )
        if affected_rows(gone) == 1 and interrupt(s, sid, _gone(owner)):
            marked.append(sid)
    return marked


def unleased_active_sessions(s: Session, phantom_id: int | None = None) -> list[int]:
    """Active sessions that no lease covers: their process died (or predates leases)."""
    q = (
        select(QASession.id)
        .outerjoin(SessionLease, SessionLease.session_id == QASession.id)
        .where(QASession.status.in_(ACTIVE_STATUSES), SessionLease.id.is_(None))
    )
    if phantom_id is not None:
        q = q.where(QASession.phantom_id == phantom_id)
    return list(s.scalars(q.order_by(QASession.id)))


# --------------------------------------------------------------------------- event relay


def record_event(s: Session, session_id: int, event: dict[str, Any], origin: str) -> None:
    """Queue an event for the other processes' streams (in the caller's transaction)."""
    s.add(SessionEvent(session_id=session_id, origin=origin, event=event))


def last_event_id(s: Session) -> int:
    return int(s.scalar(select(func.max(SessionEvent.id))) or 0)


def events_since(
    s: Session, after_id: int, limit: int = 1000
) -> list[tuple[int, int, str, dict[str, Any]]]:
    """``(id, session_id, origin, event)`` with ``id > after_id``, in id order."""
    rows = s.execute(
        select(SessionEvent.id, SessionEvent.session_id, SessionEvent.origin, SessionEvent.event)
        .where(SessionEvent.id > after_id)
        .order_by(SessionEvent.id)
        .limit(limit)
    ).all()
    return [(i, sid, origin, ev) for i, sid, origin, ev in rows]


def prune_events(s: Session, older_than_s: float = 600.0) -> int:
    cutoff = utcnow() - dt.timedelta(seconds=older_than_s)
    return affected_rows(s.execute(delete(SessionEvent).where(SessionEvent.at < cutoff)))
