"""One acquisition on a phantom: open the hardware, run the protocol, store every pose's
frames as it ends, then hand the session to the analysis.

Lifecycle of an acquisition session::

    queued → running → analyzing → completed
                  ↘ aborted (stop requested; data kept)
                  ↘ failed (phantom fault, lost tracker, analysis error; reason kept)
    any active status → interrupted (its process died: its lease expired)

Every pose's frames are written in their own transaction as soon as the pose's dwell ends
(:meth:`AcquisitionJob.on_pose`), so a crash loses at most the pose in hand. Progress goes
to this process's streams at once and, throttled, to ``QASession.progress`` and the
other processes' streams.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.core.clock import Clock, RealClock, ScaledClock, SimClock
from app.core.data import FrameSet
from app.jobs.service import SessionService
from app.storage import leases
from app.storage import repository as repo
from app.storage.models import QASession
from app.storage.rawcodec import pose_block_fields
from app.storage.vocab import ACTIVE_STATUSES, SessionStatus

log = logging.getLogger(__name__)


def _geometry(data: dict[str, Any] | None) -> Any:
    if not data:
        return None
    from app.core.kinematics import PhantomGeometry

    return PhantomGeometry.from_dict(data)


def _slice_frames(frames: FrameSet, start: int) -> FrameSet:
    return repo.take_frames(frames, slice(start, len(frames)))


@dataclass(frozen=True)
class JobOptions:
    """What every acquisition job of a worker shares (:class:`~app.jobs.worker.SessionWorker`
    holds one and hands it to each job).

    ``sim_speed`` accelerates simulated hardware (a ``sim://`` phantom with a ``sim:``
    tracker; ``math.inf`` jumps through every wait). ``tracker_seed`` fixes the simulated
    tracker's randomness (None: the session id). ``phantom_hosts``: the hosts a network
    phantom may be on. ``push_hub``: the frames posted over HTTP, for ``push:`` trackers.
    ``sim_speed`` also accelerates ``trackqa ndi-sim`` and the phantom it serves, once both
    have said they are simulators (anything else is reopened in real time).
    """

    sim_speed: float = 1.0
    tracker_seed: int | None = None
    progress_interval_s: float = 0.5
    phantom_hosts: tuple[str, ...] = ()
    push_hub: Any = None
    #: the hosts ``ndi://`` trackers may reach, and where their ROM files are
    tracker_hosts: tuple[str, ...] = ()
    ndi_rom_dir: str = "."


class AcquisitionJob:
    """Runs one queued session in its own thread; ``stop(reason)`` from any thread.

    ``shutting_down()`` tells whether a stop comes from the server shutting down (the
    session then ends ``interrupted``).
    """

    def __init__(
        self,
        service: SessionService,
        session_id: int,
        phantom_id: int,
        options: JobOptions,
        *,
        shutting_down: Any = None,
    ) -> None:
        self.service = service
        self.db = service.db
        self.session_id = session_id
        self.phantom_id = phantom_id
        self.options = options
        self.seed = options.tracker_seed if options.tracker_seed is not None else session_id
        self._shutting_down = shutting_down or (lambda: False)
        self._lock = threading.Lock()
        self.runner: Any = None
        self.abort_reason: str | None = None
        self.thread: threading.Thread | None = None
        self._n_saved = 0
        self._last_key: Any = None
        self._last_t = 0.0
        self._speed = 1.0

    # -- control from other threads ------------------------------------------------------
    def start(self, on_exit: Any = None) -> None:
        def target() -> None:
            try:
                self.run()
            finally:
                if on_exit is not None:
                    on_exit(self)

        self.thread = threading.Thread(
            target=target, name=f"trackqa-session-{self.session_id}", daemon=True
        )
        self.thread.start()

    def stop(self, reason: str) -> None:
        """Stop the phantom now (or before it starts); the data so far is kept."""
        with self._lock:
            if self.abort_reason is None:
                self.abort_reason = reason
            runner = self.runner
        if runner is not None:
            runner.stop(reason)

    # -- the thread ----------------------------------------------------------------------
    def run(self) -> None:
        """Never raises: the session always gets a final status."""
        sid = self.session_id
        try:
            self._acquire_and_analyze()
        except Exception as exc:
            log.exception("session %s crashed", sid)
            reason = f"internal error: {type(exc).__name__}: {exc}"
            with contextlib.suppress(Exception):
                with self.db.session() as s:
                    active = repo.get(s, QASession, sid).status in ACTIVE_STATUSES
                if active:
                    self.service.finish(sid, SessionStatus.FAILED, reason)

    def _clock(self, simulated: bool) -> Clock:
        if not simulated or self.options.sim_speed == 1.0:
            return RealClock()
        if math.isinf(self.options.sim_speed):
            return SimClock()
        return ScaledClock(self.options.sim_speed)

    def _begin(self) -> tuple[str, Any] | None:
        """Read the session's set-up and mark it running; None if stopped before it began."""
        sid = self.session_id
        with self.db.transaction() as s:
            sess = repo.get(s, QASession, sid)
            device, phantom_row = sess.device, sess.phantom
            assert phantom_row is not None
            setup = {
                "protocol": repo.resolve_protocol(
                    s, str(sess.protocol_name), sess.protocol_version
                ),
                "port_url": phantom_row.port_url,
                "geometry": phantom_row.geometry,
                "tracker_spec": str(device.tracker_source),
                "device_id": device.id,
                "profile": repo.resolve_profile(s, sess.profile_name, sess.profile_version),
            }
            with self._lock:
                reason = self.abort_reason
            if reason is not None:
                status = (
                    SessionStatus.INTERRUPTED if self._shutting_down() else SessionStatus.ABORTED
                )
                event = self.service.set_status(s, sid, status, reason=reason)
            else:
                event = self.service.set_status(s, sid, SessionStatus.RUNNING)
        self.service.publish(sid, event)
        return None if reason is not None else (SessionStatus.RUNNING, setup)

    def _acquire_and_analyze(self) -> None:
        from app.hardware.phantom import PhantomError, is_simulated
        from app.hardware.runner import TrajectoryRunner
        from app.hardware.trackers import TrackerError, is_simulated_tracker
        from app.hardware.trackers.ndi import emulated_hardware

        begun = self._begin()
        if begun is None:
            return
        setup = begun[1]
        sid = self.session_id
        spec = setup["tracker_spec"]
        simulated = is_simulated(setup["port_url"]) and is_simulated_tracker(spec)
        clock = self._clock(simulated)
        # Virtual seconds per wall second: the ETA a person waits is eta_s / speed.
        self._speed = math.inf if isinstance(clock, SimClock) else getattr(clock, "speed", 1.0)

        # trackqa ndi-sim with the phantom it serves: accelerated once both say so
        maybe_emulated = (
            not simulated
            and spec.startswith("ndi:")
            and self.options.sim_speed != 1.0
            and math.isfinite(self.options.sim_speed)
        )
        if maybe_emulated:
            clock = ScaledClock(self.options.sim_speed)
            self._speed = self.options.sim_speed

        phantom = tracker = None
        try:
            try:
                phantom, tracker = self._open(setup, spec, clock)
                if maybe_emulated and not emulated_hardware(phantom, tracker):
                    for part in (tracker, phantom):
                        with contextlib.suppress(Exception):
                            part.close()
                    phantom = tracker = None
                    clock, self._speed = RealClock(), 1.0  # real hardware: real time
                    phantom, tracker = self._open(setup, spec, clock)
            except (PhantomError, TrackerError, ValueError, OSError) as exc:
                self.service.finish(sid, SessionStatus.FAILED, f"cannot open the hardware: {exc}")
                return
            protocol, profile = setup["protocol"], setup["profile"]
            targets = (  # an adaptive dwell's standard-error targets, from the session's profile
                protocol.adaptive_dwell.targets(
                    profile.translation_tolerance_mm, profile.rotation_tolerance_deg
                )
                if protocol.adaptive_dwell is not None
                else None
            )
            runner = TrajectoryRunner(
                phantom, tracker, protocol, clock=clock,
                on_progress=self.on_progress, on_pose=self.on_pose, dwell_targets=targets,
            )  # fmt: skip
            with self._lock:
                self.runner = runner
                pending = self.abort_reason
            if pending is not None:
                runner.stop(pending)
            truth = getattr(tracker, "extrinsics", None)
            if truth is not None:
                with self.db.transaction() as s:
                    repo.audit(s, "session.simulated", "session", sid,
                               detail={"tracker": spec, "seed": self.seed,
                                       "extrinsics": truth})  # fmt: skip
            try:
                result = runner.run()
            except Exception:
                runner.stop("internal error")
                raise
        finally:
            if tracker is not None:
                with contextlib.suppress(Exception):
                    tracker.close()
                stream = getattr(tracker, "stream_detail", None)
                if stream is not None:  # an ndi: stream: the tracker, polls not fetched
                    detail = stream()
                    with contextlib.suppress(Exception), self.db.transaction() as s:
                        repo.audit(s, "session.tracker", "session", sid, detail=detail)
                        if detail.get("emulated"):  # trackqa ndi-sim: simulated data
                            marked = {"tracker": spec, "emulator": detail["version"]}
                            repo.audit(s, "session.simulated", "session", sid, detail=marked)
                push_detail = getattr(tracker, "audit_detail", None)
                if push_detail is not None:  # offset and set-aside count of a push: stream
                    with contextlib.suppress(Exception), self.db.transaction() as s:
                        repo.audit(s, "session.push", "session", sid, detail=push_detail())
            if phantom is not None:
                with contextlib.suppress(Exception):
                    phantom.close()

        # Frames after the last completed pose (an abort mid-dwell, a fault) are kept too.
        tail = _slice_frames(result.frames, self._n_saved)
        if len(tail):
            with self.db.transaction() as s:
                repo.save_pose_block(s, sid, tail)

        if result.status != SessionStatus.COMPLETED:
            status = result.status
            if self._shutting_down() and status == SessionStatus.ABORTED:
                status = SessionStatus.INTERRUPTED
            self.service.finish(sid, status, result.reason or None)
            return

        with self.db.transaction() as s:
            event = self.service.set_status(s, sid, SessionStatus.ANALYZING)
        self.service.publish(sid, event)
        self.service.analyze(sid)

    def _open(self, setup: dict[str, Any], spec: str, clock: Clock) -> tuple[Any, Any]:
        from app.hardware.phantom import open_phantom
        from app.hardware.trackers import open_tracker

        phantom = open_phantom(
            setup["port_url"], _geometry(setup["geometry"]), clock=clock,
            allowed_hosts=self.options.phantom_hosts,
        )  # fmt: skip
        try:
            tracker = open_tracker(
                spec, phantom=phantom, clock=clock, seed=self.seed,
                push_hub=self.options.push_hub, device_id=setup["device_id"],
                allowed_hosts=self.options.tracker_hosts,
                rom_dir=Path(self.options.ndi_rom_dir),
            )  # fmt: skip
        except BaseException:
            phantom.close()
            raise
        return phantom, tracker

    # -- runner callbacks (the job thread) -------------------------------------------------
    def on_pose(self, rec: Any) -> None:
        with self.db.transaction() as s:
            repo.save_pose_block(s, self.session_id, rec.frames, **pose_block_fields(rec))
        self._n_saved += len(rec.frames)

    def on_progress(self, ev: Any) -> None:
        event = {
            "type": "progress",
            "phase": ev.phase,
            "state": ev.state,
            "k": ev.k,
            "n": ev.n,
            "pose_id": ev.pose_id,
            "eta_s": round(float(ev.eta_s), 1),
            "eta_wall_s": round(float(ev.eta_s) / self._speed, 1),
            "elapsed_s": round(float(ev.elapsed_s), 1),
        }
        self.service.publish(self.session_id, event)
        key = (ev.k, ev.state)
        now = time.monotonic()
        if key != self._last_key or now - self._last_t >= self.options.progress_interval_s * 4:
            self._last_key, self._last_t = key, now
            with self.db.transaction() as s:
                row = repo.get(s, QASession, self.session_id)
                row.progress = {k: v for k, v in event.items() if k != "type"}
                leases.record_event(s, self.session_id, event, self.service.owner)
