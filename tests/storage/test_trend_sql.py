"""Trends read their metric with the database's JSON operators (SQLite ``json_extract``,
PostgreSQL ``->>``): every value must be exactly the float that decoding the stored summary
in Python gives, on both engines, for every kind of summary metric."""

from __future__ import annotations

import datetime as dt
import math
import struct

import numpy as np
from sqlalchemy import select

from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.qa import TrackingQA
from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.models import AnalysisResult, QASession
from tests.db_factories import add_device, fake_document

UTC = dt.UTC


def _session(s, device_id: int, at: dt.datetime) -> QASession:  # type: ignore[no-untyped-def]
    return repo.create_session(
        s, device_id=device_id, profile_name="srs", profile_version=1, source="import",
        status="completed", created_at=at,
    )  # fmt: skip


def _awkward_floats(rng: np.random.Generator, n: int) -> list[float]:
    """Doubles whose decimal text is long: random mantissas over many magnitudes."""
    out = []
    for _ in range(n):
        bits = int(rng.integers(0, 2**52)) | (int(rng.integers(1013, 1033)) << 52)
        out.append(struct.unpack("<d", struct.pack("<Q", bits))[0])
    return out


def _python_values(db: Database, device_id: int, metric: str) -> list[float | None]:
    """The reference: each current result's summary decoded in Python, in trend order."""
    with db.session() as s:
        rows = s.execute(
            select(AnalysisResult.summary)
            .join(QASession, QASession.id == AnalysisResult.session_id)
            .where(QASession.device_id == device_id, AnalysisResult.is_current.is_(True))
            .order_by(QASession.created_at, QASession.id, AnalysisResult.id)
        ).all()
    return [(summary or {}).get(metric) for (summary,) in rows]


def test_sql_extracted_trend_values_equal_the_decoded_summaries(db: Database) -> None:
    rng = np.random.default_rng(13)
    base = dt.datetime(2025, 1, 1, 7, 30, tzinfo=UTC)
    inserted: list[float] = []
    with db.transaction() as s:
        dev = add_device(s).id
        add_device(s, "other")
        # Real analyses of simulated sessions: the summary names a real history has.
        for day in range(6):
            sim = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=day)
            doc = TrackingQA(sim.poses, sim.frames).analyze().to_dict()
            repo.save_result(s, _session(s, dev, base + dt.timedelta(days=day)).id, doc)
        # Awkward numbers, a superseded result and a result without the metric.
        values = [*_awkward_floats(rng, 40), 0.0, 1e-300, 5e-324, 123456789.0, 2.0**-30]
        for k, v in enumerate(values):
            at = base + dt.timedelta(days=10 + k)
            sid = _session(s, dev, at).id
            if k == 3:
                repo.save_result(s, sid, fake_document([9.0] * 6))  # superseded below
            doc = fake_document([v, v * 3, 0.5, 0.01, 0.02, 0.03], lr5_si_mm=v)
            if k == 7:
                del doc["evaluation"]["max_rmse"]["lr_mm"]
            repo.save_result(s, sid, doc)
            inserted.append(v)

    metrics = [
        "max_rmse.lr_mm", "max_rmse.si_mm", "max_rmse.yaw_deg", "table_i.lr5.si_mm",
        "table_i.iso.lr_mm", "calibration.lever_arm_mm", "calibration.condition_number",
        "calibration.residuals.translation_rms_mm", "verdict.n_judged", "time_offset_s",
        "evaluation.n_untracked", "table_i.nosuchgroup.si_mm",
    ]  # fmt: skip
    with db.session() as s:
        for metric in metrics:
            got = [p.value for p in repo.trends(s, dev, metric).points]
            want = _python_values(db, dev, metric)
            assert len(got) == len(want) == 6 + len(inserted), metric
            # Bit for bit, not approximately: the SQL path must not round.
            assert [None if v is None else struct.pack("<d", v) for v in got] == [
                None if v is None else struct.pack("<d", float(v)) for v in want
            ], metric

        lr = [p.value for p in repo.trends(s, dev, "max_rmse.lr_mm").points][6:]
        assert lr[7] is None
        assert [v for k, v in enumerate(lr) if k != 7] == [
            v for k, v in enumerate(inserted) if k != 7
        ]
        assert [p.value for p in repo.trends(s, dev, "table_i.lr5.si_mm").points][6:] == inserted
        assert all(p.value is None for p in repo.trends(s, dev, "table_i.nosuchgroup.si_mm").points)
        real = [p.value for p in repo.trends(s, dev, "calibration.lever_arm_mm").points][:6]
        assert all(v is not None and math.isfinite(v) and v > 0 for v in real)


def test_sql_extracted_trend_sees_every_result_when_asked(db: Database) -> None:
    """``include_not_current`` returns superseded results too, each with its own value."""
    base = dt.datetime(2025, 6, 1, tzinfo=UTC)
    with db.transaction() as s:
        dev = add_device(s).id
        sid = _session(s, dev, base).id
        for v in (0.25, 0.125, 0.375):
            repo.save_result(s, sid, fake_document([0.1, v, 0.1, 0.01, 0.01, 0.01]))
    with db.session() as s:
        every = repo.trends(s, dev, "max_rmse.si_mm", include_not_current=True)
        assert [p.value for p in every.points] == [0.25, 0.125, 0.375]
        assert [p.value for p in repo.trends(s, dev, "max_rmse.si_mm").points] == [0.375]


def test_trend_times_are_written_by_the_database_as_isoformat_writes_them(db: Database) -> None:
    """The points' ``at`` is formatted in SQL (``iso_utc``): it must be exactly
    ``datetime.isoformat()`` of the stored UTC time, with and without microseconds, and
    from a time given in another zone."""
    plus_two = dt.timezone(dt.timedelta(hours=2))
    times = [
        dt.datetime(2024, 2, 29, 23, 59, 59, tzinfo=UTC),
        dt.datetime(2025, 1, 1, 0, 0, 0, 1, tzinfo=UTC),
        dt.datetime(2025, 6, 30, 12, 0, 0, 999999, tzinfo=UTC),
        dt.datetime(2025, 7, 1, 1, 30, 0, 500000, tzinfo=plus_two),  # 23:30:00.5 UTC
        dt.datetime(2026, 12, 31, 23, 59, 59, 120000, tzinfo=UTC),
    ]
    with db.transaction() as s:
        dev = add_device(s).id
        for at in times:
            repo.save_result(s, _session(s, dev, at).id, fake_document([0.1] * 6))
    expected = [at.astimezone(UTC).isoformat() for at in sorted(times)]
    assert expected[3] == "2025-06-30T23:30:00.500000+00:00"
    with db.session() as s:
        plain = repo.trends(s, dev, "max_rmse.si_mm")
        assert [p.at for p in plain.points] == sorted(times)
        assert [p["at"] for p in plain.to_dict()["points"]] == expected
        assert [p["at"] for p in repo.drift_trend(s, dev, "max_rmse.si_mm")["points"]] == (expected)


def test_latest_sessions_is_each_devices_newest_with_the_status(db: Database) -> None:
    """The overview's "last completed": newest ``created_at``, then the larger id on a tie;
    other statuses, other devices and devices without one are left out."""
    base = dt.datetime(2026, 5, 1, 7, 30, tzinfo=UTC)
    with db.transaction() as s:
        a, b, c = (add_device(s, name).id for name in ("a", "b", "c"))
        for day in range(5):
            _session(s, a, base + dt.timedelta(days=day))
        tie = [_session(s, b, base + dt.timedelta(days=9)).id for _ in range(2)]
        _session(s, b, base + dt.timedelta(days=1))
        newest_a = _session(s, a, base + dt.timedelta(days=7)).id
        for dev in (a, c):  # newer, but not completed
            repo.create_session(
                s, device_id=dev, profile_name="srs", profile_version=1, source="import",
                status="failed", created_at=base + dt.timedelta(days=20),
            )  # fmt: skip
    with db.session() as s:
        got = repo.latest_sessions(s, [a, b, c])
        assert {k: v.id for k, v in got.items()} == {a: newest_a, b: max(tie)}
        assert {k: v.id for k, v in repo.latest_sessions(s, [b]).items()} == {b: max(tie)}
        assert repo.latest_sessions(s, []) == {}
