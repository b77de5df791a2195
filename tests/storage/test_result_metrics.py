"""``result_metrics``: each result's summary numbers, written with the result, backfilled by
migration 0011 and append-only like the result; trends and the overview read them."""

from __future__ import annotations

import datetime as dt
import json

import pytest
from sqlalchemy import select, text
from sqlalchemy.exc import DBAPIError

from app.core.analysis import TrackingQA
from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.storage import repository as repo
from app.storage.db import Database, alembic_config, init_db
from app.storage.models import ImmutableRowError, MetricName, ResultMetric
from tests.db_factories import add_device, fake_document

UTC = dt.UTC


def _stored(db: Database, result_id: int) -> dict[str, float]:
    with db.session() as s:
        rows = s.execute(
            select(MetricName.name, ResultMetric.value)
            .join(MetricName, MetricName.id == ResultMetric.metric_id)
            .where(ResultMetric.result_id == result_id)
        ).all()
    return {str(n): float(v) for n, v in rows}


def _session(s, device_id: int, at: dt.datetime) -> int:  # type: ignore[no-untyped-def]
    return repo.create_session(
        s, device_id=device_id, profile_name="srs", profile_version=1, source="import",
        status="completed", created_at=at,
    ).id  # fmt: skip


def test_save_result_writes_every_summary_number(db: Database) -> None:
    sim = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=2)
    doc = TrackingQA(sim.poses, sim.frames).analyze().to_dict()
    at = dt.datetime(2026, 3, 1, 7, 30, tzinfo=UTC)
    with db.transaction() as s:
        dev = add_device(s).id
        real = repo.save_result(s, _session(s, dev, at), doc)
        real_id, real_summary = real.id, dict(real.summary)
        names_before = dict(s.execute(select(MetricName.name, MetricName.id)).all())
        other = fake_document([0.1, 0.2, 0.3, 0.01, 0.02, 0.03])
        other["evaluation"]["table_i"].append({"group": "new-group", "rmse": {"si_mm": 0.5}})
        fake = repo.save_result(s, _session(s, dev, at + dt.timedelta(days=1)), other)
        fake_id, fake_summary = fake.id, dict(fake.summary)
        names_after = dict(s.execute(select(MetricName.name, MetricName.id)).all())
    assert len(real_summary) > 20
    assert _stored(db, real_id) == real_summary  # every number, bit for bit
    assert _stored(db, fake_id) == fake_summary
    assert "table_i.new-group.si_mm" in names_after
    # A name is numbered once: the second result reuses the first one's numbers.
    assert {k: names_after[k] for k in names_before} == names_before
    with db.session() as s:
        assert repo.metric_ids(s, ["max_rmse.si_mm"]) == {
            "max_rmse.si_mm": names_after["max_rmse.si_mm"]
        }


def test_result_metrics_are_append_only(db: Database) -> None:
    with db.transaction() as s:
        dev = add_device(s).id
        sid = _session(s, dev, dt.datetime(2026, 3, 1, tzinfo=UTC))
        repo.save_result(s, sid, fake_document([0.1] * 6))
    with db.session() as s:
        order = (ResultMetric.result_id, ResultMetric.metric_id)
        before = list(s.execute(select(*order, ResultMetric.value).order_by(*order)))
        assert len(before) > 6
        row = s.scalars(select(ResultMetric).limit(1)).one()
        row.value = 9.0
        with pytest.raises(ImmutableRowError):
            s.flush()
        s.rollback()
        name = s.scalars(select(MetricName).limit(1)).one()
        s.delete(name)
        with pytest.raises(ImmutableRowError):
            s.flush()
        s.rollback()
    # Below the ORM the database refuses too, on both engines.
    for sql, verb in (
        ("UPDATE result_metrics SET value = 9", "result_metrics rows are never updated"),
        ("DELETE FROM result_metrics", "result_metrics rows are never deleted"),
        ("UPDATE metric_names SET name = 'x'", "metric_names rows are never updated"),
        ("DELETE FROM metric_names", "metric_names rows are never deleted"),
    ):
        with db.engine.connect() as conn, pytest.raises(DBAPIError, match=verb):
            conn.execute(text(sql))
    if db.dialect == "sqlite":
        with db.engine.connect() as conn, pytest.raises(DBAPIError, match="never replaced"):
            conn.execute(
                text("INSERT OR REPLACE INTO result_metrics (result_id, metric_id, value) "
                     "SELECT result_id, metric_id, 7.0 FROM result_metrics LIMIT 1")
            )  # fmt: skip
    else:
        with db.engine.connect() as conn, pytest.raises(DBAPIError, match="never truncated"):
            conn.execute(text("TRUNCATE result_metrics"))
    with db.session() as s:
        assert list(s.execute(select(*order, ResultMetric.value).order_by(*order))) == before


# Summaries as an older version stored them: numbers (awkward ones too), and entries that
# are not numbers, which the backfill must skip; one summary is not an object at all.
_OLD_SUMMARIES = [
    {"max_rmse.si_mm": 0.30000000000000004, "max_rmse.lr_mm": 5e-324, "verdict.n_judged": 12},
    {"max_rmse.si_mm": 1.7976931348623157e308, "flag": True, "note": "x", "nested": {"a": 1}},
    {"max_rmse.si_mm": 2.0**-30, "table_i.lr5.si_mm": 123456789.0, "none": None},
    [1.5, 2.5],
    {},
]


def test_0011_backfills_the_results_stored_before_it(empty_db_url: str) -> None:
    from alembic import command

    command.upgrade(alembic_config(empty_db_url), "0010")
    db = Database(empty_db_url)
    try:
        with db.engine.begin() as conn:
            conn.execute(text("INSERT INTO devices (id, name, kind, vendor, model, serial, room, "
                              "active, created_at) VALUES (1, 'd', 'ir', '', '', '', '', true, "
                              "'2026-01-01 00:00:00')"))  # fmt: skip
            for i, summary in enumerate(_OLD_SUMMARIES, start=1):
                conn.execute(
                    text("INSERT INTO qa_sessions (id, device_id, profile_name, "
                         "profile_version, created_at, conditions, analysis_options, status, "
                         "source) VALUES (:id, 1, 'srs', 1, :at, '{}', '{}', 'completed', "
                         "'import')"),
                    {"id": i, "at": f"2026-01-0{i} 07:30:00"},
                )  # fmt: skip
                conn.execute(
                    text("INSERT INTO analysis_results (id, session_id, created_at, "
                         "software_version, method, reference, document, summary, "
                         "verdict_status, profile_name, profile_version, profile_snapshot, "
                         "is_current) VALUES (:id, :id, :at, '0.1', 'joint', 'intended', "
                         "'{}', :summary, 'ok', 'srs', 1, '{}', true)"),
                    {"id": i, "at": f"2026-01-0{i} 07:34:00", "summary": json.dumps(summary)},
                )  # fmt: skip
            if db.dialect == "postgresql":  # explicit ids above: move the sequences on
                for table in ("devices", "qa_sessions", "analysis_results"):
                    conn.execute(text(f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), "
                                      f"(SELECT MAX(id) FROM {table}))"))  # fmt: skip
        init_db(empty_db_url)  # 0010 -> head
        for i, summary in enumerate(_OLD_SUMMARIES, start=1):
            numbers = (
                {k: float(v) for k, v in summary.items()
                 if isinstance(v, int | float) and not isinstance(v, bool)}
                if isinstance(summary, dict) else {}
            )  # fmt: skip
            assert _stored(db, i) == numbers, i
        with db.session() as s:
            got = [p.value for p in repo.trends(s, 1, "max_rmse.si_mm").points]
            assert got == [0.30000000000000004, 1.7976931348623157e308, 2.0**-30, None, None]
            assert [p.value for p in repo.trends(s, 1, "table_i.lr5.si_mm").points][2] == (
                123456789.0
            )
            since = dt.datetime(2025, 12, 31, tzinfo=UTC)
            spark = repo.worst_of_trends(s, [1], ["max_rmse.si_mm", "max_rmse.lr_mm"], since)
            assert [p["value"] for p in spark[1]] == [
                0.30000000000000004, 1.7976931348623157e308, 2.0**-30,
            ]  # fmt: skip
        with db.transaction() as s:  # a result written after the upgrade joins them
            repo.save_result(s, _session(s, 1, dt.datetime(2026, 1, 9, tzinfo=UTC)),
                             fake_document([0.1, 0.25, 0.3, 0.01, 0.02, 0.03]))  # fmt: skip
        with db.session() as s:
            assert repo.trends(s, 1, "max_rmse.si_mm").points[-1].value == 0.25
    finally:
        db.dispose()
