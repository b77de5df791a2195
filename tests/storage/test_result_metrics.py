"""``result_metrics``: each result's summary numbers, written with the result, backfilled by
migration 0011 and append-only like the result; trends and the overview read them."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import insert, select, text
from sqlalchemy.exc import DBAPIError

from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.qa import TrackingQA
from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.hooks import ImmutableRowError
from app.storage.migrations import alembic_config, init_db
from app.storage.models import AnalysisResult, MetricName, ResultMetric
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


def _one_result(db: Database) -> list[tuple[int, int, float]]:
    with db.transaction() as s:
        dev = add_device(s).id
        repo.save_result(s, _session(s, dev, dt.datetime(2026, 3, 1, tzinfo=UTC)),
                         fake_document([0.1] * 6))  # fmt: skip
    return _all_rows(db)


def _all_rows(db: Database) -> list[tuple[int, int, float]]:
    key = (ResultMetric.result_id, ResultMetric.metric_id)
    with db.session() as s:
        return [tuple(r) for r in s.execute(select(*key, ResultMetric.value).order_by(*key))]


def test_the_orm_refuses_to_change_metric_rows(db: Database) -> None:
    before = _one_result(db)
    with db.session() as s:
        s.scalars(select(ResultMetric).limit(1)).one().value = 9.0
        with pytest.raises(ImmutableRowError, match="never modified"):
            s.flush()
        s.rollback()
        s.delete(s.scalars(select(MetricName).limit(1)).one())
        with pytest.raises(ImmutableRowError, match="never deleted"):
            s.flush()
    assert _all_rows(db) == before


_REFUSED = {
    "update": "UPDATE result_metrics SET value = 9",
    "delete": "DELETE FROM result_metrics",
    "update a name": "UPDATE metric_names SET name = 'x'",
    "delete a name": "DELETE FROM metric_names",
    # The engine's own way of removing rows without DELETE triggers.
    "replace or truncate": {
        "sqlite": "INSERT OR REPLACE INTO result_metrics (result_id, metric_id, value) "
        "SELECT result_id, metric_id, 7.0 FROM result_metrics LIMIT 1",
        "postgresql": "TRUNCATE result_metrics",
    },
}
_REFUSAL = {
    "update": "result_metrics rows are never updated",
    "delete": "result_metrics rows are never deleted",
    "update a name": "metric_names rows are never updated",
    "delete a name": "metric_names rows are never deleted",
    "replace or truncate": "result_metrics rows are never (replaced|truncated)",
}


@pytest.mark.parametrize("what", list(_REFUSED))
def test_the_database_refuses_to_change_metric_rows(db: Database, what: str) -> None:
    sql = _REFUSED[what]
    before = _one_result(db)
    with db.engine.connect() as conn, pytest.raises(DBAPIError, match=_REFUSAL[what]):
        conn.execute(text(sql if isinstance(sql, str) else sql[db.dialect]))
    assert _all_rows(db) == before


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
        with db.transaction() as s:
            dev = add_device(s).id
            t0 = dt.datetime(2026, 1, 1, 7, 30, tzinfo=UTC)
            sids = [_session(s, dev, t0 + dt.timedelta(days=i)) for i in range(len(_OLD_SUMMARIES))]
            # As the results were stored before 0011: the rows alone, no metric rows.
            rids = s.scalars(
                insert(AnalysisResult).returning(AnalysisResult.id, sort_by_parameter_order=True),
                [
                    {"session_id": sid, "software_version": "0.1", "method": "joint",
                     "document": {}, "summary": summary, "verdict_status": "ok",
                     "profile_name": "srs", "profile_version": 1, "profile_snapshot": {},
                     "is_current": True}
                    for sid, summary in zip(sids, _OLD_SUMMARIES, strict=True)
                ],
            ).all()  # fmt: skip
        init_db(empty_db_url)  # 0010 -> head
        for rid, summary in zip(rids, _OLD_SUMMARIES, strict=True):
            numbers = (
                {k: float(v) for k, v in summary.items()
                 if isinstance(v, int | float) and not isinstance(v, bool)}
                if isinstance(summary, dict) else {}
            )  # fmt: skip
            assert _stored(db, rid) == numbers, rid
        with db.session() as s:
            got = [p.value for p in repo.trends(s, dev, "max_rmse.si_mm").points]
            assert got == [0.30000000000000004, 1.7976931348623157e308, 2.0**-30, None, None]
            assert [p.value for p in repo.trends(s, dev, "table_i.lr5.si_mm").points][2] == (
                123456789.0
            )
            since = dt.datetime(2025, 12, 31, tzinfo=UTC)
            spark = repo.worst_of_trends(s, [dev], ["max_rmse.si_mm", "max_rmse.lr_mm"], since)
            assert [p["value"] for p in spark[dev]] == [
                0.30000000000000004, 1.7976931348623157e308, 2.0**-30,
            ]  # fmt: skip
        with db.transaction() as s:  # a result written after the upgrade joins them
            repo.save_result(s, _session(s, dev, dt.datetime(2026, 1, 9, tzinfo=UTC)),
                             fake_document([0.1, 0.25, 0.3, 0.01, 0.02, 0.03]))  # fmt: skip
        with db.session() as s:
            assert repo.trends(s, dev, "max_rmse.si_mm").points[-1].value == 0.25
    finally:
        db.dispose()
