"""Repository behaviour on SQLite and PostgreSQL: raw data, results, trends, lists."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from app.core.data import FrameSet, PoseTable
from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.jobs.analysis import analyze_session
from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.models import AnalysisResult, ProtocolVersion, ResultPose
from tests.db_factories import SRS_SNAPSHOT, add_device, add_phantom, fake_document
from tests.storage.test_rawcodec import assert_bit_exact

UTC = dt.UTC


def _session(s, device_id: int, **kw):  # type: ignore[no-untyped-def]
    kw.setdefault("profile_name", "srs")
    kw.setdefault("profile_version", 1)
    return repo.create_session(s, device_id=device_id, **kw)


def assert_poses_equal(a: PoseTable, b: PoseTable) -> None:
    assert a.pose_id == b.pose_id and a.phase == b.phase
    for name in ("intended", "t_start_s", "t_end_s", "achieved"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.tobytes() == y.tobytes(), name


def test_full_paper_session_round_trips_bit_exact_under_2_mb(db: Database) -> None:
    sim = simulate_session(get_protocol("paper-2016"), "polaris-like", seed=11)
    with db.transaction() as s:
        dev = add_device(s)
        sid = _session(s, dev.id, protocol_name="paper-2016", protocol_version=1).id
        blocks = repo.save_raw(s, sid, sim.poses, sim.frames)
    # one block per pose (the simulator stops recording at the end of the last dwell)
    assert [b.pose_id for b in blocks] == list(sim.poses.pose_id)
    assert sum(b.n_frames for b in blocks) == len(sim.frames)
    with db.session() as s:
        size = repo.raw_size_bytes(s, sid)
        poses, frames = repo.load_raw(s, sid)
    print(
        f"\n[{db.dialect}] paper-2016 polaris-like: {len(sim.poses)} poses, {len(sim.frames)} "
        f"frames, {size / 1e6:.3f} MB stored ({size / len(sim.frames):.1f} B/frame)"
    )
    assert size < 2_000_000
    assert_poses_equal(sim.poses, poses)
    assert_bit_exact(sim.frames, frames)
    assert poses.extra["protocol"] == {"name": "paper-2016", "version": 1}


def test_unsorted_and_nan_times_still_round_trip(db: Database) -> None:
    rng = np.random.default_rng(5)
    n = 200
    t = np.sort(rng.uniform(0, 30, n))
    t[[10, 50, 51]] = t[[50, 10, 3]]  # out of order
    t[77] = np.nan
    frames = FrameSet(
        t_s=t,
        position_mm=rng.normal(size=(n, 3)),
        quat_wxyz=np.tile([1.0, 0, 0, 0], (n, 1)),
        valid=rng.random(n) > 0.1,
    )
    poses = PoseTable(
        pose_id=("CT01", "CT02"),
        phase=("calibration-translation",) * 2,
        intended=np.array([[0.0] * 6, [7.5, 0, 0, 0, 0, 0]]),
        t_start_s=np.array([5.0, 15.0]),
        t_end_s=np.array([10.0, 20.0]),
        achieved=np.array([[0.01, 0, 0, 0, 0, 0], [np.nan] * 6]),
    )
    with db.transaction() as s:
        sid = _session(s, add_device(s).id, source="import").id
        repo.save_raw(s, sid, poses, frames)
    with db.session() as s:
        p2, f2 = repo.load_raw(s, sid)
    assert_bit_exact(frames, f2)
    assert_poses_equal(poses, p2)


def test_raw_data_is_written_once(db: Database) -> None:
    sim = simulate_session(get_protocol("daily-quick"), "hd-surface-like", seed=1)
    with db.transaction() as s:
        sid = _session(s, add_device(s).id).id
        repo.save_raw(s, sid, sim.poses, sim.frames)
    with db.session() as s, pytest.raises(repo.ConflictError, match="never rewritten"):
        repo.save_raw(s, sid, sim.poses, sim.frames)


def test_pose_blocks_written_one_by_one_load_back(db: Database) -> None:
    sim = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=2)
    slices = repo.split_frames(sim.poses, sim.frames)
    with db.transaction() as s:
        sid = _session(s, add_device(s).id).id
    for k in range(len(sim.poses)):  # as the worker does: one transaction per pose
        with db.transaction() as s:
            repo.save_pose_block(
                s,
                sid,
                repo.take_frames(sim.frames, slices[k]),
                pose_id=sim.poses.pose_id[k],
                phase=sim.poses.phase[k],
                intended=sim.poses.intended[k],
                achieved=sim.poses.achieved[k],
                t_start_s=sim.poses.t_start_s[k],
                t_end_s=sim.poses.t_end_s[k],
            )
        with db.session() as s:
            partial, _ = repo.load_raw(s, sid)
        assert len(partial) == k + 1
    with db.transaction() as s:
        repo.save_pose_block(s, sid, repo.take_frames(sim.frames, slices[-1]))  # orphan tail
    with db.session() as s:
        poses, frames = repo.load_raw(s, sid)
    assert_poses_equal(sim.poses, poses)
    assert_bit_exact(sim.frames, frames)


def test_new_result_keeps_the_old_one(db: Database) -> None:
    with db.transaction() as s:
        sid = _session(s, add_device(s).id).id
        first = repo.save_result(s, sid, fake_document([0.1] * 6), protocol_snapshot={"name": "x"})
        first_id = first.id
    with db.transaction() as s:
        second = repo.save_result(s, sid, fake_document([0.7] * 6, status="tolerance"))
        second_id = second.id
    with db.session() as s:
        results = repo.list_results(s, sid)
        assert [r.id for r in results] == [first_id, second_id]
        assert [r.is_current for r in results] == [False, True]
        assert results[0].document["evaluation"]["max_rmse"]["si_mm"] == 0.1
        assert results[0].verdict_status == "ok" and results[1].verdict_status == "tolerance"
        assert repo.current_result(s, sid).id == second_id
        # a profile and a protocol that are no stored version are copied
        assert results[0].profile_snapshot == SRS_SNAPSHOT
        assert results[0].profile_version_id is None
        assert results[0].profile_definition == SRS_SNAPSHOT
        assert results[0].protocol_snapshot == {"name": "x"}
        assert results[0].protocol_version_id is None
        assert results[0].protocol_definition == {"name": "x"}
        rows = s.scalars(select(ResultPose).where(ResultPose.result_id == first_id)).all()
        by_id = {r.pose_id: r for r in rows}
        assert by_id["E-lr+5-none"].rmse_si_mm == 0.1 and by_id["E-lr+5-none"].group == "lr5"
        assert not by_id["E-lr+10-pitch5"].tracked and by_id["E-lr+10-pitch5"].rmse_lr_mm is None


def test_result_document_without_verdict_is_refused(db: Database) -> None:
    doc = fake_document([0.1] * 6)
    doc["verdict"]["status"] = "great"
    with db.session() as s:
        sid = _session(s, add_device(s).id).id
        with pytest.raises(repo.InvalidError, match="verdict"):
            repo.save_result(s, sid, doc)


def test_nan_in_documents_is_stored_as_null(db: Database) -> None:
    doc = fake_document([0.1] * 6)
    doc["time_offset_s"] = float("nan")
    doc["evaluation"]["max_rmse"]["yaw_deg"] = np.float64(np.nan)
    with db.transaction() as s:
        sid = _session(s, add_device(s).id).id
        rid = repo.save_result(s, sid, doc).id
    with db.session() as s:
        stored = s.get(AnalysisResult, rid)
        assert stored.document["time_offset_s"] is None
        assert stored.document["evaluation"]["max_rmse"]["yaw_deg"] is None
        assert "max_rmse.yaw_deg" not in stored.summary


def test_trends_return_what_was_stored(db: Database) -> None:
    base = dt.datetime(2026, 1, 1, 7, 30, tzinfo=UTC)
    tighter = {**SRS_SNAPSHOT, "version": 2, "translation_tolerance_mm": 0.4}
    expected = []
    with db.transaction() as s:
        dev = add_device(s)
        other = add_device(s, name="other")
        for day in range(10):
            si = 0.2 + 0.05 * day
            status = "ok" if si <= 0.5 else "tolerance"
            prof = SRS_SNAPSHOT if day < 8 else tighter
            lights = "off" if day % 3 == 0 else "on"
            sid = _session(
                s, dev.id, created_at=base + dt.timedelta(days=day),
                conditions={"room_lights": lights},
            ).id  # fmt: skip
            repo.save_result(
                s, sid, fake_document([0.1, si, 0.1, 0.01, 0.02, 0.03], status, prof, si / 2)
            )
            expected.append((sid, si, status, lights, prof["translation_tolerance_mm"]))
        # noise that must not show up: another device, and a superseded result
        repo.save_result(s, _session(s, other.id, created_at=base).id, fake_document([9.0] * 6))
        old = _session(s, dev.id, created_at=base + dt.timedelta(days=3, hours=1))
        repo.save_result(s, old.id, fake_document([5.0] * 6))
        repo.save_result(s, old.id, fake_document([0.3] * 6))
        expected.insert(4, (old.id, 0.3, "ok", None, 0.5))
    with db.session() as s:
        tr = repo.trends(s, dev.id, "max_rmse.si_mm")
        got = [(p.session_id, p.value, p.verdict, p.conditions.get("room_lights"), p.tolerance)
               for p in tr.points]  # fmt: skip
        assert got == expected
        assert tr.unit == "mm" and tr.tolerance == 0.4 and tr.action == 1.0
        assert tr.points[0].at == base and tr.points[0].at.tzinfo is not None
        assert tr.points[-1].profile_version == 2

        window = repo.trends(
            s, dev.id, "table_i.lr5.si_mm",
            since=base + dt.timedelta(days=2), until=base + dt.timedelta(days=5),
        )  # fmt: skip
        assert [p.value for p in window.points] == pytest.approx([0.15, 0.175, 0.1, 0.2])

        rot = repo.trends(s, dev.id, "max_rmse.yaw_deg")
        assert rot.unit == "deg" and rot.tolerance == 0.25 and rot.action == 0.5

        pose = repo.trends(s, dev.id, "pose.E-iso-none.error.si_mm")
        assert pose.points[0].value == pytest.approx(0.1) and len(pose.points) == 11
        assert repo.trends(s, dev.id, "calibration.lever_arm_mm").points[0].value == 80.0
        assert tr.to_dict()["points"][0]["at"] == base.isoformat()

        for bad in ("max_rmse.up_mm", "nonsense", "", "table_i.lr5"):
            with pytest.raises(repo.InvalidError, match="unknown metric"):
                repo.trends(s, dev.id, bad)
        with pytest.raises(repo.NotFoundError, match="device 999"):
            repo.trends(s, 999, "max_rmse.si_mm")


def test_session_lists_paginate_and_filter(db: Database) -> None:
    base = dt.datetime(2026, 3, 1, tzinfo=UTC)
    with db.transaction() as s:
        a, b = add_device(s, "a").id, add_device(s, "b").id
        ph = add_phantom(s).id
        ids = []
        for k in range(25):
            sess = _session(
                s, a if k % 2 == 0 else b, phantom_id=ph,
                created_at=base + dt.timedelta(hours=k),
                status="completed" if k % 5 else "failed",
            )  # fmt: skip
            ids.append(sess.id)
    with db.session() as s:
        page = repo.list_sessions(s, limit=10)
        assert page.total == 25 and [x.id for x in page.items] == ids[::-1][:10]
        page3 = repo.list_sessions(s, limit=10, offset=20)
        assert [x.id for x in page3.items] == ids[::-1][20:]
        dev_a = repo.list_sessions(s, device_id=a, limit=100)
        assert dev_a.total == 13 and all(x.device_id == a for x in dev_a.items)
        failed = repo.list_sessions(s, status="failed")
        assert sorted(x.id for x in failed.items) == [ids[k] for k in range(0, 25, 5)]
        window = repo.list_sessions(
            s, since=base + dt.timedelta(hours=3), until=base + dt.timedelta(hours=6)
        )
        assert [x.id for x in window.items] == [ids[5], ids[4], ids[3]]
        both = repo.list_sessions(s, device_id=b, status=["failed", "completed"], limit=5)
        assert both.total == 12 and len(both.items) == 5
        with pytest.raises(repo.InvalidError, match="unknown session status"):
            repo.list_sessions(s, status="bogus")
        with pytest.raises(repo.InvalidError, match="limit"):
            repo.list_sessions(s, limit=0)


def test_idempotency_key_is_unique_per_device(db: Database) -> None:
    with db.transaction() as s:
        a, b = add_device(s, "a").id, add_device(s, "b").id
        first = _session(s, a, source="import", idempotency_key="k1").id
        _session(s, b, source="import", idempotency_key="k1")  # other device: fine
        _session(s, a, source="import")  # no key: never collides
        _session(s, a, source="import")
    with db.session() as s:
        assert repo.find_session_by_idempotency_key(s, a, "k1").id == first
        assert repo.find_session_by_idempotency_key(s, a, "k2") is None
        with pytest.raises(IntegrityError):
            _session(s, a, source="import", idempotency_key="k1")


def test_status_transitions_stamp_times(db: Database) -> None:
    with db.transaction() as s:
        sid = _session(s, add_device(s).id).id
        assert repo.set_status(s, sid, "running").started_at is not None
        row = repo.set_status(s, sid, "failed", reason="phantom fault 3")
        assert row.finished_at >= row.started_at and row.failure_reason == "phantom fault 3"
        with pytest.raises(repo.InvalidError):
            repo.set_status(s, sid, "exploded")


def test_builtin_protocols_and_versions(db: Database) -> None:
    with db.transaction() as s:
        names = {r.name for r in s.scalars(select(ProtocolVersion))}
        assert {"paper-2016", "paper-2016-corners", "daily-quick"} <= names
        repo.ensure_builtins(s)  # idempotent
        definition = get_protocol("daily-quick").to_dict()
        definition["name"] = "my-daily"
        v1 = repo.add_protocol_version(s, definition)
        definition["dwell_s"] = 7.0
        v2 = repo.add_protocol_version(s, definition)
        assert (v1.version, v2.version) == (1, 2)
        assert repo.resolve_protocol(s, "my-daily").dwell_s == 7.0
        assert repo.resolve_protocol(s, "my-daily", 1).dwell_s == 5.0
        assert repo.resolve_protocol(s, "paper-2016").builtin
        with pytest.raises(repo.NotFoundError, match="'my-daily' version 3"):
            repo.resolve_protocol(s, "my-daily", 3)
        with pytest.raises(repo.InvalidError, match="poses"):
            repo.add_protocol_version(s, {"name": "empty", "poses": []})


def test_audit_log(db: Database) -> None:
    with db.transaction() as s:
        repo.audit(s, "device.create", "device", 1, detail={"name": np.str_("x"), "v": np.int64(3)})
        repo.audit(s, "session.create", "session", 5, detail={"n": np.float64(0.5)})
    with db.session() as s:
        page = repo.list_audit(s)
        assert [e.action for e in page.items] == ["session.create", "device.create"]
        assert page.items[1].detail == {"name": "x", "v": 3}
        assert repo.list_audit(s, entity="session", entity_id=5).total == 1


def test_reanalysis_adds_a_result_and_keeps_the_old_one(db: Database) -> None:
    sim = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=21)
    with db.transaction() as s:
        sid = _session(s, add_device(s).id, protocol_name="daily-quick", protocol_version=1).id
        repo.save_raw(s, sid, sim.poses, sim.frames)
    with db.transaction() as s:
        first = analyze_session(s, sid)
        first_id, first_doc = first.id, first.document
    with db.transaction() as s:
        second = analyze_session(s, sid, method="sequential")
        second_id = second.id
    with db.session() as s:
        results = repo.list_results(s, sid)
        assert [r.id for r in results] == [first_id, second_id]
        assert [r.is_current for r in results] == [False, True]
        assert results[0].document == first_doc  # untouched
        assert results[0].method == "joint" and results[1].method == "sequential"
        assert results[1].document["calibration"]["method"] == "sequential"
        # stored versions are referenced, not copied (migration 0009)
        assert results[0].protocol_snapshot is None and results[0].protocol_version_id
        assert results[0].protocol_definition == get_protocol("daily-quick").to_dict()
        assert results[0].profile_snapshot is None and results[0].profile_version_id
        assert results[0].profile_definition["name"] == "srs"
        # the stored calibration recovered the simulator's hidden extrinsics
        truth, cal = sim.truth["extrinsics"], results[0].document["calibration"]
        np.testing.assert_allclose(cal["delta_AM_mm"], truth["delta_AM_mm"], atol=0.1)
        dR = Rotation.from_matrix(cal["R_HA"]) * Rotation.from_matrix(truth["R_HA"]).inv()
        assert np.degrees(dR.magnitude()) < 0.5
        # a polaris-like tracker passes the SRS profile on a daily check
        assert results[0].verdict_status == "ok"
        si = results[0].summary["max_rmse.si_mm"]
        assert 0.0 < si < 0.5
        # the raw data was only read
        _, frames = repo.load_raw(s, sid)
        assert_bit_exact(sim.frames, frames)


def test_analysis_failure_is_a_clear_error(db: Database) -> None:
    sim = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=1)
    late = sim.frames.shifted(10_000.0)  # on another clock: no frame in any dwell window
    with db.transaction() as s:
        sid = _session(s, add_device(s).id).id
        repo.save_raw(s, sid, sim.poses, late)
    with db.session() as s, pytest.raises(repo.InvalidError, match="no frames in its dwell"):
        analyze_session(s, sid)


def test_results_stored_under_schema_1_stay_readable_and_keep_their_verdict(
    db: Database,
) -> None:
    """A result judged by the previous software (schema 1, srs v1: 30 % dropout was 'lost
    tracking', action) is stored as it was; re-analysing with today's software (schema 2,
    srs v2: dropout is availability, judged apart) adds a result and leaves it alone."""
    from app.core.simulator import TrackerPreset
    from app.core.tolerances import SRS_V1
    from app.qa import SCHEMA, TrackingQA

    preset = TrackerPreset(
        name="dropout", kind="ir", frame_rate_hz=8.0, position_noise_mm=(0.03,) * 3,
        rotation_noise_deg=(0.01,) * 3, dropout_fraction=0.3,
    )  # fmt: skip
    sim = simulate_session(get_protocol("daily-quick"), preset, seed=15, phantom_error=False)
    new = TrackingQA(sim.poses, sim.frames).analyze().to_dict()
    old = {k: v for k, v in new.items() if k not in ("warnings", "timing")}
    old["schema"] = "trackqa.result/1"
    old["profile"] = SRS_V1.to_dict()
    old["verdict"] = {
        "profile": "srs", "profile_version": 1, "status": "action", "n_judged": 10,
        "n_not_judged": 0,
        "reasons": [{"pose_id": "E-iso-none", "axis": None, "value": None, "limit": None,
                     "level": "action",
                     "message": "E-iso-none: lost tracking (valid fraction 0.70) inside the "
                                "judged workspace"}],
    }  # fmt: skip
    with db.transaction() as s:
        sid = _session(s, add_device(s).id, protocol_name="daily-quick", protocol_version=1).id
        repo.save_raw(s, sid, sim.poses, sim.frames)
        old_id = repo.save_result(s, sid, old).id
    with db.transaction() as s:
        analyze_session(s, sid, profile_name="srs", profile_version=2)
    with db.session() as s:
        first, second = repo.list_results(s, sid)
        assert first.id == old_id and first.verdict_status == "action"
        assert first.document["schema"] == "trackqa.result/1"
        assert first.document["verdict"]["status"] == "action"
        assert "warnings" not in first.document and first.profile_version == 1
        assert second.document["schema"] == SCHEMA == "trackqa.result/2"
        # 70 % availability is above srs v2's 0.5 dropout limit, and every error is tiny
        assert second.verdict_status == "ok" and second.document["warnings"] == []
        assert second.profile_version == 2
