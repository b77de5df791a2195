"""Records are append-only in the database itself, and the audit log is a verifiable chain.

Each attack is run with plain SQL on a connection of its own, as a user with write access
to the tables would, on SQLite and on PostgreSQL. The attack must be refused and the
tables must be exactly as before. Tampering with the chain is done the way only a
database superuser can: drop (SQLite) or disable (PostgreSQL) the triggers first; then
``trackqa audit verify`` must name the event.
"""

from __future__ import annotations

import itertools
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DBAPIError

from app.records import document_sha256
from app.storage import repository as repo
from app.storage.audit import event_hash, verify_audit_log
from app.storage.engine import Database
from app.storage.hooks import ImmutableRowError
from app.storage.migrations import init_db
from app.storage.models import AnalysisResult, AuditEvent, Device, ProtocolVersion
from tests.db_factories import add_device

REPO = Path(__file__).resolve().parents[2]
TRACKQA = [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())"]
TABLES = (
    "audit_events", "pose_blocks", "analysis_results", "result_poses", "qa_sessions",
    "protocol_versions", "profile_versions",
)  # fmt: skip


def _document(status: str, pose_status: str) -> dict[str, Any]:
    """A small but well-formed result document (the analysis itself is tested elsewhere)."""
    return {
        "schema": "trackqa.result/1",
        "verdict": {"status": status, "profile": "srs", "profile_version": 1, "reasons": []},
        "evaluation": {
            "poses": [
                {"pose_id": "E1", "phase": "evaluation", "tracked": True, "judged": True,
                 "status": pose_status, "rmse": {"si_mm": 0.61}, "error": {"si_mm": 0.6}},
            ],
            "max_rmse": {"si_mm": 0.61},
        },
        "profile": {"name": "srs", "version": 1},
    }  # fmt: skip


def _seed(db: Database) -> dict[str, int]:
    """A session with two raw blocks, two results (the second current), audit events."""
    import numpy as np

    from app.core.data import FrameSet

    frames = FrameSet(
        t_s=np.arange(5, dtype=float),
        position_mm=np.zeros((5, 3)),
        quat_wxyz=np.tile([1.0, 0, 0, 0], (5, 1)),
        valid=np.ones(5, dtype=bool),
    )
    with db.transaction() as s:
        dev = add_device(s)
        sess = repo.create_session(
            s, device_id=dev.id, profile_name="srs", profile_version=1, status="completed"
        )
        repo.save_pose_block(s, sess.id, frames, pose_id="E1", phase="evaluation",
                             intended=[0, 0, 0, 0, 0, 0], t_start_s=0, t_end_s=4)  # fmt: skip
        repo.save_pose_block(s, sess.id, frames)
        first = repo.save_result(s, sess.id, _document("tolerance", "tolerance"))
        first_id = first.id
    with db.transaction() as s:
        second = repo.save_result(s, sess.id, _document("tolerance", "tolerance"))
        repo.audit(s, "device.note", "device", dev.id, detail={"n": 1})
    return {"session": sess.id, "first": first_id, "second": second.id, "device": dev.id}


def _snapshot(db: Database) -> dict[str, list[tuple[Any, ...]]]:
    with db.engine.connect() as conn:
        return {
            t: [tuple(map(str, r)) for r in conn.execute(text(f"SELECT * FROM {t} ORDER BY id"))]
            for t in TABLES
        }


def _refused(db: Database, sql: str, match: str) -> None:
    with db.engine.connect() as conn, pytest.raises(DBAPIError, match=match):
        conn.execute(text(sql))
        conn.commit()


ATTACKS_BOTH = [
    ("UPDATE analysis_results SET verdict_status = 'ok'", "analysis_results rows are never upd"),
    ("UPDATE analysis_results SET document = '{}'", "analysis_results rows are never updated"),
    ("UPDATE analysis_results SET content_sha256 = NULL", "analysis_results rows are never upd"),
    ("DELETE FROM analysis_results", "analysis_results rows are never deleted"),
    ("UPDATE result_poses SET status = 'ok'", "result_poses rows are never updated"),
    ("DELETE FROM result_poses", "result_poses rows are never deleted"),
    ("DELETE FROM pose_blocks", "pose_blocks rows are never deleted"),
    ("UPDATE pose_blocks SET frames = frames", "pose_blocks rows are never updated"),
    ("DELETE FROM audit_events", "audit_events rows are never deleted"),
    ("UPDATE audit_events SET action = 'x'", "audit_events rows are never updated"),
    ("DELETE FROM qa_sessions", "never deleted"),  # the cascade reaches the raw blocks
    # results reference these versions instead of copying them (migration 0009)
    ("UPDATE protocol_versions SET definition = '{}'", "protocol_versions rows are never upd"),
    ("DELETE FROM protocol_versions", "protocol_versions rows are never deleted"),
    ("UPDATE profile_versions SET version = version + 100", "profile_versions rows are never"),
    ("DELETE FROM profile_versions", "profile_versions rows are never deleted"),
    ("UPDATE analysis_results SET profile_version_id = 1", "analysis_results rows are never"),
]

ATTACKS_SQLITE = [
    (
        "INSERT OR REPLACE INTO profile_versions (id, name, version, definition, builtin, "
        "created_at) SELECT id, name, version, '{}', builtin, created_at FROM profile_versions",
        "profile_versions rows are never replaced",
    ),
    # REPLACE deletes the row it collides with, without firing DELETE triggers by default.
    (
        "INSERT OR REPLACE INTO audit_events (id, at, action, entity, detail, hash) "
        "VALUES (1, '2026-01-01 00:00:00.000000', 'forged', 'user', '{}', 'x')",
        "audit_events rows are never replaced",
    ),
    (
        'REPLACE INTO pose_blocks (id, session_id, "index", n_frames, frames, created_at) '
        "SELECT 999, session_id, \"index\", 0, x'', created_at FROM pose_blocks LIMIT 1",
        "pose_blocks rows are never replaced",
    ),
    (
        "INSERT OR REPLACE INTO analysis_results SELECT id, session_id, created_at, created_by_id,"
        " software_version, method, reference, document, summary, 'ok', profile_name, "
        "profile_version, protocol_snapshot, profile_snapshot, is_current, content_sha256, "
        "protocol_version_id, profile_version_id FROM analysis_results",
        "analysis_results rows are never (replaced|updated)",
    ),
    (
        "INSERT OR REPLACE INTO result_poses (id, result_id, pose_id, phase, tracked, judged, "
        "status) SELECT id, result_id, pose_id, phase, tracked, judged, 'ok' FROM result_poses",
        "result_poses rows are never replaced",
    ),
    # An upsert is an UPDATE in disguise.
    (
        "INSERT INTO audit_events (id, at, action, entity, detail, hash) VALUES "
        "(1, '2026-01-01 00:00:00.000000', 'x', 'user', '{}', 'x') "
        "ON CONFLICT (id) DO UPDATE SET action = 'forged'",
        "audit_events rows are never",
    ),
]

ATTACKS_POSTGRES = [
    ("TRUNCATE protocol_versions CASCADE", "rows are never truncated"),
    ("TRUNCATE audit_events", "audit_events rows are never truncated"),
    ("TRUNCATE pose_blocks", "pose_blocks rows are never truncated"),
    ("TRUNCATE result_poses, analysis_results CASCADE", "rows are never truncated"),
    ("TRUNCATE qa_sessions CASCADE", "rows are never truncated"),
    ("INSERT INTO audit_events (id, at, action, entity, detail, hash) VALUES "
     "(1, now(), 'x', 'user', '{}', 'x') ON CONFLICT (id) DO UPDATE SET action = 'forged'",
     "audit_events rows are never updated"),
]  # fmt: skip


def test_every_attack_on_the_records_is_refused_and_changes_nothing(db: Database) -> None:
    ids = _seed(db)
    before = _snapshot(db)
    assert len(before["pose_blocks"]) == 2 and len(before["analysis_results"]) == 2
    attacks = ATTACKS_BOTH + (ATTACKS_SQLITE if db.dialect == "sqlite" else ATTACKS_POSTGRES)
    for sql, match in attacks:
        _refused(db, sql, match)
        assert _snapshot(db) == before, f"{sql!r} changed the records"
    # The ORM refuses the same before the database sees it.
    with db.session() as s:
        res = s.get(AnalysisResult, ids["second"])
        assert res is not None
        res.verdict_status = "ok"
        with pytest.raises(ImmutableRowError, match="only is_current"):
            s.flush()
        s.rollback()
        s.delete(s.get(AnalysisResult, ids["first"]))
        with pytest.raises(ImmutableRowError, match="never deleted"):
            s.flush()
        s.rollback()
        version = s.scalars(select(ProtocolVersion).limit(1)).one()
        version.definition = {"name": "edited"}
        with pytest.raises(ImmutableRowError, match="ProtocolVersion rows are never modified"):
            s.flush()
    assert _snapshot(db) == before


def test_sqlite_replace_is_refused_even_without_recursive_triggers(tmp_path: Path) -> None:
    """The application turns ``recursive_triggers`` on; a plain sqlite3 connection does not,
    and the schema's insert checks still refuse REPLACE. (SQLite only: PostgreSQL has no
    REPLACE.)"""
    init_db(f"sqlite:///{tmp_path / 'replace.db'}")
    db = Database(f"sqlite:///{tmp_path / 'replace.db'}")
    try:
        _seed(db)
        before = _snapshot(db)
        path = make_url(db.url).database
        conn = sqlite3.connect(str(path))
        try:
            assert conn.execute("PRAGMA recursive_triggers").fetchone() == (0,)
            with pytest.raises(sqlite3.IntegrityError, match="never replaced"):
                conn.execute(
                    "INSERT OR REPLACE INTO audit_events (id, at, action, entity, detail, hash) "
                    "VALUES (1, '2026-01-01 00:00:00.000000', 'forged', 'user', '{}', 'x')"
                )
            conn.rollback()
        finally:
            conn.close()
        assert _snapshot(db) == before
        with db.engine.connect() as c:
            assert c.execute(text("PRAGMA recursive_triggers")).scalar() == 1
    finally:
        db.dispose()


def test_only_the_current_flag_of_a_result_may_change_and_one_is_current(db: Database) -> None:
    ids = _seed(db)
    sid, first, second = ids["session"], ids["first"], ids["second"]
    with db.engine.begin() as conn:  # moving the flag is allowed ...
        conn.execute(text(f"UPDATE analysis_results SET is_current = false WHERE id = {second}"))
        conn.execute(text(f"UPDATE analysis_results SET is_current = true WHERE id = {first}"))
    # ... but never to two current results of one session (the partial unique index).
    with db.engine.connect() as conn, pytest.raises(DBAPIError, match=r"(?i)unique|one current"):
        conn.execute(text(f"UPDATE analysis_results SET is_current = true WHERE id = {second}"))
    if db.dialect == "sqlite":  # and UPDATE OR REPLACE must not delete the other one
        _refused(
            db,
            f"UPDATE OR REPLACE analysis_results SET is_current = 1 WHERE id = {second}",
            "one current result",
        )
    with db.session() as s:
        rows = repo.list_results(s, sid)
        assert [(r.id, r.is_current) for r in rows] == [(first, True), (second, False)]


def test_results_carry_a_content_hash_of_their_document(db: Database) -> None:
    ids = _seed(db)
    with db.session() as s:
        for rid in (ids["first"], ids["second"]):
            res = s.get(AnalysisResult, rid)
            assert res is not None and res.content_sha256 is not None
            assert len(res.content_sha256) == 64
            assert res.document["content_sha256"] == res.content_sha256
            assert document_sha256(res.document) == res.content_sha256
            # The hash is of the content: another verdict gives another hash.
            changed = {**res.document, "verdict": {**res.document["verdict"], "status": "ok"}}
            assert document_sha256(changed) != res.content_sha256


# --------------------------------------------------------------------------- the chain


def _events(db: Database) -> list[AuditEvent]:
    with db.session() as s:
        return list(s.query(AuditEvent).order_by(AuditEvent.id))


def test_events_are_chained_in_id_order(db: Database) -> None:
    with db.transaction() as s:
        a = repo.audit(s, "device.create", "device", 1, detail={"name": "x"})
        assert a.id is None  # written when the transaction commits
        s.add(AuditEvent(action="direct", entity="device", entity_id="1"))  # also chained
    with db.transaction() as s:
        repo.audit(s, "session.create", "session", 5, detail={"n": 0.5})
    with db.session() as s:  # rolled back: no event
        repo.audit(s, "never", "session", 5)
        s.add(Device(name="rolled-back", kind="ir"))
        s.flush()
        s.rollback()
    events = _events(db)
    assert [e.action for e in events] == ["device.create", "direct", "session.create"]
    assert events[0].prev_hash is None
    for before, ev in itertools.pairwise(events):
        assert ev.prev_hash == before.hash
    for ev in events:
        assert ev.hash == event_hash(ev)
    with db.session() as s:
        report = verify_audit_log(s)
    assert report.ok and report.n_events == 3 and report.head_hash == events[-1].hash


def test_unchained_insert_is_refused(db: Database) -> None:
    _refused(
        db,
        "INSERT INTO audit_events (at, action, entity, detail) "
        "VALUES ('2026-01-01 00:00:00', 'forged', 'user', '{}')",
        "chain hash",
    )


_WRITER = """
import sys, time
from app.storage.engine import Database
from app.storage.migrations import init_db
from app.storage import repository as repo
db = Database(sys.argv[1])
db.engine.connect().close()
time.sleep(max(0.0, float(sys.argv[4]) - time.time()))  # all start together
for i in range(int(sys.argv[3])):
    with db.transaction() as s:
        repo.audit(s, "load.test", "writer", sys.argv[2], detail={"i": i})
    time.sleep(0.005)  # let the others in: SQLite's lock is not fair
db.dispose()
"""


def test_several_processes_keep_one_linear_chain(db: Database) -> None:
    """Four processes append 20 events each, at the same time: one chain, 80 links."""
    n_proc, n_each = 4, 20
    start_at = str(time.time() + 4.0)
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _WRITER, db.url, str(k), str(n_each), start_at], cwd=REPO
        )
        for k in range(n_proc)
    ]
    assert [p.wait(180) for p in procs] == [0] * n_proc
    events = _events(db)
    assert len(events) == n_proc * n_each
    writers = [e.entity_id for e in events]
    switches = sum(a != b for a, b in itertools.pairwise(writers))
    assert switches > n_proc, "the writers did not interleave; the test proves nothing"
    with db.session() as s:
        report = verify_audit_log(s)
    assert report.ok, report.message
    assert report.n_events == n_proc * n_each
