"""The session worker with the real simulated phantom (behind a socket) and tracker."""

from __future__ import annotations

import datetime as dt
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sqlalchemy import func, select

from app.core.protocols import get_protocol
from app.core.simulator import TRACKER_PRESETS, simulate_session
from app.core.vocab import AXES
from app.jobs.worker import PhantomBusyError, SessionWorker, import_session
from app.qa import TrackingQA
from app.records import document_sha256
from app.storage import leases
from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.models import AuditEvent, Device, Phantom, PoseBlock, QASession, utcnow
from tests.db_factories import add_device, add_phantom
from tests.paper import TABLE_I_MAX
from tests.storage.test_rawcodec import assert_bit_exact

REPO_ROOT = Path(__file__).resolve().parents[2]


def _catalogue(db: Database, preset: str = "polaris-like") -> tuple[int, int]:
    with db.transaction() as s:
        dev = add_device(s, tracker_source=f"sim:{preset}")
        return dev.id, add_phantom(s).id


def _blocks(db: Database, sid: int) -> int:
    with db.session() as s:
        return int(s.scalar(select(func.count()).where(PoseBlock.session_id == sid)) or 0)


def _status(db: Database, sid: int) -> QASession:
    with db.session() as s:
        return repo.get(s, QASession, sid)


def _wait_for(sub, pred, timeout_s: float = 60.0):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ev = sub.get(timeout_s=1.0)
        if ev is not None and pred(ev):
            return ev
        if sub.finished:
            break
    raise AssertionError("the expected event never came")


def test_full_simulated_session(db: Database, worker: SessionWorker) -> None:
    did, pid = _catalogue(db)
    protocol = get_protocol("daily-quick")
    sess = worker.start_acquisition(
        device_id=did, phantom_id=pid, protocol_name="daily-quick",
        conditions={"room_lights": "off"},
    )  # fmt: skip
    events = list(worker.subscribe(sess.id))
    statuses = [e["status"] for e in events if e["type"] == "status"]
    assert statuses[-3:] == ["running", "analyzing", "completed"]
    progress = [e for e in events if e["type"] == "progress"]
    ks = [e["k"] for e in progress]
    assert ks == sorted(ks) and ks[-1] == len(protocol) and progress[-1]["n"] == len(protocol)
    assert {"phase", "pose_id", "eta_s", "state"} <= set(progress[0])
    assert all(e["eta_wall_s"] == 0 for e in progress)  # virtual time: no wall-clock wait
    assert events[-1]["result_id"] is not None

    with db.session() as s:
        row = repo.get(s, QASession, sess.id)
        assert row.status == "completed" and row.finished_at >= row.started_at
        assert row.conditions == {"room_lights": "off"}
        res = repo.current_result(s, sess.id)
        assert res.id == events[-1]["result_id"]
        poses, frames = repo.load_raw(s, sess.id)
        truth = s.scalars(
            select(AuditEvent.detail).where(
                AuditEvent.action == "session.simulated", AuditEvent.entity_id == str(sess.id)
            )
        ).one()["extrinsics"]
    # every pose of the protocol was stored, in order, with the achieved read-back
    assert poses.pose_id == tuple(p.pose_id for p in protocol.poses)
    np.testing.assert_array_equal(poses.intended, protocol.intended)
    np.testing.assert_allclose(poses.achieved, protocol.intended, atol=0.2)  # FK of read-back
    # 8 frames/s over the whole run (moves included): nothing was dropped
    span = frames.t_s[-1] - frames.t_s[0]
    assert len(frames) == pytest.approx(span * 8 + 1, abs=2)
    # the calibration found the simulated tracker's hidden pose
    cal = res.document["calibration"]
    np.testing.assert_allclose(cal["delta_AM_mm"], truth["delta_AM_mm"], atol=0.1)
    dR = Rotation.from_matrix(cal["R_HA"]) * Rotation.from_matrix(truth["R_HA"]).inv()
    assert np.degrees(dR.magnitude()) < 0.5
    # a polaris-like tracker is well inside the SRS profile: RMSE near its noise level
    noise = TRACKER_PRESETS["polaris-like"].position_noise_mm
    assert res.verdict_status == "ok"
    for axis, sd in zip(("lr_mm", "si_mm", "ap_mm"), noise, strict=True):
        assert 0.5 * sd < res.summary[f"max_rmse.{axis}"] < 0.5  # noise floor .. tolerance


def test_frames_are_persisted_per_pose_while_running_and_abort_keeps_them(db: Database) -> None:
    did, pid = _catalogue(db)
    worker = SessionWorker(db, sim_speed=25.0)
    worker.start()
    try:
        sess = worker.start_acquisition(device_id=did, phantom_id=pid, protocol_name="daily-quick")
        with worker.subscribe(sess.id) as sub:
            ev = _wait_for(sub, lambda e: e["type"] == "progress" and e["k"] >= 4)
            # the ETA a person waits for is virtual time over the 25x speed-up
            assert ev["eta_s"] > 0 and ev["eta_wall_s"] == pytest.approx(ev["eta_s"] / 25, abs=0.1)
            # still running, and the three finished poses are already in the database
            assert _status(db, sess.id).status == "running"
            assert _blocks(db, sess.id) >= 3
            with db.session() as s:
                partial, _ = repo.load_raw(s, sess.id)
            assert partial.pose_id[:3] == ("CT01", "CT02", "CT03")
            assert worker.abort(sess.id) == "aborted"
            final = _wait_for(sub, lambda e: e["type"] == "status" and e["status"] == "aborted")
        assert worker.wait(sess.id, 30)
        row = _status(db, sess.id)
        assert row.status == "aborted" and "aborted by the operator" in row.failure_reason
        assert final["reason"] == row.failure_reason
        with db.session() as s:
            poses, frames = repo.load_raw(s, sess.id)
            assert repo.current_result(s, sess.id) is None
        n_planned = len(get_protocol("daily-quick"))
        assert 3 <= len(poses) < n_planned
        # every frame received, including those after the last complete pose, was kept
        assert frames.device_frame is not None
        np.testing.assert_array_equal(frames.device_frame, np.arange(len(frames)))
        assert frames.t_s[-1] > poses.t_end_s[-1]
    finally:
        worker.shutdown()


def test_busy_phantom_is_refused(db: Database) -> None:
    did, pid = _catalogue(db)
    with db.transaction() as s:
        other_pid = add_phantom(s, name="second").id
        other_did = add_device(s, name="second", tracker_source="sim:hd-surface-like").id
    worker = SessionWorker(db, sim_speed=25.0)
    worker.start()
    try:
        first = worker.start_acquisition(device_id=did, phantom_id=pid, protocol_name="daily-quick")
        with pytest.raises(
            PhantomBusyError, match=f"phantom {pid} is busy with session {first.id}"
        ):
            worker.start_acquisition(
                device_id=other_did, phantom_id=pid, protocol_name="daily-quick"
            )
        with db.session() as s:  # the refused request left nothing behind
            assert s.scalar(select(func.count()).select_from(QASession)) == 1
        # another phantom is free
        second = worker.start_acquisition(
            device_id=other_did, phantom_id=other_pid, protocol_name="daily-quick"
        )
        for sid in (first.id, second.id):
            worker.abort(sid)
            assert worker.wait(sid, 30)
            assert _status(db, sid).status == "aborted"
        # once the first session is over, its phantom takes a new one
        third = worker.start_acquisition(device_id=did, phantom_id=pid, protocol_name="daily-quick")
        worker.abort(third.id)
        assert worker.wait(third.id, 30)
        with pytest.raises(repo.ConflictError, match="already aborted"):
            worker.abort(third.id)
    finally:
        worker.shutdown()


_VICTIM = textwrap.dedent(
    """
    import sys, time
    from app.jobs.worker import SessionWorker
    from app.storage.engine import Database
    db = Database(sys.argv[1])
    w = SessionWorker(db, sim_speed=20.0, lease_ttl_s=3.0, heartbeat_s=0.2)
    w.start()
    sess = w.start_acquisition(device_id=int(sys.argv[2]), phantom_id=int(sys.argv[3]),
                               protocol_name="daily-quick")
    print(sess.id, flush=True)
    time.sleep(600)
    """
)


def test_a_killed_server_leaves_interrupted_sessions_with_their_data(db: Database) -> None:
    did, pid = _catalogue(db)
    with db.transaction() as s:
        done = repo.create_session(s, device_id=did, profile_name="srs", profile_version=1)
        repo.set_status(s, done.id, "completed")
        done_id = done.id
    proc = subprocess.Popen(
        [sys.executable, "-c", _VICTIM, db.url, str(did), str(pid)],
        cwd=REPO_ROOT, stdout=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(REPO_ROOT)},
    )  # fmt: skip
    try:
        sid = int(proc.stdout.readline())
        with db.transaction() as s:  # queued behind the victim's back, never started
            queued_id = repo.create_session(
                s, device_id=did, profile_name="srs", profile_version=1
            ).id
        deadline = time.monotonic() + 60
        while _blocks(db, sid) < 3:
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)  # no clean-up at all, as in a power cut
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert _status(db, sid).status == "running"
    n_blocks = _blocks(db, sid)

    worker = SessionWorker(db, sim_speed=math.inf, lease_ttl_s=1.0, heartbeat_s=0.2)
    recovered = worker.start()
    try:
        # The victim's lease (3 s) has not expired yet: only the session no lease covers is
        # recovered at once; the victim's follows when its lease runs out.
        assert recovered == [queued_id]
        assert _status(db, sid).status == "running"
        deadline = time.monotonic() + 15
        while _status(db, sid).status == "running":
            assert time.monotonic() < deadline, "the expired lease was never reaped"
            time.sleep(0.1)
        row = _status(db, sid)
        assert row.status == "interrupted" and "server stopped while the session was running" in (
            row.failure_reason or ""
        )
        assert _status(db, queued_id).status == "interrupted"
        assert _status(db, done_id).status == "completed"
        assert _blocks(db, sid) == n_blocks >= 3
        with db.session() as s:
            poses, frames = repo.load_raw(s, sid)
        assert poses.pose_id[:3] == ("CT01", "CT02", "CT03") and len(frames) > 0
        # the phantom is free again
        again = worker.start_acquisition(device_id=did, phantom_id=pid, protocol_name="daily-quick")
        assert worker.wait(again.id, 60)
        assert _status(db, again.id).status == "completed"
    finally:
        worker.shutdown()


def test_shutdown_interrupts_running_sessions(db: Database) -> None:
    did, pid = _catalogue(db)
    worker = SessionWorker(db, sim_speed=10.0)
    worker.start()
    sess = worker.start_acquisition(device_id=did, phantom_id=pid, protocol_name="daily-quick")
    with worker.subscribe(sess.id) as sub:
        _wait_for(sub, lambda e: e["type"] == "progress" and e["k"] >= 2)
    worker.shutdown()
    row = _status(db, sess.id)
    assert row.status == "interrupted" and "shut down" in row.failure_reason
    with pytest.raises(repo.ConflictError, match="shutting down"):
        worker.start_acquisition(device_id=did, phantom_id=pid, protocol_name="daily-quick")


def test_a_job_that_lost_its_lease_keeps_the_reapers_interrupted(db: Database) -> None:
    """Another process reaped the lease (as after a network split): this process stops
    its phantom at the next heartbeat, and its own "aborted" does not overwrite the
    first final status."""
    did, pid = _catalogue(db)
    worker = SessionWorker(db, sim_speed=10.0, heartbeat_s=0.1)
    worker.start()
    try:
        sess = worker.start_acquisition(device_id=did, phantom_id=pid, protocol_name="daily-quick")
        with worker.subscribe(sess.id) as sub:
            _wait_for(sub, lambda e: e["type"] == "progress" and e["k"] >= 2)
        with db.transaction() as s:  # what a reaper in another process does
            far = utcnow() + dt.timedelta(days=1)
            assert leases.reap_expired(s, now=far) == [sess.id]
        assert worker.wait(sess.id, 30)
        row = _status(db, sess.id)
        assert row.status == "interrupted", row.failure_reason
        assert "lost" not in (row.failure_reason or "")
        n = _blocks(db, sess.id)
        assert n >= 2
        time.sleep(0.5)
        assert _blocks(db, sess.id) == n  # the phantom stopped
        with db.session() as s:
            actions = s.scalars(
                select(AuditEvent.action).where(
                    AuditEvent.entity_id == str(sess.id), AuditEvent.action.like("session.%")
                )
            ).all()
        assert "session.interrupted" in actions and "session.aborted" not in actions
    finally:
        worker.shutdown()


def test_hardware_that_cannot_open_fails_the_session(db: Database, worker: SessionWorker) -> None:
    with db.transaction() as s:
        did = add_device(s, tracker_source="sim:no-such-preset").id
        pid = add_phantom(s).id
    sess = worker.start_acquisition(device_id=did, phantom_id=pid, protocol_name="daily-quick")
    events = list(worker.subscribe(sess.id))
    assert events[-1]["status"] == "failed"
    row = _status(db, sess.id)
    assert row.status == "failed" and "no-such-preset" in row.failure_reason


def test_unknown_or_unusable_catalogue_entries(db: Database, worker: SessionWorker) -> None:
    did, pid = _catalogue(db)
    with db.transaction() as s:
        no_tracker = add_device(s, name="imports only").id
    with pytest.raises(repo.NotFoundError, match="device 999"):
        worker.start_acquisition(device_id=999, phantom_id=pid, protocol_name="daily-quick")
    with pytest.raises(repo.NotFoundError, match="protocol 'nope'"):
        worker.start_acquisition(device_id=did, phantom_id=pid, protocol_name="nope")
    with pytest.raises(repo.InvalidError, match="no tracker source"):
        worker.start_acquisition(device_id=no_tracker, phantom_id=pid, protocol_name="daily-quick")


# --------------------------------------------------------------------------- imports


def test_import_analyses_like_the_cli_and_is_idempotent(db: Database) -> None:
    sim = simulate_session(get_protocol("daily-quick"), "hd-surface-like", seed=8)
    with db.transaction() as s:
        did = add_device(s, kind="surface").id
    first = import_session(
        db, device_id=did, poses=sim.poses, frames=sim.frames, idempotency_key="upload-42",
        conditions={"room_lights": "on"}, source_format="csv",
    )  # fmt: skip
    assert first.created and first.status == "completed" and first.result_id is not None
    expected = TrackingQA(sim.poses, sim.frames).analyze(profile="srs", method="joint").to_dict()
    expected["content_sha256"] = document_sha256(expected)
    with db.session() as s:
        res = repo.current_result(s, first.session_id)
        assert res.document == expected  # exactly what `trackqa analyze --json` prints
        sess = repo.get(s, QASession, first.session_id)
        assert sess.source == "import" and sess.protocol_name == "daily-quick"
        _, frames = repo.load_raw(s, first.session_id)
    assert_bit_exact(sim.frames, frames)

    retry = import_session(
        db, device_id=did, poses=sim.poses, frames=sim.frames, idempotency_key="upload-42"
    )
    assert retry == type(first)(**{**first.__dict__, "created": False})
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(QASession)) == 1
    fresh = import_session(db, device_id=did, poses=sim.poses, frames=sim.frames)
    assert fresh.created and fresh.session_id != first.session_id


def test_import_that_cannot_be_analysed_keeps_the_data(db: Database) -> None:
    sim = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=9)
    late = sim.frames.shifted(5000.0)
    with db.transaction() as s:
        did = add_device(s).id
    out = import_session(db, device_id=did, poses=sim.poses, frames=late, idempotency_key="x")
    assert out.created and out.status == "failed" and out.result_id is None
    assert "no frames in its dwell window" in out.failure_reason
    with db.session() as s:
        _, frames = repo.load_raw(s, out.session_id)
    assert_bit_exact(late, frames)
    again = import_session(db, device_id=did, poses=sim.poses, frames=late, idempotency_key="x")
    assert again.session_id == out.session_id and not again.created


def test_import_to_unknown_device_or_profile(db: Database) -> None:
    sim = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=9)
    with db.transaction() as s:
        did = add_device(s).id
    with pytest.raises(repo.NotFoundError, match="device 77"):
        import_session(db, device_id=77, poses=sim.poses, frames=sim.frames)
    with pytest.raises(repo.NotFoundError, match="tolerance profile 'strict'"):
        import_session(db, device_id=did, poses=sim.poses, frames=sim.frames, profile_name="strict")
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(QASession)) == 0
        assert (
            s.get(Device, did) is not None
            and s.scalar(select(func.count()).select_from(Phantom)) == 0
        )


def test_submit_a_created_session_then_reanalyze(db: Database, worker: SessionWorker) -> None:
    did, pid = _catalogue(db)

    def queued() -> int:
        with db.transaction() as s:
            return repo.create_session(
                s, device_id=did, phantom_id=pid, protocol_name="daily-quick",
                protocol_version=1, profile_name="srs", profile_version=1,
            ).id  # fmt: skip

    sid = queued()
    worker.submit_acquisition(sid)
    assert worker.wait(sid, 60)
    assert _status(db, sid).status == "completed"
    with pytest.raises(repo.ConflictError, match="only a queued acquisition"):
        worker.submit_acquisition(sid)

    with db.session() as s:
        first = repo.current_result(s, sid)
    new_id = worker.reanalyze(sid, method="sequential")
    with db.session() as s:
        results = repo.list_results(s, sid)
    assert [r.id for r in results] == [first.id, new_id]
    assert [r.method for r in results] == ["joint", "sequential"]
    assert results[0].document == first.document

    # a second queued session for a phantom that is in use is refused and marked failed
    busy, blocker = queued(), queued()
    with db.transaction() as s:  # as if another process were running it
        repo.set_status(s, blocker, "running")
        assert leases.acquire(s, session_id=blocker, phantom_id=pid, owner="elsewhere:1")
    with pytest.raises(PhantomBusyError):
        worker.submit_acquisition(busy)
    row = _status(db, busy)
    assert row.status == "failed" and f"busy with session {blocker}" in row.failure_reason


def test_full_paper_protocol_through_the_worker(db: Database, worker: SessionWorker) -> None:
    did, pid = _catalogue(db)
    sess = worker.start_acquisition(device_id=did, phantom_id=pid, protocol_name="paper-2016")
    assert worker.wait(sess.id, 240)
    with db.session() as s:
        assert repo.get(s, QASession, sess.id).status == "completed"
        res = repo.current_result(s, sess.id)
        size = repo.raw_size_bytes(s, sess.id)
        poses, frames = repo.load_raw(s, sess.id)
    print(f"\n[{db.dialect}] paper-2016 via the worker: {len(frames)} frames, {size / 1e6:.3f} MB")
    assert len(poses) == len(get_protocol("paper-2016")) == 112
    assert size < 2_000_000
    # judged against the achieved pose, a polaris-like tracker lands near the seed's
    # Table I, and passes SRS
    assert res.document["reference"] == "achieved"
    assert res.verdict_status == "ok"
    got = [res.document["evaluation"]["max_rmse"][a] for a in AXES]
    for axis, value, ref in zip(AXES, got, TABLE_I_MAX["polaris-like"], strict=True):
        assert 0.5 * ref < value < 1.7 * ref, (axis, value, ref)
