"""The overview's set-based reads give the answers of a plain scan, on both engines.

``schedules.due_items`` finds each device's last QA (and per protocol of its schedules)
by an index walk, and ``reviews.unreviewed_count`` counts from the current results. Both
are checked here against the truth computed in Python from every row.
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import select

from app.storage import repository as repo
from app.storage import schedules as sched
from app.storage.engine import Database
from app.storage.models import QASession, User
from app.storage.repository import add_review, review_states, unreviewed_count
from tests.db_factories import add_device, fake_document

NOW = dt.datetime(2026, 3, 10, 12, 0, tzinfo=dt.UTC)
DAY = dt.timedelta(days=1)


def _session(s, device_id: int, days_ago: float, protocol: str | None = "daily-quick",
             status: str = "completed", result: bool = True) -> int:  # type: ignore[no-untyped-def]  # fmt: skip
    sid = repo.create_session(
        s, device_id=device_id, profile_name="srs", profile_version=1, source="import",
        status=status, protocol_name=protocol, created_at=NOW - days_ago * DAY,
    ).id  # fmt: skip
    if result:
        repo.save_result(s, sid, fake_document([0.1] * 6))
    return sid


def test_last_done_is_the_newest_completed_session_per_device_and_protocol(db: Database) -> None:
    with db.transaction() as s:
        a = add_device(s, "a").id
        b = add_device(s, "b: implicit").id
        c = add_device(s, "c: protocol never run").id
        _session(s, a, 9.0, "paper-2016")
        _session(s, a, 3.0)
        _session(s, a, 5.0)
        # Two at the same instant: the larger id wins, as before.
        _session(s, a, 2.0, "paper-2016")
        _session(s, a, 2.0, "paper-2016")
        _session(s, a, 1.0, status="failed", result=False)  # not done
        _session(s, a, 0.5, "paper-2016", status="aborted", result=False)
        _session(s, a, 4.0, None)  # no protocol: counts for the device only
        _session(s, b, 6.0)
        _session(s, b, 0.25, "paper-2016")
        _session(s, c, 1.5)
        for dev, kw in ((a, {"kind": "daily"}),
                        (a, {"kind": "weekly", "protocol_name": "paper-2016"}),
                        (a, {"kind": "daily", "protocol_name": "daily-quick"}),
                        (a, {"kind": "monthly", "protocol_name": "phantom-x", "active": False}),
                        (c, {"kind": "weekly", "protocol_name": "paper-2016"})):  # fmt: skip
            sched.create_schedule(s, dev, **kw)
    with db.session() as s:
        rows = list(s.scalars(select(QASession).where(QASession.status == "completed")))
        items = sched.due_items(s, now=NOW)

    def truth(device_id: int, protocol: str | None) -> tuple[dt.datetime, int] | None:
        done = [(r.created_at.replace(tzinfo=dt.UTC) if r.created_at.tzinfo is None
                 else r.created_at, r.id) for r in rows
                if r.device_id == device_id and protocol in (None, r.protocol_name)]  # fmt: skip
        return max(done) if done else None

    got = {(i.device_id, i.protocol_name): (i.last_done_at, i.last_session_id) for i in items}
    # The inactive schedule is not due; the others are, the implicit one of b included.
    assert sorted(got, key=str) == sorted(
        [(a, None), (a, "paper-2016"), (a, "daily-quick"), (b, None), (c, "paper-2016")], key=str
    )
    for (device_id, protocol), (at, sid) in got.items():
        want = truth(device_id, protocol)
        assert (at, sid) == (want if want else (None, None)), (device_id, protocol)
    assert got[(c, "paper-2016")] == (None, None)
    # The tie at two days ago: the later insert.
    tied = sorted(r.id for r in rows if r.device_id == a and r.created_at.day == 8)
    assert got[(a, "paper-2016")][1] == tied[-1]
    assert got[(a, None)][1] == tied[-1]


def test_unreviewed_count_matches_the_review_state_of_every_session(db: Database) -> None:
    with db.transaction() as s:
        reviewer = User(name="reviewer", role="physicist", active=True, may_approve_own=True)
        s.add(reviewer)
        a = add_device(s, "a").id
        b = add_device(s, "b").id
        c = add_device(s, "c: no sessions").id
        waiting = [_session(s, a, 1.0), _session(s, b, 2.0)]
        approved = _session(s, a, 3.0)
        rejected = _session(s, b, 4.0)
        commented = _session(s, a, 5.0)
        reanalysed = _session(s, b, 6.0)
        _session(s, a, 7.0, result=False)  # no result: nothing to review
        _session(s, b, 0.5, status="failed", result=False)
        s.flush()
        add_review(s, approved, reviewer, "approve")
        add_review(s, rejected, reviewer, "reject", "redo the calibration")
        add_review(s, commented, reviewer, "comment", "looks fine")  # still unreviewed
        add_review(s, reanalysed, reviewer, "approve")
        repo.save_result(s, reanalysed, fake_document([0.2] * 6))  # a new result: unreviewed
    with db.session() as s:
        sessions = list(s.scalars(select(QASession)))
        states = review_states(s, [r.id for r in sessions])

        def truth(device_ids: list[int]) -> int:
            return sum(1 for r in sessions if r.device_id in device_ids
                       and r.id in states and states[r.id].state == "unreviewed")  # fmt: skip

        assert truth([a, b]) == len(waiting) + 2  # the commented and the re-analysed
        assert unreviewed_count(s) == truth([a, b, c])
        for ids in ([a], [b], [c], [a, b], [a, b, c], []):
            assert unreviewed_count(s, ids) == truth(ids), ids
