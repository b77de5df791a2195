"""Phantom leases on both engines: one winner per phantom, expiry, takeover, abort."""

from __future__ import annotations

import datetime as dt
import threading

from sqlalchemy.exc import OperationalError

from app.storage import leases
from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.models import QASession, utcnow
from tests.db_factories import add_device, add_phantom


def _sessions(db: Database, n: int) -> tuple[int, list[int]]:
    with db.transaction() as s:
        did, pid = add_device(s).id, add_phantom(s).id
        ids = [
            repo.create_session(
                s, device_id=did, phantom_id=pid, profile_name="srs", profile_version=1
            ).id
            for _ in range(n)
        ]
    return pid, ids


def test_concurrent_claims_on_one_phantom_have_one_winner(db: Database) -> None:
    pid, ids = _sessions(db, 8)
    barrier = threading.Barrier(len(ids))
    won: list[int] = []

    def claim(sid: int) -> None:
        barrier.wait()
        for _ in range(50):  # SQLite: a writer that finds the file locked retries
            try:
                with db.transaction() as s:
                    if leases.acquire(s, session_id=sid, phantom_id=pid, owner=f"p{sid}"):
                        won.append(sid)
                return
            except OperationalError:
                continue

    threads = [threading.Thread(target=claim, args=(sid,)) for sid in ids]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert len(won) == 1
    with db.session() as s:
        held = leases.holder(s, pid)
        assert held is not None and held.session_id == won[0] and held.owner == f"p{won[0]}"


def test_an_expired_lease_is_taken_over_and_its_session_interrupted(db: Database) -> None:
    pid, (old, new) = _sessions(db, 2)
    t0 = utcnow()
    with db.transaction() as s:
        assert leases.acquire(s, session_id=old, phantom_id=pid, owner="gone", ttl_s=1, now=t0)
        repo.set_status(s, old, "running")
    later = t0 + dt.timedelta(seconds=0.5)
    with db.transaction() as s:  # still live: refused, and renewing it works for its owner
        assert not leases.acquire(s, session_id=new, phantom_id=pid, owner="me", now=later)
        assert [h.session_id for h in leases.renew(s, "gone", ttl_s=1, now=later)] == [old]
        assert leases.renew(s, "me", now=later) == []
    expired = later + dt.timedelta(seconds=1.5)
    with db.transaction() as s:
        assert leases.renew(s, "gone", now=expired) == []  # too late: not revived
        assert leases.acquire(s, session_id=new, phantom_id=pid, owner="me", now=expired)
        assert leases.unleased_active_sessions(s, pid) == [old]
        assert leases.interrupt(s, old, "the server stopped")
    with db.session() as s:
        assert s.get(QASession, old).status == "interrupted"
        assert leases.holder(s, pid).session_id == new


def test_abort_is_recorded_only_on_a_live_lease_and_reaping_is_once(db: Database) -> None:
    pid, (sid,) = _sessions(db, 1)
    t0 = utcnow()
    with db.transaction() as s:
        assert leases.acquire(s, session_id=sid, phantom_id=pid, owner="a", ttl_s=2, now=t0)
        repo.set_status(s, sid, "running")
        assert leases.request_abort(s, sid, "first", now=t0)
        assert leases.request_abort(s, sid, "second", now=t0)  # the first reason stays
        assert [(h.session_id, h.abort_reason) for h in leases.renew(s, "a", now=t0)] == [
            (sid, "first")
        ]
    gone = t0 + dt.timedelta(seconds=10)
    with db.transaction() as s:
        assert not leases.request_abort(s, sid, "late", now=gone)
        assert leases.reap_expired(s, now=gone) == [sid]
        assert leases.reap_expired(s, now=gone) == []
    with db.session() as s:
        assert s.get(QASession, sid).status == "interrupted"
        assert leases.lease_of(s, sid) is None
