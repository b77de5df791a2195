"""The trajectory runner with the simulated phantom (real driver, real socket) and sim: tracker."""

from __future__ import annotations

import itertools
import threading
from collections.abc import Iterator

import numpy as np
import pytest

from app.core.clock import ScaledClock, SimClock
from app.core.data import FrameSet
from app.core.protocols import Protocol, ProtocolPose, get_protocol
from app.core.simulator import TrackerPreset, TrackerSimulator
from app.hardware.phantom import SerialPhantom, open_phantom
from app.hardware.phantom import protocol as proto
from app.hardware.runner import PoseRecord, ProgressEvent, RunResult, TrajectoryRunner
from app.hardware.trackers import TrackerError, open_tracker
from app.hardware.trackers.sim import SimTrackerSource

pytestmark = pytest.mark.timeout(60)
QUICK = get_protocol("daily-quick")


@pytest.fixture
def opened() -> Iterator:
    phantoms: list[SerialPhantom] = []

    def make(faults: str = "", seed: int = 1, clock=None):
        clock = clock or SimClock()
        ph = open_phantom(f"sim://?seed={seed}&faults={faults}", clock=clock)
        assert isinstance(ph, SerialPhantom)
        ph.reply_timeout_s = ph._port.timeout = 0.2
        phantoms.append(ph)
        return ph, clock

    yield make
    for ph in phantoms:
        ph.close()


def assert_no_lost_frames(res: RunResult, rate_hz: float, virtual: bool = True) -> None:
    """Every frame the tracker made, once and in order, up to the end of the run."""
    f = res.frames
    assert f.device_frame is not None and f.host_time_s is not None
    np.testing.assert_array_equal(f.device_frame, np.arange(len(f)))
    np.testing.assert_allclose(np.diff(f.t_s), 1.0 / rate_hz, atol=1e-9)
    assert res.ended_s - 1.0 / rate_hz <= f.t_s[-1]
    if virtual:  # on a running clock the last read comes a moment after the end
        assert f.t_s[-1] <= res.ended_s + 1e-6
    assert np.all(f.host_time_s >= f.t_s - 1e-6)


def test_run_completes_with_dwell_windows_and_records(opened) -> None:
    ph, clock = opened()
    tracker = open_tracker("sim:polaris-like", phantom=ph, clock=clock, seed=5)
    events: list[ProgressEvent] = []
    records: list[PoseRecord] = []
    res = TrajectoryRunner(
        ph, tracker, QUICK, clock=clock, on_progress=events.append, on_pose=records.append
    ).run()
    assert res.status == "completed" and res.reason == ""
    n = len(QUICK)
    assert len(res.poses) == n == len(records)
    assert res.poses.pose_id == tuple(p.pose_id for p in QUICK.poses)
    np.testing.assert_array_equal(res.poses.intended, QUICK.intended)
    # dwell windows: the protocol's dwell, after the move and the settle margin
    np.testing.assert_allclose(res.poses.t_end_s - res.poses.t_start_s, QUICK.dwell_s, atol=1e-9)
    gaps = res.poses.t_start_s[1:] - res.poses.t_end_s[:-1]
    assert np.all(gaps >= QUICK.settle_margin_s + 0.3 - 1e-9)  # a move takes ≥ t_acc
    # achieved poses are FK of the encoders: near the command, never equal to it
    dev = np.abs(res.poses.achieved - res.poses.intended)
    assert dev.max() < 0.2 and np.all(dev.max(axis=1) > 1e-5)
    assert_no_lost_frames(res, 8.0)
    # the records partition the frames
    parts = FrameSet.concatenate([r.frames for r in records])
    np.testing.assert_array_equal(parts.t_s, res.frames.t_s[: len(parts)])
    # progress: pose k of n, ETA falling to zero
    assert events[0].state == "checking" and events[-1].state == "completed"
    assert (events[-1].k, events[-1].n, events[-1].eta_s) == (n, n, 0.0)
    moving = [e for e in events if e.state == "moving"]
    assert [e.k for e in moving] == list(range(1, n + 1))
    # once the measured move times replace the nominal one, the ETA only falls
    assert all(a.eta_s > b.eta_s for a, b in itertools.pairwise(moving[5:]))
    assert moving[-1].eta_s < QUICK.dwell_s + QUICK.settle_margin_s + 10.0
    assert {e.state for e in events} == {"checking", "moving", "settling", "dwell", "completed"}


def test_tracker_observes_the_achieved_pose_not_the_command(opened) -> None:
    ph, clock = opened(seed=3)
    exact = TrackerPreset(
        name="exact", kind="ir", frame_rate_hz=10.0,
        position_noise_mm=(0, 0, 0), rotation_noise_deg=(0, 0, 0),
    )  # fmt: skip
    src = SimTrackerSource(exact, phantom=ph, clock=clock, seed=9)
    res = TrajectoryRunner(ph, src, QUICK, clock=clock).run()
    assert res.status == "completed"
    f = res.frames
    ref = TrackerSimulator(exact, extrinsics=src.tracker.extrinsics)
    seen = ref.observe(f.t_s, ph.simulator.true_pose_at(f.t_s))
    np.testing.assert_allclose(f.position_mm, seen.position_mm, atol=1e-9)
    # in the dwell windows, the command would put M elsewhere by the actuator error
    k = np.searchsorted(res.poses.t_start_s, f.t_s, side="right") - 1
    inside = (k >= 0) & (f.t_s <= res.poses.t_end_s[np.maximum(k, 0)])
    commanded = ref.observe(f.t_s[inside], res.poses.intended[k[inside]])
    off = np.linalg.norm(f.position_mm[inside] - commanded.position_mm, axis=1)
    assert np.median(off) > 5e-3
    # and the achieved pose (FK of the encoders) predicts it to within the encoder step
    achieved = ref.observe(f.t_s[inside], res.poses.achieved[k[inside]])
    assert np.max(np.linalg.norm(f.position_mm[inside] - achieved.position_mm, axis=1)) < 0.01
    # frames during moves see the platform in between
    assert (~inside).sum() > 0


@pytest.mark.parametrize(
    ("faults", "status", "reason", "n_done"),
    [
        (
            "fault@5:4",
            "failed",
            "phantom fault 4: drive fault (amplifier over-current or over-temperature) "
            "at pose 5 of 25 (CT05)",
            4,
        ),
        ("stall@3", "failed", "phantom still moving after 60 s at pose 3 of 25 (CT03)", 2),
        ("disconnect@40", "failed", "lost", None),
        ("drop@30+", "failed", "did not answer", None),
        ("drop@10", "completed", "", 25),
        ("garble@10,garble@33", "completed", "", 25),
    ],
)
def test_injected_faults_end_in_a_clear_state(opened, faults, status, reason, n_done) -> None:
    ph, clock = opened(faults=faults)
    tracker = open_tracker("sim:polaris-like", phantom=ph, clock=clock, seed=2)
    res = TrajectoryRunner(ph, tracker, QUICK, clock=clock).run()
    assert res.status == status
    assert reason in res.reason
    if n_done is not None:
        assert len(res.poses) == n_done
    assert 0 < len(res.poses) <= len(QUICK)
    assert_no_lost_frames(res, 8.0)
    sim = ph.simulator
    assert sim is not None
    if faults.startswith("stall"):
        assert sim._latched == 1  # the runner stopped the stalled phantom
    if faults.startswith("fault"):
        assert sim._latched == 4  # a fault is left for the operator to read


def test_unreachable_protocol_is_refused_before_moving(opened) -> None:
    ph, clock = opened()
    bad = Protocol(
        name="too-far",
        poses=(
            ProtocolPose("ok", "evaluation", lr_mm=5.0),
            ProtocolPose("lift", "evaluation", ap_mm=70.0),
        ),
    )
    tracker = open_tracker("sim:polaris-like", phantom=ph, clock=clock)
    res = TrajectoryRunner(ph, tracker, bad, clock=clock).run()
    assert res.status == "failed"
    assert "refused before moving: pose 2 (lift" in res.reason and "strut" in res.reason
    assert len(res.poses) == 0
    sim = ph.simulator
    assert sim is not None and sim.moves_received == 0
    assert not any(proto.decode_line(raw).startswith("MOVE") for raw in sim.received)


def test_stop_from_progress_callback_keeps_data(opened) -> None:
    ph, clock = opened()
    tracker = open_tracker("sim:polaris-like", phantom=ph, clock=clock)
    runner: TrajectoryRunner

    def on_progress(ev: ProgressEvent) -> None:
        if ev.k == 3 and ev.state == "dwell":
            runner.stop()

    runner = TrajectoryRunner(ph, tracker, QUICK, clock=clock, on_progress=on_progress)
    res = runner.run()
    assert res.status == "aborted"
    assert res.reason == "stopped by the operator at pose 3 of 25 (CT03)"
    assert len(res.poses) == 2
    assert ph.status().fault_code == 1  # stopped, latched
    assert_no_lost_frames(res, 8.0)


def test_stop_from_another_thread(opened) -> None:
    clock = ScaledClock(200.0)
    ph, _ = opened(clock=clock)
    tracker = open_tracker("sim:hd-surface-like", phantom=ph, clock=clock, seed=4)
    two = threading.Event()
    records: list[PoseRecord] = []

    def on_pose(rec: PoseRecord) -> None:
        records.append(rec)
        if len(records) == 2:
            two.set()

    runner = TrajectoryRunner(ph, tracker, QUICK, clock=clock, on_pose=on_pose)
    box: list[RunResult] = []
    th = threading.Thread(target=lambda: box.append(runner.run()))
    th.start()
    assert two.wait(30)
    runner.stop()
    th.join(30)
    assert not th.is_alive()
    res = box[0]
    assert res.status == "aborted" and "stopped by the operator" in res.reason
    assert 2 <= len(res.poses) < len(QUICK)
    assert ph.status().fault_code == 1
    assert_no_lost_frames(res, 4.0, virtual=False)


class _FailingTracker(SimTrackerSource):
    """A stream that breaks on its third read."""

    reads = 0

    def read(self) -> FrameSet:
        self.reads += 1
        if self.reads == 3:
            raise TrackerError("stream lost")
        return super().read()


def test_broken_tracker_stream_fails_the_run(opened) -> None:
    ph, clock = opened()
    res = TrajectoryRunner(
        ph, _FailingTracker("polaris-like", phantom=ph, clock=clock), QUICK, clock=clock
    ).run()
    assert res.status == "failed" and res.reason == "stream lost at pose 3 of 25 (CT03)"
    assert len(res.poses) == 2
    assert ph.status().fault_code == 1  # the runner stopped the phantom


def test_open_tracker_errors() -> None:
    with pytest.raises(TrackerError, match="needs a preset"):
        open_tracker("sim:")
    with pytest.raises(TrackerError, match="unknown tracker preset 'nope'"):
        open_tracker("sim:nope")
    with pytest.raises(TrackerError, match="unknown tracker source 'usb:3'"):
        open_tracker("usb:3")
    with pytest.raises(TrackerError, match="before start"):
        open_tracker("sim:polaris-like").read()


def test_a_failing_callback_ends_the_run_with_data_kept(opened) -> None:
    ph, clock = opened()
    tracker = open_tracker("sim:polaris-like", phantom=ph, clock=clock)

    def on_pose(rec: PoseRecord) -> None:
        if rec.index == 1:
            raise RuntimeError("disk full")

    res = TrajectoryRunner(ph, tracker, QUICK, clock=clock, on_pose=on_pose).run()
    assert res.status == "failed"
    assert res.reason == "RuntimeError: disk full at pose 2 of 25 (CT02)"
    assert len(res.poses) == 2  # the record was taken before the callback failed
    assert ph.status().fault_code == 1
    assert_no_lost_frames(res, 8.0)


def test_open_tracker_dispatches_igtl_lazily() -> None:
    from app.hardware.trackers.base import TrackerSource
    from app.hardware.trackers.igtl import IGTLSource

    src = open_tracker("igtl://127.0.0.1:18944/ProbeToTracker", clock=SimClock())
    assert isinstance(src, IGTLSource) and isinstance(src, TrackerSource)
    src.close()


def test_stop_before_the_first_move_moves_nothing(opened) -> None:
    ph, clock = opened()
    tracker = open_tracker("sim:polaris-like", phantom=ph, clock=clock)
    runner: TrajectoryRunner

    def on_progress(ev: ProgressEvent) -> None:
        if ev.state == "checking":
            runner.stop()

    runner = TrajectoryRunner(ph, tracker, QUICK, clock=clock, on_progress=on_progress)
    res = runner.run()
    assert res.status == "aborted" and res.reason.endswith("at pose 1 of 25 (CT01)")
    assert len(res.poses) == 0
    assert ph.simulator is not None and ph.simulator.moves_received == 0
