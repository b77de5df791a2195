"""The trajectory runner: drive a phantom through a protocol while recording a tracker.

Per pose: move → wait until settled → settle margin → dwell → next. The dwell windows are
stamped on the runner's clock, the clock every tracker source stamps its frames on. All
waiting goes through the injected clock, so a simulated clock runs a 30-minute protocol in
seconds while real hardware runs in real time.

With a protocol's adaptive dwell (:mod:`app.core.dwell`) each dwell ends once the pose's
mean is known to its target standard error (or at the maximum dwell, or when tracking is
lost); every record says why its dwell ended, and when its move began and settled.

Whatever happens, the data so far is kept: ``stop()`` (from any thread) or Ctrl-C stops
the phantom and ends the run ``aborted``; a phantom fault, a lost port or a broken tracker
stream ends it ``failed`` with the reason. Only poses whose dwell completed enter
``RunResult.poses``; every frame received enters ``RunResult.frames``.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from app.core.clock import Clock, RealClock
from app.core.data import FrameSet, PoseTable
from app.core.dwell import AdaptiveDwell, dwell_decision, dwell_state
from app.core.protocols import Protocol
from app.core.tolerances import SRS
from app.hardware.phantom.base import KinematicLimitError, Phantom, PhantomError, PhantomFault
from app.hardware.trackers.base import TrackerError, TrackerSource

STATES = ("checking", "moving", "settling", "dwell", "completed", "aborted", "failed")


@dataclass(frozen=True)
class ProgressEvent:
    k: int  # 1-based index of the pose in hand (poses done = k - 1 until "completed")
    n: int
    pose_id: str
    phase: str
    state: str  # one of STATES
    elapsed_s: float
    eta_s: float


@dataclass(frozen=True)
class PoseRecord:
    """One completed pose, handed to ``on_pose`` as soon as its dwell ends."""

    index: int  # 0-based position in the protocol
    pose_id: str
    phase: str
    intended: NDArray[np.float64]
    achieved: NDArray[np.float64]
    t_start_s: float
    t_end_s: float
    frames: FrameSet  # every frame received since the previous record
    dwell_end: str = "fixed"  # why the dwell ended: app.core.dwell.DWELL_END_REASONS
    t_move_s: float = float("nan")  # the move command was sent
    t_settled_s: float = float("nan")  # the phantom reported it had settled


@dataclass
class RunResult:
    status: str  # "completed" | "aborted" | "failed"
    reason: str
    poses: PoseTable
    frames: FrameSet
    n_planned: int
    started_s: float
    ended_s: float
    protocol: dict[str, object] = field(default_factory=dict)


def pose_table(records: list[PoseRecord], protocol: Protocol | None = None) -> PoseTable:
    """The :class:`PoseTable` of some completed poses (intended and achieved).

    ``extra`` carries, per pose, why its dwell ended (``dwell_end``) and when its move began
    and settled (``t_move_s``, ``t_settled_s``), on the clock of the dwell windows."""
    extra: dict[str, object] = (
        {"protocol": {"name": protocol.name, "version": protocol.version}} if protocol else {}
    )
    extra["dwell_end"] = tuple(r.dwell_end for r in records)
    extra["t_move_s"] = np.array([r.t_move_s for r in records], dtype=float)
    extra["t_settled_s"] = np.array([r.t_settled_s for r in records], dtype=float)
    return PoseTable(
        pose_id=tuple(r.pose_id for r in records),
        phase=tuple(r.phase for r in records),
        intended=np.array([r.intended for r in records]).reshape(-1, 6),
        t_start_s=np.array([r.t_start_s for r in records], dtype=float),
        t_end_s=np.array([r.t_end_s for r in records], dtype=float),
        achieved=np.array([r.achieved for r in records]).reshape(-1, 6),
        extra=extra,
    )


class TrajectoryRunner:
    """Run ``protocol`` on ``phantom`` while recording ``tracker``.

    ``settle_timeout_s`` bounds each wait for the phantom to settle (on the clock);
    ``tick_s`` is how often waits check for ``stop()`` and report progress.
    ``dwell_targets`` are the (mm, degrees) standard-error targets of an adaptive dwell;
    by default the protocol's target fraction of the ``srs`` profile's tolerances (the
    acquisition job passes the session's profile). ``check_s`` is how often an adaptive
    dwell reads the tracker and decides.
    """

    def __init__(
        self,
        phantom: Phantom,
        tracker: TrackerSource,
        protocol: Protocol,
        clock: Clock | None = None,
        on_progress: Callable[[ProgressEvent], None] | None = None,
        on_pose: Callable[[PoseRecord], None] | None = None,
        *,
        settle_timeout_s: float = 60.0,
        tick_s: float = 0.5,
        nominal_move_s: float = 2.0,
        dwell_targets: tuple[float, float] | None = None,
        check_s: float = 0.25,
    ) -> None:
        self.phantom = phantom
        self.tracker = tracker
        self.protocol = protocol
        self.clock: Clock = clock or RealClock()
        self.on_progress = on_progress
        self.on_pose = on_pose
        self.settle_timeout_s = settle_timeout_s
        self.tick_s = tick_s
        self._move_s = nominal_move_s
        self._stop = threading.Event()
        self._stop_reason = "stopped by the operator"
        self._records: list[PoseRecord] = []
        self._frames: list[FrameSet] = []
        self._t_begin = 0.0
        self._t_end = 0.0
        self._moved = False
        self._moves: list[float] = []
        self._dwells: list[float] = []
        self.check_s = check_s
        self.adaptive: AdaptiveDwell | None = protocol.adaptive_dwell
        if dwell_targets is None and self.adaptive is not None:
            dwell_targets = self.adaptive.targets(
                SRS.translation_tolerance_mm, SRS.rotation_tolerance_deg
            )
        self.dwell_targets = dwell_targets

    # -- control -----------------------------------------------------------------------
    def stop(self, reason: str = "stopped by the operator") -> None:
        """Stop the phantom and end the run as aborted; safe from any thread, idempotent."""
        first = not self._stop.is_set()
        if first:
            self._stop_reason = reason
        self._stop.set()
        if first:
            with contextlib.suppress(PhantomError):
                self.phantom.stop()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    # -- the run -----------------------------------------------------------------------
    def run(self) -> RunResult:
        self._t_begin = self.clock.now()
        poses = self.protocol.poses
        n = len(poses)
        status, reason = "completed", ""
        k = 0
        try:
            self._emit(1, "checking")
            self.phantom.check_reachable(self.protocol.intended, [p.pose_id for p in poses])
            self.tracker.start()
            self._moved = True
            for k in range(n):
                if self._stop.is_set():
                    break
                self._run_pose(k)
                if self._stop.is_set():
                    break
            if self._stop.is_set():
                status, reason = "aborted", self._where(k, self._stop_reason)
        except KeyboardInterrupt:
            self.stop(reason="interrupted")
            status, reason = "aborted", self._where(k, self._stop_reason)
        except KinematicLimitError as exc:  # the core's, and every driver's subclass of it
            if not self._moved:
                status, reason = "failed", f"refused before moving: {exc}"
            else:
                status, reason = "failed", self._where(k, str(exc))
        except Exception as exc:
            # Anything else (a callback that raised, a bug) ends the run too, data kept.
            if self._stop.is_set():
                status, reason = "aborted", self._where(k, self._stop_reason)
            else:
                what = (
                    str(exc)
                    if isinstance(exc, PhantomError | TrackerError)
                    else f"{type(exc).__name__}: {exc}"
                )
                status, reason = "failed", self._where(k, what)
                if not isinstance(exc, PhantomFault):  # a fault has stopped it already
                    with contextlib.suppress(PhantomError):
                        self.phantom.stop()
        finally:
            self._t_end = self.clock.now()
            with contextlib.suppress(Exception):  # a stream that broke, or never started
                self._frames.append(self.tracker.read())
        if status == "completed" and len(self._records) < n:
            status = "aborted"
        self._emit(min(k + 1, n), status)
        return self._result(status, reason)

    def _where(self, k: int, what: str) -> str:
        pose = self.protocol.poses[min(k, len(self.protocol.poses) - 1)]
        return f"{what} at pose {k + 1} of {len(self.protocol.poses)} ({pose.pose_id})"

    def _run_pose(self, k: int) -> None:
        pose = self.protocol.poses[k]
        self._emit(k + 1, "moving")
        t_move = self.clock.now()
        self.phantom.move_to(pose.vector)
        achieved = self.phantom.wait_settled(self.settle_timeout_s)
        t_settled = self.clock.now()
        self._moves.append(t_settled - t_move)
        self._emit(k + 1, "settling")
        if not self._wait(self.protocol.settle_margin_s, k, "settling"):
            return
        t_start = self.clock.now()
        self._emit(k + 1, "dwell")
        if self.adaptive is None:
            if not self._wait(self.protocol.dwell_of(pose), k, "dwell"):
                return
            reason = "fixed"
            parts = [self.tracker.read()]
        else:
            got = self._adaptive_dwell(t_start, k)
            if got is None:
                return
            reason, parts = got
        t_end = self.clock.now()
        self._dwells.append(t_end - t_start)
        frames = FrameSet.concatenate(parts)
        self._frames.append(frames)
        rec = PoseRecord(
            index=k,
            pose_id=pose.pose_id,
            phase=pose.phase,
            intended=pose.vector,
            achieved=np.asarray(achieved, dtype=float).reshape(6),
            t_start_s=t_start,
            t_end_s=t_end,
            frames=frames,
            dwell_end=reason,
            t_move_s=t_move,
            t_settled_s=t_settled,
        )
        self._records.append(rec)
        if self.on_pose is not None:
            self.on_pose(rec)

    def _adaptive_dwell(self, t_start: float, k: int) -> tuple[str, list[FrameSet]] | None:
        """Dwell until :func:`app.core.dwell.dwell_decision` says why to stop; (reason,
        frames read since the previous pose), or None when stopped meanwhile.

        Nothing is decided before the minimum dwell. After it, the next check comes when
        the frames so far predict the target (half that wait, at least ``check_s``, at most
        half of ``lost_after_s`` so a loss of tracking is seen in time)."""
        assert self.adaptive is not None and self.dwell_targets is not None
        policy, (target_mm, target_deg) = self.adaptive, self.dwell_targets
        parts = [self.tracker.read()]  # everything up to the dwell's start (the move)
        wait_s = policy.min_dwell_s
        while self._wait(wait_s, k, "dwell"):
            now = self.clock.now()
            parts.append(self.tracker.read())
            window = FrameSet.concatenate(parts)
            state = dwell_state(
                window.t_s, window.position_mm, window.quat_wxyz, window.valid, t_start, now
            )
            reason = dwell_decision(state, policy, target_mm, target_deg)
            if reason is not None:
                return reason, parts
            wait_s = self.check_s
            if state.n_valid >= 2 and np.isfinite(state.se_mm) and state.elapsed_s > 0:
                excess = max(state.se_mm / target_mm, state.se_deg / target_deg) ** 2
                rate = state.n_eff / state.elapsed_s  # effective frames per second
                if rate > 0:
                    wait_s = max(wait_s, 0.5 * state.n_eff * (excess - 1.0) / rate)
            wait_s = min(wait_s, 0.5 * policy.lost_after_s, policy.max_dwell_s - state.elapsed_s)
            wait_s = max(wait_s, 1e-3)
        return None

    def _wait(self, dt_s: float, k: int, state: str) -> bool:
        """Sleep ``dt_s`` on the clock in ticks; False when stopped meanwhile."""
        end = self.clock.now() + dt_s
        while not self._stop.is_set():
            rem = end - self.clock.now()
            if rem <= 0:
                return True
            self.clock.sleep(min(rem, self.tick_s))
            self._emit(k + 1, state)
        return False

    # -- progress ----------------------------------------------------------------------
    def _eta_s(self, k: int, state: str) -> float:
        """Time left: nominal timings of the poses after pose k, plus what is left of k."""
        poses = self.protocol.poses
        move = float(np.mean(self._moves)) if self._moves else self._move_s
        margin = self.protocol.settle_margin_s
        if self.adaptive is not None and self._dwells:  # adaptive: the dwells so far
            dwell = float(np.mean(self._dwells))
            rest = len(poses[k:]) * (dwell + margin + move)
        else:
            rest = sum(self.protocol.max_dwell_of(p) + margin + move for p in poses[k:])
        if state in ("completed", "aborted", "failed"):
            return 0.0
        return rest if state in ("checking", "moving") else rest - move

    def _emit(self, k: int, state: str) -> None:
        if self.on_progress is None:
            return
        n = len(self.protocol.poses)
        pose = self.protocol.poses[min(max(k, 1), n) - 1]
        self.on_progress(
            ProgressEvent(
                k=k,
                n=n,
                pose_id=pose.pose_id,
                phase=pose.phase,
                state=state,
                elapsed_s=self.clock.now() - self._t_begin,
                eta_s=self._eta_s(k - 1 if state not in STATES[4:] else k, state),
            )
        )

    def _result(self, status: str, reason: str) -> RunResult:
        return RunResult(
            status=status,
            reason=reason,
            poses=pose_table(self._records, self.protocol),
            frames=FrameSet.concatenate(self._frames),
            n_planned=len(self.protocol.poses),
            started_s=self._t_begin,
            ended_s=self._t_end,
            protocol={"name": self.protocol.name, "version": self.protocol.version},
        )
