"""The background session worker: acquisitions on phantoms, analyses, imports.

State lives in the database; the worker only holds what a running acquisition needs in
memory (its runner, so that ``abort`` can stop the phantom). Each acquisition runs in its
own thread, so a 30-minute protocol never blocks the API.

Lifecycle of an acquisition session::

    queued → running → analyzing → completed
                  ↘ aborted (stop requested; data kept)
                  ↘ failed (phantom fault, lost tracker, analysis error; reason kept)
    any active status → interrupted (the process died; found at the next start)

Every pose's frames are written in their own transaction as soon as the pose's dwell ends
(``on_pose``), so a crash loses at most the pose in hand. Progress goes to subscribers
(the SSE endpoint) through an in-process hub and, throttled, to ``QASession.progress``.

Usage from the API::

    worker = SessionWorker(db, sim_speed=settings.sim_speed)
    worker.start()                                     # marks dead sessions interrupted
    sess = worker.start_acquisition(device_id=1, phantom_id=1, protocol_name="daily-quick",
                                    profile_name="srs", requested_by_id=user.id)
    with worker.subscribe(sess.id) as events:          # dict events until a final status
        for ev in events: ...
    worker.abort(sess.id)
    outcome = worker.import_session(device_id=1, poses=..., frames=..., idempotency_key=k)
    worker.shutdown()
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from app.core.clock import Clock, RealClock, ScaledClock, SimClock
from app.core.data import FrameSet, PoseTable
from app.hardware.trackers.push import PushHub
from app.storage import repository as repo
from app.storage.db import Database
from app.storage.models import ACTIVE_STATUSES, Device, Phantom, PoseBlock, QASession

log = logging.getLogger(__name__)

#: Statuses that end a session's event stream.
FINAL_STATUSES = ("completed", "failed", "aborted", "interrupted")
#: Statuses during which the phantom is in use.
PHANTOM_BUSY_STATUSES = ("queued", "running")


class PhantomBusyError(repo.ConflictError):
    """The phantom is running another session (the API answers 409)."""

    def __init__(self, phantom_id: int, session_id: int) -> None:
        super().__init__(f"phantom {phantom_id} is busy with session {session_id}")
        self.phantom_id = phantom_id
        self.session_id = session_id


# --------------------------------------------------------------------------- pub/sub


class Subscription:
    """A stream of one session's events (dicts); iterate, or ``get(timeout_s)``.

    Iteration ends after the first event with a final status. ``get`` returns None on
    timeout (so an SSE endpoint can send keep-alives). Use as a context manager, or call
    ``close()``, to unsubscribe.
    """

    def __init__(self, hub: EventHub, session_id: int) -> None:
        self._hub = hub
        self.session_id = session_id
        self._q: queue.Queue[dict[str, Any]] = queue.Queue()
        self.finished = False

    def put(self, event: dict[str, Any]) -> None:
        self._q.put(event)

    def get(self, timeout_s: float | None = None) -> dict[str, Any] | None:
        if self.finished:
            return None
        try:
            ev = self._q.get(timeout=timeout_s)
        except queue.Empty:
            return None
        if ev.get("type") == "status" and ev.get("status") in FINAL_STATUSES:
            self.finished = True
        return ev

    def __iter__(self) -> Iterator[dict[str, Any]]:
        while not self.finished:
            ev = self.get(timeout_s=1.0)
            if ev is not None:
                yield ev

    def close(self) -> None:
        self._hub._remove(self)

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class EventHub:
    """In-process pub/sub of session events, with each session's last status and progress."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: dict[int, list[Subscription]] = {}
        self._last_progress: dict[int, dict[str, Any]] = {}

    def subscribe(
        self, session_id: int, snapshot: Callable[[], list[dict[str, Any]]] | None = None
    ) -> Subscription:
        """Subscribe; ``snapshot()`` (the current state, read from the database) runs under
        the hub's lock, so no event published meanwhile is lost or arrives before it."""
        sub = Subscription(self, session_id)
        with self._lock:
            for ev in snapshot() if snapshot is not None else []:
                sub.put(ev)
            last = self._last_progress.get(session_id)
            if last is not None:
                sub.put(last)
            self._subs.setdefault(session_id, []).append(sub)
        return sub

    def publish(self, session_id: int, event: dict[str, Any]) -> None:
        event = {"session_id": session_id, **event}
        with self._lock:
            if event.get("type") == "progress":
                self._last_progress[session_id] = event
            elif event.get("status") in FINAL_STATUSES:
                self._last_progress.pop(session_id, None)
            subs = list(self._subs.get(session_id, ()))
        for sub in subs:
            sub.put(event)

    def _remove(self, sub: Subscription) -> None:
        with self._lock:
            subs = self._subs.get(sub.session_id, [])
            if sub in subs:
                subs.remove(sub)
            if not subs:
                self._subs.pop(sub.session_id, None)


def status_event(sess: QASession) -> dict[str, Any]:
    return {
        "type": "status",
        "status": sess.status,
        "reason": sess.failure_reason,
        "result_id": None,
    }


# --------------------------------------------------------------------------- imports


@dataclass(frozen=True)
class ImportOutcome:
    """What :func:`import_session` did: the session, and whether this call created it."""

    session_id: int
    created: bool
    status: str
    failure_reason: str | None
    result_id: int | None


def import_session(
    db: Database,
    *,
    device_id: int,
    poses: PoseTable,
    frames: FrameSet,
    profile_name: str = "srs",
    profile_version: int | None = None,
    conditions: dict[str, Any] | None = None,
    analysis_options: dict[str, Any] | None = None,
    requested_by_id: int | None = None,
    idempotency_key: str | None = None,
    source_format: str | None = None,
) -> ImportOutcome:
    """Store recorded data as a new session and analyse it as ``trackqa analyze`` would.

    With an ``idempotency_key`` already used for this device, nothing is written and the
    first session is returned (``created`` False). The raw data is committed before the
    analysis; if the analysis fails the session is ``failed`` with the reason, data kept.
    """
    if idempotency_key is not None:
        idempotency_key = idempotency_key.strip()
        if not idempotency_key or len(idempotency_key) > 200:
            raise repo.InvalidError("Idempotency-Key must be 1 to 200 characters")
        with db.session() as s:
            repo.get(s, Device, device_id)
            prior = repo.find_session_by_idempotency_key(s, device_id, idempotency_key)
            if prior is not None:
                return _outcome(s, prior, created=False)
    proto = poses.extra.get("protocol") if isinstance(poses.extra, dict) else None
    proto = proto if isinstance(proto, dict) else {}
    try:
        with db.transaction() as s:
            profile = repo.resolve_profile(s, profile_name, profile_version)
            opts = dict(analysis_options or {})
            if source_format:
                opts["source_format"] = source_format
            sess = repo.create_session(
                s,
                device_id=device_id,
                profile_name=profile.name,
                profile_version=profile.version,
                protocol_name=proto.get("name"),
                protocol_version=proto.get("version"),
                requested_by_id=requested_by_id,
                conditions=conditions,
                analysis_options=opts,
                source="import",
                status="analyzing",
                idempotency_key=idempotency_key,
            )
            sess.started_at = sess.created_at
            repo.save_raw(s, sess.id, poses, frames)
            repo.audit(
                s,
                "session.import",
                "session",
                sess.id,
                user_id=requested_by_id,
                detail={
                    "device_id": device_id,
                    "n_poses": len(poses),
                    "n_frames": len(frames),
                    "format": source_format,
                    "idempotency_key": idempotency_key,
                },
            )
            sid = sess.id
    except IntegrityError:
        # A concurrent retry with the same key won the race: answer with its session.
        if idempotency_key is None:
            raise
        with db.session() as s:
            prior = repo.find_session_by_idempotency_key(s, device_id, idempotency_key)
            if prior is None:
                raise
            return _outcome(s, prior, created=False)
    _analyze(db, sid, user_id=requested_by_id)
    with db.session() as s:
        return _outcome(s, repo.get(s, QASession, sid), created=True)


def _outcome(s: Any, sess: QASession, created: bool) -> ImportOutcome:
    res = repo.current_result(s, sess.id)
    return ImportOutcome(
        session_id=sess.id,
        created=created,
        status=sess.status,
        failure_reason=sess.failure_reason,
        result_id=None if res is None else res.id,
    )


def _analyze(db: Database, session_id: int, user_id: int | None = None) -> int | None:
    """Analyse a stored session → completed with a result, or failed with the reason."""
    try:
        with db.transaction() as s:
            res = repo.analyze_session(s, session_id, created_by_id=user_id)
            repo.set_status(s, session_id, "completed")
            repo.audit(s, "session.completed", "session", session_id, user_id=user_id,
                       detail={"result_id": res.id, "verdict": res.verdict_status})  # fmt: skip
            return res.id
    except repo.RepositoryError as exc:
        reason = str(exc)
    except Exception as exc:  # never leave a session "analyzing" behind
        log.exception("analysis of session %s crashed", session_id)
        reason = f"analysis crashed: {type(exc).__name__}: {exc}"
    with db.transaction() as s:
        repo.set_status(s, session_id, "failed", reason=reason)
        repo.audit(s, "session.failed", "session", session_id, detail={"reason": reason})
    return None


# --------------------------------------------------------------------------- the worker


@dataclass
class _Job:
    session_id: int
    phantom_id: int
    thread: threading.Thread | None = None
    runner: Any = None
    abort_reason: str | None = None


def _geometry(data: dict[str, Any] | None) -> Any:
    if not data:
        return None
    from app.core.kinematics import PhantomGeometry

    return PhantomGeometry.from_dict(data)


class SessionWorker:
    """Runs acquisitions in threads; see the module docstring.

    ``sim_speed`` accelerates simulated hardware (a ``sim://`` phantom with a ``sim:``
    tracker): virtual time runs that many times faster; ``math.inf`` jumps through every
    wait. Real hardware always runs in real time. ``tracker_seed`` fixes the simulated
    tracker's randomness (default: the session id, so a demo session is reproducible).
    """

    def __init__(
        self,
        db: Database,
        *,
        sim_speed: float = 1.0,
        tracker_seed: int | None = None,
        progress_interval_s: float = 0.5,
        phantom_hosts: Collection[str] = (),
    ) -> None:
        if not sim_speed > 0:
            raise ValueError("sim_speed must be positive")
        self.db = db
        self.sim_speed = float(sim_speed)
        self.tracker_seed = tracker_seed
        self.progress_interval_s = progress_interval_s
        #: Hosts a network phantom may be on (``TRACKQA_PHANTOM_HOSTS``); none by default.
        self.phantom_hosts = tuple(phantom_hosts)
        self.hub = EventHub()
        #: Frames posted over HTTP, per device; ``push:`` sessions record from it.
        self.push_hub = PushHub()
        self._lock = threading.Lock()
        self._jobs: dict[int, _Job] = {}
        self._shutting_down = False
        self._started = False

    # -- life cycle ----------------------------------------------------------------------
    def start(self) -> list[int]:
        """Recover sessions a dead process left behind; returns their ids."""
        ids = self.recover_interrupted()
        self._started = True
        return ids

    def recover_interrupted(self) -> list[int]:
        """Mark queued/running/analyzing sessions not owned by this worker ``interrupted``.

        Call once at start-up, before accepting work: any such session belongs to a
        process that is gone. The raw data stored so far stays.
        """
        with self._lock:
            owned = set(self._jobs)
        marked: list[int] = []
        with self.db.transaction() as s:
            rows = s.scalars(select(QASession).where(QASession.status.in_(ACTIVE_STATUSES)))
            for sess in rows:
                if sess.id in owned:
                    continue
                n_blocks = s.scalar(select(func.count()).where(PoseBlock.session_id == sess.id))
                was = sess.status
                repo.set_status(
                    s,
                    sess.id,
                    "interrupted",
                    reason=(
                        f"the server stopped while the session was {was}; "
                        f"the {n_blocks} pose block(s) recorded so far are kept"
                    ),
                )
                repo.audit(s, "session.interrupted", "session", sess.id, detail={"was": was})
                marked.append(sess.id)
        for sid in marked:
            self.hub.publish(sid, {"type": "status", "status": "interrupted", "reason": None})
        return marked

    def shutdown(self, timeout_s: float = 30.0) -> None:
        """Stop every running acquisition (they end ``interrupted``) and wait for the threads."""
        with self._lock:
            self._shutting_down = True
            jobs = list(self._jobs.values())
        for job in jobs:
            job.abort_reason = "the server shut down"
            if job.runner is not None:
                job.runner.stop("the server shut down")
        deadline = time.monotonic() + timeout_s
        for job in jobs:
            if job.thread is not None:
                job.thread.join(max(0.0, deadline - time.monotonic()))

    def active_sessions(self) -> list[int]:
        with self._lock:
            return sorted(self._jobs)

    def wait(self, session_id: int, timeout_s: float | None = None) -> bool:
        """Wait for a session's job thread in this process to end; True if it has."""
        with self._lock:
            job = self._jobs.get(session_id)
        if job is None or job.thread is None:
            return True
        job.thread.join(timeout_s)
        return not job.thread.is_alive()

    # -- acquisitions --------------------------------------------------------------------
    def start_acquisition(
        self,
        *,
        device_id: int,
        phantom_id: int,
        protocol_name: str,
        protocol_version: int | None = None,
        profile_name: str = "srs",
        profile_version: int | None = None,
        conditions: dict[str, Any] | None = None,
        analysis_options: dict[str, Any] | None = None,
        requested_by_id: int | None = None,
    ) -> QASession:
        """Create a queued session and start it; :class:`PhantomBusyError` if the phantom is busy.

        The analysis measures the tracker against the *achieved* pose (forward kinematics of
        the encoder read-back) unless ``analysis_options`` says otherwise, so the phantom's
        own positioning error is not charged to the tracker.

        Raises :class:`~app.storage.repository.NotFoundError` for an unknown device,
        phantom, protocol or profile, :class:`~app.storage.repository.InvalidError` for an
        inactive device or phantom or one without a tracker source.
        """
        with self._lock:
            if self._shutting_down:
                raise repo.ConflictError("the server is shutting down")
            with self.db.transaction() as s:
                device = repo.get(s, Device, device_id)
                phantom = repo.get(s, Phantom, phantom_id)
                if not device.active:
                    raise repo.InvalidError(f"device {device_id} is not active")
                if not phantom.active:
                    raise repo.InvalidError(f"phantom {phantom_id} is not active")
                if not device.tracker_source:
                    raise repo.InvalidError(
                        f"device {device_id} has no tracker source to record from; "
                        "import its recordings instead"
                    )
                self._check_phantom_free(s, phantom_id)
                protocol = repo.resolve_protocol(s, protocol_name, protocol_version)
                profile = repo.resolve_profile(s, profile_name, profile_version)
                sess = repo.create_session(
                    s,
                    device_id=device_id,
                    phantom_id=phantom_id,
                    protocol_name=protocol.name,
                    protocol_version=protocol.version,
                    profile_name=profile.name,
                    profile_version=profile.version,
                    requested_by_id=requested_by_id,
                    conditions=conditions,
                    analysis_options={"reference": "achieved", **(analysis_options or {})},
                    source="acquisition",
                    status="queued",
                )
                repo.audit(
                    s,
                    "session.create",
                    "session",
                    sess.id,
                    user_id=requested_by_id,
                    detail={"device_id": device_id, "phantom_id": phantom_id,
                            "protocol": protocol.name, "protocol_version": protocol.version},
                )  # fmt: skip
            self._launch(sess.id, phantom_id)
        return sess

    def submit_acquisition(self, session_id: int) -> None:
        """Start an already created ``queued`` acquisition session.

        If its phantom is busy the session is marked ``failed`` and
        :class:`PhantomBusyError` raised.
        """
        with self._lock:
            if self._shutting_down:
                raise repo.ConflictError("the server is shutting down")
            with self.db.transaction() as s:
                sess = repo.get(s, QASession, session_id)
                if sess.status != "queued" or sess.source != "acquisition":
                    raise repo.ConflictError(
                        f"session {session_id} is {sess.status} ({sess.source}); "
                        "only a queued acquisition can be started"
                    )
                if sess.phantom_id is None:
                    raise repo.InvalidError(f"session {session_id} has no phantom")
                phantom_id = sess.phantom_id
                try:
                    self._check_phantom_free(s, phantom_id, exclude=session_id)
                except PhantomBusyError as exc:
                    busy = exc
                else:
                    busy = None
                if busy is not None:
                    repo.set_status(s, session_id, "failed", reason=str(busy))
            if busy is not None:
                raise busy
            self._launch(session_id, phantom_id)

    def _check_phantom_free(self, s: Any, phantom_id: int, exclude: int | None = None) -> None:
        for job in self._jobs.values():
            if job.phantom_id == phantom_id and job.session_id != exclude:
                raise PhantomBusyError(phantom_id, job.session_id)
        q = select(QASession.id).where(
            QASession.phantom_id == phantom_id, QASession.status.in_(PHANTOM_BUSY_STATUSES)
        )
        if exclude is not None:
            q = q.where(QASession.id != exclude)
        other = s.scalars(q.limit(1)).first()
        if other is not None:
            raise PhantomBusyError(phantom_id, other)

    def _launch(self, session_id: int, phantom_id: int) -> None:
        job = _Job(session_id=session_id, phantom_id=phantom_id)
        job.thread = threading.Thread(
            target=self._run_job, args=(job,), name=f"trackqa-session-{session_id}", daemon=True
        )
        self._jobs[session_id] = job
        job.thread.start()

    def abort(self, session_id: int, reason: str = "aborted by the operator") -> str:
        """Stop a session's phantom safely and end it ``aborted``; returns the new status.

        A queued or running session of this process stops at once (data kept); a session
        already analysing or finished raises :class:`~app.storage.repository.ConflictError`.
        """
        with self._lock:
            job = self._jobs.get(session_id)
            if job is not None:
                with self.db.session() as s:
                    status = repo.get(s, QASession, session_id).status
                if status == "analyzing":
                    raise repo.ConflictError(
                        f"session {session_id} has finished acquiring and is being analysed"
                    )
                job.abort_reason = reason
                if job.runner is not None:
                    job.runner.stop(reason)
                return "aborted"
        with self.db.transaction() as s:
            sess = repo.get(s, QASession, session_id)
            if sess.status in FINAL_STATUSES:
                raise repo.ConflictError(f"session {session_id} has already {sess.status}"
                                         if sess.status != "interrupted"
                                         else f"session {session_id} was interrupted")  # fmt: skip
            if sess.status == "analyzing":
                raise repo.ConflictError(f"session {session_id} is being analysed")
            # Active in the database but not running here: nothing to stop.
            repo.set_status(s, session_id, "aborted", reason=reason)
        self.hub.publish(session_id, {"type": "status", "status": "aborted", "reason": reason})
        return "aborted"

    def subscribe(self, session_id: int) -> Subscription:
        """Events of a session, starting with its current status (and last progress).

        A subscriber to a finished session gets its final status event at once.
        """
        with self.db.session() as s:
            repo.get(s, QASession, session_id)  # NotFoundError before subscribing

        def snapshot() -> list[dict[str, Any]]:
            with self.db.session() as s:
                sess = repo.get(s, QASession, session_id)
                res = repo.current_result(s, session_id)
                ev = status_event(sess)
            ev["result_id"] = None if res is None else res.id
            ev["session_id"] = session_id
            return [ev]

        return self.hub.subscribe(session_id, snapshot=snapshot)

    def import_session(self, **kwargs: Any) -> ImportOutcome:
        """:func:`import_session` on this worker's database (see there for the arguments)."""
        out = import_session(self.db, **kwargs)
        self.hub.publish(
            out.session_id,
            {"type": "status", "status": out.status, "reason": out.failure_reason,
             "result_id": out.result_id},
        )  # fmt: skip
        return out

    def reanalyze(self, session_id: int, **kwargs: Any) -> int:
        """A new result for a stored session (``repository.analyze_session``); returns its id."""
        with self.db.transaction() as s:
            sess = repo.get(s, QASession, session_id)
            if sess.status in ACTIVE_STATUSES:
                raise repo.ConflictError(f"session {session_id} is still {sess.status}")
            res = repo.analyze_session(s, session_id, **kwargs)
            return res.id

    # -- the job thread ------------------------------------------------------------------
    def _clock(self, simulated: bool) -> Clock:
        if not simulated or self.sim_speed == 1.0:
            return RealClock()
        if math.isinf(self.sim_speed):
            return SimClock()
        return ScaledClock(self.sim_speed)

    def _publish_status(self, sid: int, status: str, reason: str | None = None,
                        result_id: int | None = None) -> None:  # fmt: skip
        self.hub.publish(
            sid, {"type": "status", "status": status, "reason": reason, "result_id": result_id}
        )

    def _run_job(self, job: _Job) -> None:
        sid = job.session_id
        try:
            self._acquire_and_analyze(job)
        except Exception as exc:  # the thread must always leave a final status behind
            log.exception("session %s crashed", sid)
            reason = f"internal error: {type(exc).__name__}: {exc}"
            with contextlib.suppress(Exception), self.db.transaction() as s:
                if repo.get(s, QASession, sid).status in ACTIVE_STATUSES:
                    repo.set_status(s, sid, "failed", reason=reason)
            self._publish_status(sid, "failed", reason)
        finally:
            with self._lock:
                self._jobs.pop(sid, None)

    def _acquire_and_analyze(self, job: _Job) -> None:
        from app.hardware.phantom import PhantomError, is_simulated, open_phantom
        from app.hardware.runner import PoseRecord, ProgressEvent, TrajectoryRunner
        from app.hardware.trackers import TrackerError, is_simulated_tracker, open_tracker

        sid = job.session_id
        with self.db.transaction() as s:
            sess = repo.get(s, QASession, sid)
            device, phantom_row = sess.device, sess.phantom
            assert phantom_row is not None
            protocol = repo.resolve_protocol(s, str(sess.protocol_name), sess.protocol_version)
            port_url, geometry = phantom_row.port_url, phantom_row.geometry
            tracker_spec = str(device.tracker_source)
            device_id = device.id
            if job.abort_reason is not None:  # stopped before it started
                status = "interrupted" if self._shutting_down else "aborted"
                repo.set_status(s, sid, status, reason=job.abort_reason)
            else:
                repo.set_status(s, sid, "running")
                status = "running"
        self._publish_status(sid, status, job.abort_reason)
        if status != "running":
            return

        simulated = is_simulated(port_url) and is_simulated_tracker(tracker_spec)
        clock = self._clock(simulated)
        # Virtual seconds per wall second: the ETA a person waits is eta_s / speed.
        speed = math.inf if isinstance(clock, SimClock) else getattr(clock, "speed", 1.0)
        seed = self.tracker_seed if self.tracker_seed is not None else sid
        saved = {"n_frames": 0}
        last = {"key": None, "t": 0.0}

        def on_pose(rec: PoseRecord) -> None:
            with self.db.transaction() as s:
                repo.save_pose_block(
                    s,
                    sid,
                    rec.frames,
                    pose_id=rec.pose_id,
                    phase=rec.phase,
                    intended=rec.intended,
                    achieved=rec.achieved,
                    t_start_s=rec.t_start_s,
                    t_end_s=rec.t_end_s,
                )
            saved["n_frames"] += len(rec.frames)

        def on_progress(ev: ProgressEvent) -> None:
            event = {
                "type": "progress",
                "phase": ev.phase,
                "state": ev.state,
                "k": ev.k,
                "n": ev.n,
                "pose_id": ev.pose_id,
                "eta_s": round(float(ev.eta_s), 1),
                "eta_wall_s": round(float(ev.eta_s) / speed, 1),
                "elapsed_s": round(float(ev.elapsed_s), 1),
            }
            self.hub.publish(sid, event)
            key = (ev.k, ev.state)
            now = time.monotonic()
            if key != last["key"] or now - last["t"] >= self.progress_interval_s * 4:
                last["key"], last["t"] = key, now
                with self.db.transaction() as s:
                    row = repo.get(s, QASession, sid)
                    row.progress = {k: v for k, v in event.items() if k != "type"}

        phantom = tracker = None
        try:
            try:
                phantom = open_phantom(
                    port_url, _geometry(geometry), clock=clock, allowed_hosts=self.phantom_hosts
                )
                tracker = open_tracker(
                    tracker_spec, phantom=phantom, clock=clock, seed=seed,
                    push_hub=self.push_hub, device_id=device_id,
                )  # fmt: skip
            except (PhantomError, TrackerError, ValueError, OSError) as exc:
                self._finish(sid, "failed", f"cannot open the hardware: {exc}")
                return
            runner = TrajectoryRunner(
                phantom, tracker, protocol, clock=clock, on_progress=on_progress, on_pose=on_pose
            )
            with self._lock:
                job.runner = runner
                pending_abort = job.abort_reason
            if pending_abort is not None:
                runner.stop(pending_abort)
            truth = getattr(tracker, "extrinsics", None)
            if truth is not None:
                with self.db.transaction() as s:
                    repo.audit(s, "session.simulated", "session", sid,
                               detail={"tracker": tracker_spec, "seed": seed,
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
                push_detail = getattr(tracker, "audit_detail", None)
                if push_detail is not None:  # offset and set-aside count of a push: stream
                    with contextlib.suppress(Exception), self.db.transaction() as s:
                        repo.audit(s, "session.push", "session", sid, detail=push_detail())
            if phantom is not None:
                with contextlib.suppress(Exception):
                    phantom.close()

        # Frames after the last completed pose (an abort mid-dwell, a fault) are kept too.
        tail = _slice_frames(result.frames, saved["n_frames"])
        if len(tail):
            with self.db.transaction() as s:
                repo.save_pose_block(s, sid, tail)

        if result.status != "completed":
            status = result.status
            reason = result.reason
            if self._shutting_down and status == "aborted":
                status = "interrupted"
            self._finish(sid, status, reason or None)
            return

        with self.db.transaction() as s:
            repo.set_status(s, sid, "analyzing")
        self._publish_status(sid, "analyzing")
        result_id = _analyze(self.db, sid)
        with self.db.session() as s:
            sess = repo.get(s, QASession, sid)
            self._publish_status(sid, sess.status, sess.failure_reason, result_id)

    def _finish(self, sid: int, status: str, reason: str | None) -> None:
        with self.db.transaction() as s:
            repo.set_status(s, sid, status, reason=reason)
            repo.audit(s, f"session.{status}", "session", sid, detail={"reason": reason})
        self._publish_status(sid, status, reason)


def _slice_frames(frames: FrameSet, start: int) -> FrameSet:
    return repo._take(frames, slice(start, len(frames)))
