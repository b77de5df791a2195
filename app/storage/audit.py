"""The audit log: one writer, a hash chain, and its verification.

Every event is written by :func:`audit` (the only writer). An event is not inserted when
:func:`audit` is called but when its transaction commits: :func:`seal_pending` runs in
``before_commit`` (installed on the project's sessionmaker by :mod:`app.storage.hooks`),
flushes everything else first, then takes the chain lock, reads the
last event's hash and inserts the pending events with

* ``prev_hash``: the previous event's ``hash`` (NULL for the first event);
* ``hash``: SHA-256 of the canonical JSON (:func:`app.records.canonical_json`) of the event's id,
  time, user, action, entity, entity id, detail and ``prev_hash``.

The chain lock is taken last, after every other lock of the transaction, so it cannot be
part of a deadlock; it is held only for the commit. PostgreSQL: a transaction-scoped
advisory lock. SQLite: the database write lock, which a no-op ``UPDATE`` acquires when the
transaction has not written yet. With several processes writing, the chain stays linear:
event ``n`` always links to event ``n - 1`` in id order.

:func:`verify_chain` walks the log in id order and names the first event that was edited,
deleted (its successor's link is broken) or inserted (out of the chain). The chain has no
secret: someone able to drop the triggers and recompute every later hash could rewrite it
unnoticed, so note the head hash that ``trackqa audit verify`` prints somewhere else (a
QA record, a ticket) to anchor it.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select, text
from sqlalchemy.orm import Session

from app.core.jsonsafe import plain_json
from app.records import canonical_json, sha256_hex
from app.storage.models import AuditEvent, utcnow

#: ``Session.info`` key of the events waiting for their transaction to commit.
_PENDING = "trackqa.audit_pending"
#: The advisory lock that serialises audit writers on PostgreSQL ("tqaaudit" in ASCII).
AUDIT_LOCK_KEY = 0x7471_6161_7564_6974


def _time_text(at: dt.datetime) -> str:
    if at.tzinfo is None:
        at = at.replace(tzinfo=dt.UTC)
    return at.astimezone(dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def event_content(ev: AuditEvent) -> dict[str, Any]:
    """What an event's hash covers."""
    return {
        "id": ev.id,
        "at": _time_text(ev.at),
        "user_id": ev.user_id,
        "action": ev.action,
        "entity": ev.entity,
        "entity_id": ev.entity_id,
        "detail": ev.detail,
        "prev_hash": ev.prev_hash,
    }


def event_hash(ev: AuditEvent) -> str:
    return sha256_hex(event_content(ev))


# --------------------------------------------------------------------------- the writer


def audit(
    s: Session,
    action: str,
    entity: str,
    entity_id: object | None = None,
    *,
    user_id: int | None = None,
    detail: dict[str, Any] | None = None,
) -> AuditEvent:
    """Append an event to the audit log; it is chained and inserted when ``s`` commits.

    The returned event has no ``id`` until then. A rolled-back transaction writes none of
    its events: an event records something that happened, so commit it with the change it
    describes (or on its own, for a refusal).
    """
    ev = AuditEvent(
        at=utcnow(),
        user_id=user_id,
        action=action,
        entity=entity,
        entity_id=None if entity_id is None else str(entity_id),
        detail=plain_json(detail or {}),
    )
    # Fail now, in the caller, if the detail is not JSON; not at commit time.
    canonical_json(ev.detail)
    s.info.setdefault(_PENDING, []).append(ev)
    return ev


def collect_added_events(session: Session, *_: Any) -> None:
    """``before_flush``: an AuditEvent added directly (``s.add``) waits for the commit too."""
    for obj in list(session.new):
        if isinstance(obj, AuditEvent) and obj.hash is None:
            session.expunge(obj)
            if obj.at is None:
                obj.at = utcnow()
            obj.detail = plain_json(obj.detail or {})
            session.info.setdefault(_PENDING, []).append(obj)


def _lock_chain(session: Session) -> None:
    dialect = session.get_bind().dialect.name
    if dialect == "postgresql":
        session.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": AUDIT_LOCK_KEY})
    elif dialect == "sqlite":
        # Takes the write lock (a no-op write), so no other process appends between our
        # read of the last hash and our insert. Matches no row: no trigger fires.
        session.execute(text("UPDATE audit_events SET id = id WHERE 0"))


def _next_ids(session: Session, n: int, last_id: int) -> list[int]:
    if session.get_bind().dialect.name == "postgresql":
        rows = session.execute(
            text(
                "SELECT nextval(pg_get_serial_sequence('audit_events', 'id')) "
                "FROM generate_series(1, :n)"
            ),
            {"n": n},
        ).scalars()
        ids = sorted(int(i) for i in rows)
        if ids[0] > last_id:
            return ids
        # The sequence lags behind ids written explicitly: move it past them.
        session.execute(
            text("SELECT setval(pg_get_serial_sequence('audit_events', 'id'), :v)"),
            {"v": last_id + n},
        )
    return list(range(last_id + 1, last_id + n + 1))


def seal_pending(session: Session) -> None:
    """``before_commit``: insert the transaction's events at the end of the chain."""
    # Every other change first (this also collects events added with ``s.add``): the chain
    # lock must be the last lock the transaction takes.
    session.flush()
    pending: list[AuditEvent] = session.info.pop(_PENDING, None) or []
    if not pending:
        return
    _lock_chain(session)
    last = session.execute(
        select(AuditEvent.id, AuditEvent.hash).order_by(AuditEvent.id.desc()).limit(1)
    ).first()
    last_id, prev = (int(last[0]), last[1]) if last is not None else (0, None)
    for ev, new_id in zip(pending, _next_ids(session, len(pending), last_id), strict=True):
        ev.id = new_id
        ev.prev_hash = prev
        ev.hash = prev = event_hash(ev)
        session.add(ev)
    session.flush()


def drop_pending(session: Session, *_: Any) -> None:
    session.info.pop(_PENDING, None)


# --------------------------------------------------------------------------- verification


@dataclass
class ChainReport:
    """The outcome of :func:`verify_chain`: ``ok``, or the first broken event and why."""

    n_events: int
    head_hash: str | None
    ok: bool = True
    event_id: int | None = None
    problem: str | None = None  # "edited" | "deleted" | "inserted" | "unsealed"
    message: str = ""


def verify_chain(events: Iterable[AuditEvent]) -> ChainReport:
    """Check the chain over ``events`` given in id order; stops at the first fault.

    * ``edited``: the event's hash does not match its content;
    * ``deleted``: the event is intact but links to a hash that is not its predecessor's
      (the event(s) between them are gone);
    * ``inserted``: the event after it links past it, to the hash before it;
    * ``unsealed``: the event has no hash at all (inserted around the writer).
    """
    prev: AuditEvent | None = None
    before_prev_hash: str | None = None
    n = 0
    for ev in events:
        n += 1
        if ev.hash is None:
            return ChainReport(n, prev.hash if prev else None, False, ev.id, "unsealed",
                               f"event {ev.id} has no hash: it was inserted around the "
                               "audit writer")  # fmt: skip
        content_ok = event_hash(ev) == ev.hash
        expected = prev.hash if prev is not None else None
        if ev.prev_hash == expected and not content_ok:
            return ChainReport(n, expected, False, ev.id, "edited",
                               f"event {ev.id} was edited: its content no longer matches "
                               "its hash")  # fmt: skip
        if ev.prev_hash != expected:
            if prev is not None and ev.prev_hash == before_prev_hash:
                return ChainReport(n, before_prev_hash, False, prev.id, "inserted",
                                   f"event {prev.id} was inserted out of order: event "
                                   f"{ev.id} links past it")  # fmt: skip
            if not content_ok:
                return ChainReport(n, expected, False, ev.id, "edited",
                                   f"event {ev.id} was edited: neither its content nor its "
                                   "link match")  # fmt: skip
            if prev is None:
                where = f"the event(s) before event {ev.id} were deleted"
            else:
                gap = list(range(prev.id + 1, ev.id))
                missing = f" (missing id {', '.join(map(str, gap[:10]))})" if gap else ""
                where = f"the event(s) between {prev.id} and {ev.id} were deleted{missing}"
            return ChainReport(n, expected, False, ev.id, "deleted",
                               f"{where}: event {ev.id} links to a hash that is not its "
                               "predecessor's")  # fmt: skip
        before_prev_hash = expected
        prev = ev
    head = prev.hash if prev is not None else None
    return ChainReport(n, head, True, message=f"{n} audit event(s), chain intact")


def verify_audit_log(s: Session) -> ChainReport:
    """:func:`verify_chain` over the whole log of the database behind ``s``."""
    rows = s.scalars(select(AuditEvent).order_by(AuditEvent.id).execution_options(yield_per=500))
    return verify_chain(rows)
