"""Trends with a baseline, control limits and drift flags, on both engines.

The series is chosen so that the flags can be worked by hand: a baseline alternating
0.30 / 0.32 mm (mean 0.31, every moving range 0.02, so sigma = 0.02 / 1.128 = 0.017730),
then a step to 0.33 mm, a shift of 1.128 sigma.

* CUSUM (k = 0.5 sigma, h = 4 sigma): C+ grows by 0.02 - 0.008865 = 0.011135 a point and
  passes 4 sigma = 0.070922 at the 7th point after the baseline (6 x 0.011135 = 0.0668).
* EWMA (lambda 0.2, width 3): z - mu = 0.02 (1 - 0.8^i) passes 3 sigma sqrt(0.2/1.8
  (1 - 0.64^i)) at i = 10 (0.017852 > 0.017626; at i = 9, 0.017315 < 0.017571).
* Shewhart: 0.02 < 3 sigma, never.
"""

from __future__ import annotations

import datetime as dt

import pytest

from app.storage import repository as repo
from app.storage.engine import Database
from tests.db_factories import add_device, fake_document

UTC = dt.UTC
T0 = dt.datetime(2026, 1, 5, 7, 30, tzinfo=UTC)
SERIES = [0.30, 0.32] * 10 + [0.33] * 12  # 20 baseline points, then the step


def _history(db: Database, values: list[float]) -> tuple[int, list[int]]:
    ids = []
    with db.transaction() as s:
        dev = add_device(s).id
        for i, v in enumerate(values):
            sess = repo.create_session(
                s, device_id=dev, profile_name="srs", profile_version=1, source="import",
                status="completed", created_at=T0 + dt.timedelta(days=i),
            )  # fmt: skip
            status = "tolerance" if v > 0.5 else "ok"
            repo.save_result(s, sess.id, fake_document([0.1, v, 0.1, 0.05, 0.05, 0.05], status))
            ids.append(sess.id)
    return dev, ids


def test_the_first_flag_is_where_the_cusum_signals_by_hand(db: Database) -> None:
    dev, ids = _history(db, SERIES)
    with db.session() as s:
        t = repo.drift_trend(s, dev, "max_rmse.si_mm")
    pts = t["points"]
    assert t["baseline"]["kind"] == "first_n" and t["baseline"]["n"] == 20
    assert t["baseline"]["session_ids"] == ids[:20] and t["baseline"]["complete"]
    assert t["baseline"]["mean"] == pytest.approx(0.31)
    assert t["baseline"]["sigma"] == pytest.approx(0.02 / 1.128)
    cl = t["control_limits"]
    assert cl["ucl"] == pytest.approx(0.31 + 3 * 0.02 / 1.128)
    assert cl["cusum_h"] == pytest.approx(4 * 0.02 / 1.128)
    assert [p["in_baseline"] for p in pts] == [True] * 20 + [False] * 12
    flags = [p["drift"] for p in pts]
    assert flags[:26] == [False] * 26 and all(flags[26:])
    assert pts[26]["drift_rules"] == ["cusum"]
    first_ewma = next(i for i, p in enumerate(pts) if "ewma" in p["drift_rules"])
    assert first_ewma == 29
    assert not any("shewhart" in p["drift_rules"] for p in pts)
    assert t["first_drift_session_id"] == ids[26] and t["n_drift"] == 6
    # Every point is below the 0.5 mm tolerance: the drift is flagged before it is crossed.
    assert {p["status"] for p in pts} == {"ok"}


def test_a_narrower_date_range_keeps_the_flags(db: Database) -> None:
    dev, ids = _history(db, SERIES)
    with db.session() as s:
        t = repo.drift_trend(s, dev, "max_rmse.si_mm", since=T0 + dt.timedelta(days=25))
    assert [p["session_id"] for p in t["points"]] == ids[25:]
    assert [p["drift"] for p in t["points"]] == [False] + [True] * 6
    assert t["baseline"]["session_ids"] == ids[:20]


def test_chosen_baseline_sessions_and_a_short_history(db: Database) -> None:
    dev, ids = _history(db, SERIES)
    with db.session() as s:
        # The last two of the step as the baseline: mean 0.33, moving range 0 -> sigma 0.
        t = repo.drift_trend(s, dev, "max_rmse.si_mm", baseline_sessions=ids[-2:])
        assert t["baseline"]["kind"] == "sessions" and t["baseline"]["sigma"] == 0.0
        assert [p["drift"] for p in t["points"][:30]] == [None] * 30  # before the baseline
        assert [p["drift"] for p in t["points"][30:]] == [False, False]
        t = repo.drift_trend(s, dev, "max_rmse.si_mm", baseline_n=40)
        assert not t["baseline"]["complete"] and t["control_limits"] is None
        assert {p["drift"] for p in t["points"]} == {None}
        with pytest.raises(repo.InvalidError, match="not both"):
            repo.drift_trend(s, dev, "max_rmse.si_mm", baseline_n=5, baseline_sessions=[1])
        with pytest.raises(repo.InvalidError, match="without a value"):
            repo.drift_trend(s, dev, "max_rmse.si_mm", baseline_sessions=[ids[0], 99999])
        with pytest.raises(repo.InvalidError, match="baseline_n"):
            repo.drift_trend(s, dev, "max_rmse.si_mm", baseline_n=1)


def test_points_are_coloured_by_the_metric_not_the_verdict(db: Database) -> None:
    dev, _ = _history(db, [0.2, 0.6, 1.2])
    with db.session() as s:
        si = repo.drift_trend(s, dev, "max_rmse.si_mm")["points"]
        lr = repo.drift_trend(s, dev, "max_rmse.lr_mm")["points"]
    assert [p["status"] for p in si] == ["ok", "tolerance", "action"]  # levels 0.5 / 1.0 mm
    assert [p["verdict"] for p in lr] == ["ok", "tolerance", "tolerance"]
    assert [p["status"] for p in lr] == ["ok", "ok", "ok"]  # LR is 0.1 mm every day


def test_metric_names_and_csv_rows(db: Database) -> None:
    dev, ids = _history(db, SERIES[:3])
    with db.session() as s:
        m = repo.trend_metrics(s, dev)
        t = repo.drift_trend(s, dev, "max_rmse.si_mm", baseline_n=2)
    assert "max_rmse.si_mm" in m["metrics"] and "table_i.lr5.si_mm" in m["metrics"]
    assert m["pose_ids"][:1] == ["E-iso-none"]
    rows = list(repo.trend_csv_rows(t))
    assert rows[0][4] == "value_mm" and len(rows) == 4
    assert [r[0] for r in rows[1:]] == [str(i) for i in ids]
    assert float(rows[3][4]) == 0.30 and rows[3][15] in ("true", "false")
