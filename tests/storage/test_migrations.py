"""Migrations: upgrade from empty, downgrade to base, and agreement with the models."""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, text

from app.storage.engine import Database
from app.storage.hooks import ImmutableRowError
from app.storage.migrations import downgrade_db, init_db
from app.storage.models import AuditEvent, Base, Device, PoseBlock, QASession

EXPECTED_TABLES = {t.name for t in Base.metadata.sorted_tables}


def _tables(url: str) -> set[str]:
    db = Database(url)
    try:
        return set(inspect(db.engine).get_table_names()) - {"alembic_version"}
    finally:
        db.dispose()


def test_upgrade_from_empty_then_downgrade_to_base(empty_db_url: str) -> None:
    assert _tables(empty_db_url) == set()
    init_db(empty_db_url)
    assert _tables(empty_db_url) == EXPECTED_TABLES
    init_db(empty_db_url)  # idempotent: already at head
    downgrade_db(empty_db_url, "base")
    assert _tables(empty_db_url) == set()
    init_db(empty_db_url)  # and up again from base
    assert _tables(empty_db_url) == EXPECTED_TABLES


def test_models_and_migrations_agree(db_url: str) -> None:
    db = Database(db_url)
    try:
        with db.engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            diff = compare_metadata(ctx, Base.metadata)
    finally:
        db.dispose()
    assert diff == [], f"models and migrations differ: {diff}"


def test_the_agreement_check_sees_a_drifted_model(db_url: str) -> None:
    """The comparison above is not vacuous: a column the migrations lack is reported."""
    from sqlalchemy import Column, Integer, MetaData

    drifted = MetaData(naming_convention=Base.metadata.naming_convention)
    for table in Base.metadata.sorted_tables:
        table.to_metadata(drifted)
    drifted.tables["devices"].append_column(Column("warp_factor", Integer, nullable=True))
    db = Database(db_url)
    try:
        with db.engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            diff = compare_metadata(ctx, drifted)
    finally:
        db.dispose()
    assert [(d[0], d[3].name) for d in diff] == [("add_column", "warp_factor")]


def test_sqlite_pragmas(db_url: str) -> None:
    db = Database(db_url)
    try:
        with db.engine.connect() as conn:
            if db.dialect == "sqlite":
                assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
                assert conn.execute(text("PRAGMA foreign_keys")).scalar() == 1
                assert conn.execute(text("PRAGMA mmap_size")).scalar() > 0
            else:
                assert db.dialect == "postgresql"
    finally:
        db.dispose()


def _block(session_id: int) -> PoseBlock:
    return PoseBlock(session_id=session_id, index=0, n_frames=0, frames=b"")


def test_raw_blocks_and_audit_are_immutable(db: Database) -> None:
    with db.transaction() as s:
        dev = Device(name="d", kind="ir")
        s.add(dev)
        s.flush()
        sess = QASession(device_id=dev.id, profile_name="srs", profile_version=1)
        s.add(sess)
        s.flush()
        s.add(_block(sess.id))
        s.add(AuditEvent(action="create", entity="device", entity_id=str(dev.id)))
    with db.session() as s:
        block = s.query(PoseBlock).one()
        block.n_frames = 5
        with pytest.raises(ImmutableRowError):
            s.flush()
        s.rollback()
        ev = s.query(AuditEvent).one()
        s.delete(ev)
        with pytest.raises(ImmutableRowError):
            s.flush()
        s.rollback()
    # Below the ORM, the database refuses too (triggers), on both backends.
    from sqlalchemy.exc import DBAPIError

    for sql, verb in (
        ("UPDATE pose_blocks SET n_frames = 7", "pose_blocks rows are never updated"),
        ("UPDATE audit_events SET action = 'x'", "audit_events rows are never updated"),
        ("DELETE FROM audit_events", "audit_events rows are never deleted"),
        # versions are referenced by results instead of copied (0009): they never change
        ("UPDATE protocol_versions SET definition = '{}'", "protocol_versions rows are never"),
        ("DELETE FROM profile_versions", "profile_versions rows are never deleted"),
    ):
        with db.engine.connect() as conn, pytest.raises(DBAPIError, match=verb):
            conn.execute(text(sql))
    # ... and a session with raw data cannot be deleted either: the cascade would delete
    # its blocks, which the triggers refuse (records are append-only).
    with db.engine.connect() as conn, pytest.raises(DBAPIError, match="never deleted"):
        conn.execute(text("DELETE FROM qa_sessions"))
    with db.session() as s:
        assert s.query(PoseBlock).count() == 1
        assert s.query(QASession).count() == 1


def test_0002_chains_existing_events_demotes_duplicate_currents_and_downgrades(
    empty_db_url: str,
) -> None:
    """Data written before 0002 (no hashes, two current results of one session, as
    concurrent re-analyses left them) is chained, hashed and repaired by the upgrade."""
    from alembic import command

    from app.records import document_sha256
    from app.storage.audit import verify_audit_log
    from app.storage.migrations import alembic_config
    from app.storage.models import AnalysisResult

    command.upgrade(alembic_config(empty_db_url), "0001")
    db = Database(empty_db_url)
    try:
        with db.engine.begin() as conn:
            conn.execute(text("INSERT INTO devices (id, name, kind, vendor, model, serial, room, "
                              "active, created_at) VALUES (1, 'd', 'ir', '', '', '', '', true, "
                              "'2026-01-01 00:00:00')"))  # fmt: skip
            conn.execute(text("INSERT INTO qa_sessions (id, device_id, profile_name, "
                              "profile_version, created_at, conditions, analysis_options, "
                              "status, source) VALUES (1, 1, 'srs', 1, '2026-01-01 00:00:00', "
                              "'{}', '{}', 'completed', 'import')"))  # fmt: skip
            for rid in (1, 2):
                conn.execute(
                    text("INSERT INTO analysis_results (id, session_id, created_at, "
                         "software_version, method, reference, document, summary, "
                         "verdict_status, profile_name, profile_version, profile_snapshot, "
                         "is_current) VALUES (:id, 1, '2026-01-01 00:00:00', '0.1', 'joint', "
                         "'intended', :doc, '{}', 'ok', 'srs', 1, '{}', true)"),
                    {"id": rid, "doc": f'{{"verdict": {{"status": "ok"}}, "n": {rid}}}'},
                )  # fmt: skip
            for i in range(3):
                conn.execute(
                    text("INSERT INTO audit_events (at, action, entity, entity_id, detail) "
                         "VALUES (:at, 'device.update', 'device', '1', :d)"),
                    {"at": f"2026-01-01 00:00:0{i}", "d": f'{{"i": {i}}}'},
                )  # fmt: skip
        init_db(empty_db_url)  # 0001 -> head
        with db.session() as s:
            report = verify_audit_log(s)
            assert report.ok and report.n_events == 3, report.message
            results = s.query(AnalysisResult).order_by(AnalysisResult.id).all()
            assert [r.is_current for r in results] == [False, True]  # the newest stays
            for r in results:
                assert r.content_sha256 == document_sha256(r.document)
        downgrade_db(empty_db_url, "0001")
        with db.engine.connect() as conn:
            columns = {c["name"] for c in inspect(conn).get_columns("audit_events")}
            assert "hash" not in columns and "prev_hash" not in columns
        from sqlalchemy.exc import DBAPIError

        with db.engine.connect() as conn, pytest.raises(DBAPIError, match="never updated"):
            conn.execute(text("UPDATE audit_events SET action = 'x'"))  # 0001's triggers
        init_db(empty_db_url)  # and up again
        with db.session() as s:
            assert verify_audit_log(s).ok
    finally:
        db.dispose()
