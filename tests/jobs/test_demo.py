"""Demo data: catalogue, backfilled history with a visible drift, idempotent reruns."""

from __future__ import annotations

import datetime as dt

import numpy as np
from sqlalchemy import func, select

from app.jobs.analysis import run_analysis
from app.jobs.demo import DEMO_DEVICES, seed_demo
from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.models import AnalysisResult, Device, Phantom, QASession

TODAY = dt.date(2026, 12, 14)  # a Monday


def test_seed_demo_backfills_history_and_is_idempotent(db: Database) -> None:
    out = seed_demo(db, days=21, today=TODAY)
    expected_days = [TODAY - dt.timedelta(days=d) for d in range(21, 0, -1)]
    expected_days = [d for d in expected_days if d.weekday() != 6]
    assert out["sessions_created"] == 3 * len(expected_days) == 3 * 18
    with db.session() as s:
        phantoms = s.scalars(select(Phantom)).all()
        assert [p.port_url for p in phantoms] == ["sim://"]
        devices = s.scalars(select(Device).order_by(Device.id)).all()
        assert [d.tracker_source for d in devices] == [
            "sim:polaris-like",
            "sim:hd-surface-like",
            "sim:legacy-surface-like",
        ]
        for dev, spec in zip(devices, DEMO_DEVICES, strict=True):
            sessions = repo.list_sessions(s, device_id=dev.id, limit=100).items
            assert sorted(x.created_at.date() for x in sessions) == expected_days
            assert {x.status for x in sessions} == {"completed"}
            assert {x.profile_name for x in sessions} == {spec.profile}
            lights = [x.conditions["room_lights"] for x in sessions]
            assert "off" in lights and "on" in lights
        n_results = s.scalar(select(func.count()).select_from(AnalysisResult))
        assert n_results == out["sessions_created"]
        # every point has its raw data behind it, and re-analysing it reproduces the point
        some = repo.list_sessions(s, device_id=devices[0].id, limit=1).items[0]
        stored = repo.current_result(s, some.id)
        poses, frames = repo.load_raw(s, some.id)
        assert len(poses) == 25 and len(frames) > 1000
        # judged like a live acquisition: against the achieved pose, and a re-analysis knows it
        assert stored.document["reference"] == "achieved" == some.analysis_options["reference"]
        redo = run_analysis(
            poses, frames, profile=stored.profile_definition, options=some.analysis_options
        )
        assert redo["evaluation"]["max_rmse"] == stored.document["evaluation"]["max_rmse"]

        # the HD surface unit drifts in SI: the last week is clearly worse than the first
        hd = repo.trends(s, devices[1].id, "table_i.si5.si_mm")
        values = np.array([p.value for p in hd.points])
        assert values[-5:].mean() - values[:5].mean() > 0.08
        assert hd.tolerance == 0.5 and hd.action == 1.0
        # the IR tracker stays well inside tolerance throughout
        ir = repo.trends(s, devices[0].id, "max_rmse.si_mm")
        assert {p.verdict for p in ir.points} == {"ok"}
        assert max(p.value for p in ir.points) < 0.3

    again = seed_demo(db, days=21, today=TODAY)
    assert again["sessions_created"] == 0
    assert again["device_ids"] == out["device_ids"] and again["phantom_id"] == out["phantom_id"]
    # a longer backfill adds only the missing, older days
    more = seed_demo(db, days=28, today=TODAY)
    assert more["sessions_created"] == 3 * 6
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(QASession)) == 3 * 24
