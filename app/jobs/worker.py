"""The background session worker: runs acquisitions, keeps their leases, relays events.

State lives in the database; the worker only holds what a running acquisition needs in
memory (its :class:`~app.jobs.acquisition.AcquisitionJob`, so that an abort can stop the
phantom). Each acquisition runs in its own thread, so a 30-minute protocol never blocks
the API. One more thread, the ticker, does everything periodic with one short database
session at a time:

* every ``heartbeat_s``: renew this worker's leases and read back abort requests (an abort
  sent to any process stops the phantom within one heartbeat); a job whose lease was lost
  is stopped, since another process may now own its phantom;
* every ``poll_s`` while streams are open: relay other processes' events
  (:class:`~app.jobs.events.EventRelay`);
* every lease time: mark sessions whose lease expired ``interrupted``; prune old events.

Usage from the API::

    worker = SessionWorker(db, sim_speed=settings.sim_speed)
    worker.start()                       # marks sessions of dead processes interrupted
    sess = worker.start_acquisition(device_id=1, phantom_id=1, protocol_name="daily-quick",
                                    profile_name="srs", requested_by_id=user.id)
    with worker.subscribe(sess.id) as events:          # dict events until a final status
        for ev in events: ...
    worker.abort(sess.id)
    outcome = worker.import_session(device_id=1, poses=..., frames=..., idempotency_key=k)
    worker.shutdown()
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Collection
from typing import Any

from app.hardware.trackers.push import PushHub
from app.jobs.acquisition import AcquisitionJob, JobOptions
from app.jobs.events import FINAL_STATUSES, EventHub, EventRelay, Subscription, status_event
from app.jobs.service import (
    PHANTOM_BUSY_STATUSES,
    ImportOutcome,
    PhantomBusyError,
    SessionService,
    import_session,
    new_owner,
)
from app.storage import leases
from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.models import QASession

__all__ = [
    "FINAL_STATUSES",
    "PHANTOM_BUSY_STATUSES",
    "EventHub",
    "ImportOutcome",
    "PhantomBusyError",
    "SessionWorker",
    "Subscription",
    "import_session",
    "status_event",
]

log = logging.getLogger(__name__)


class SessionWorker:
    """Runs acquisitions in threads; see the module docstring.

    ``sim_speed`` accelerates simulated hardware (a ``sim://`` phantom with a ``sim:``
    tracker): virtual time runs that many times faster; ``math.inf`` jumps through every
    wait. Real hardware always runs in real time. ``tracker_seed`` fixes the simulated
    tracker's randomness (default: the session id, so a demo session is reproducible).
    ``lease_ttl_s`` / ``heartbeat_s`` / ``poll_s``: see the module docstring.
    """

    def __init__(
        self,
        db: Database,
        *,
        sim_speed: float = 1.0,
        tracker_seed: int | None = None,
        progress_interval_s: float = 0.5,
        lease_ttl_s: float = leases.DEFAULT_TTL_S,
        heartbeat_s: float = 0.25,
        poll_s: float = 0.2,
        phantom_hosts: Collection[str] = (),
        tracker_hosts: Collection[str] = (),
        ndi_rom_dir: str = ".",
    ) -> None:
        if not sim_speed > 0:
            raise ValueError("sim_speed must be positive")
        if not 0 < heartbeat_s < lease_ttl_s:
            raise ValueError("heartbeat_s must be positive and shorter than lease_ttl_s")
        self.db = db
        self.heartbeat_s = heartbeat_s
        self.poll_s = poll_s
        self.hub = EventHub()
        self.owner = new_owner()
        self.service = SessionService(db, self.hub, owner=self.owner, lease_ttl_s=lease_ttl_s)
        self.relay = EventRelay(db, self.hub, self.owner)
        #: Frames posted over HTTP, per device; ``push:`` sessions record from it.
        self.push_hub = PushHub()
        #: What every job gets; network phantoms only on ``phantom_hosts`` (none by default,
        #: ``TRACKQA_PHANTOM_HOSTS``).
        self.job_options = JobOptions(
            sim_speed=float(sim_speed),
            tracker_seed=tracker_seed,
            progress_interval_s=progress_interval_s,
            phantom_hosts=tuple(phantom_hosts),
            push_hub=self.push_hub,
            tracker_hosts=tuple(tracker_hosts),
            ndi_rom_dir=ndi_rom_dir,
        )
        self._lock = threading.Lock()
        self._jobs: dict[int, AcquisitionJob] = {}
        self._shutting_down = False
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None

    # -- life cycle ----------------------------------------------------------------------
    def start(self) -> list[int]:
        """Recover sessions dead processes left behind (returns their ids), then start the
        ticker. Sessions other live processes run are left alone."""
        ids = self.recover_interrupted()
        self.relay.start()
        self._ticker = threading.Thread(target=self._tick_loop, name="trackqa-ticker", daemon=True)
        self._ticker.start()
        return ids

    def recover_interrupted(self) -> list[int]:
        """Mark ``interrupted`` the active sessions with an expired lease or none; the raw
        data stored so far stays."""
        return self.service.recover(unleased=True)

    def shutdown(self, timeout_s: float = 30.0) -> None:
        """Stop every running acquisition (they end ``interrupted``) and wait for them."""
        with self._lock:
            self._shutting_down = True
            jobs = list(self._jobs.values())
        for job in jobs:
            job.stop("the server shut down")
        deadline = time.monotonic() + timeout_s
        for job in jobs:
            if job.thread is not None:
                job.thread.join(max(0.0, deadline - time.monotonic()))
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join(5.0)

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

    # -- the ticker ----------------------------------------------------------------------
    def _tick_loop(self) -> None:
        next_beat = next_reap = next_prune = 0.0
        ttl = self.service.lease_ttl_s
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                if now >= next_beat:
                    next_beat = now + self.heartbeat_s
                    self.heartbeat()
                if self.hub.has_subscribers():
                    self.relay.poll()
                if now >= next_reap:
                    next_reap = now + ttl
                    self.service.recover(unleased=False)
                if now >= next_prune:
                    next_prune = now + 60.0
                    with self.db.transaction() as s:
                        leases.prune_events(s)
            except Exception:  # a database hiccup must not end the ticker
                log.exception("worker tick failed")
            self._stop.wait(min(self.poll_s, self.heartbeat_s))

    def heartbeat(self) -> None:
        """Renew this worker's leases; act on abort requests and on lost leases."""
        with self._lock:
            jobs = dict(self._jobs)
        if not jobs:
            return
        with self.db.transaction() as s:
            held = {h.session_id: h for h in leases.renew(s, self.owner, self.service.lease_ttl_s)}
        for sid, job in jobs.items():
            h = held.get(sid)
            if h is None:
                with self._lock:
                    still_ours = sid in self._jobs
                if still_ours and job.thread is not None and job.thread.is_alive():
                    log.error("session %s lost its lease: stopping its phantom", sid)
                    job.stop("the server lost the phantom's lease")
            elif h.abort_reason is not None:
                job.stop(h.abort_reason)

    # -- acquisitions --------------------------------------------------------------------
    def start_acquisition(self, **kwargs: Any) -> QASession:
        """Create a queued session that holds its phantom's lease, and start it.

        Takes the arguments of :meth:`SessionService.create_acquisition`. The analysis
        measures the tracker against the *achieved* pose unless ``analysis_options`` says
        otherwise. Raises :class:`PhantomBusyError` if the phantom is busy (in any
        process), :class:`~app.storage.repository.NotFoundError` for an unknown device,
        phantom, protocol or profile, :class:`~app.storage.repository.InvalidError` for an
        inactive device or phantom or one without a tracker source.
        """
        with self._lock:
            if self._shutting_down:
                raise repo.ConflictError("the server is shutting down")
        sess = self.service.create_acquisition(**kwargs)
        self._launch(sess.id, int(kwargs["phantom_id"]))
        return sess

    def submit_acquisition(self, session_id: int) -> None:
        """Start an already created ``queued`` acquisition session.

        If its phantom is busy the session is marked ``failed`` and
        :class:`PhantomBusyError` raised.
        """
        with self._lock:
            if self._shutting_down:
                raise repo.ConflictError("the server is shutting down")
        phantom_id = self.service.claim_queued(session_id)
        self._launch(session_id, phantom_id)

    def _launch(self, session_id: int, phantom_id: int) -> None:
        job = AcquisitionJob(
            self.service,
            session_id,
            phantom_id,
            self.job_options,
            shutting_down=lambda: self._shutting_down,
        )
        with self._lock:
            self._jobs[session_id] = job
            if self._shutting_down:
                job.stop("the server shut down")
        job.start(on_exit=self._job_ended)

    def _job_ended(self, job: AcquisitionJob) -> None:
        with self._lock:
            self._jobs.pop(job.session_id, None)

    def abort(self, session_id: int, reason: str = "aborted by the operator") -> str:
        """Stop a session's phantom safely and end it ``aborted``; returns ``"aborted"``.

        The abort is recorded in the database, so the process that runs the session stops
        it within one heartbeat; in this process it stops at once. A session already
        analysing or finished raises :class:`~app.storage.repository.ConflictError`.
        """
        self.service.abort(session_id, reason)
        with self._lock:
            job = self._jobs.get(session_id)
        if job is not None:
            job.stop(reason)
        return "aborted"

    def wait_final(self, session_id: int, timeout_s: float = 10.0) -> str:
        """Wait until the session, in whichever process runs it, stops acquiring."""
        if not self.wait(session_id, timeout_s):
            return self.service.wait_final(session_id, 0)
        return self.service.wait_final(session_id, timeout_s)

    def subscribe(
        self, session_id: int, loop: asyncio.AbstractEventLoop | None = None
    ) -> Subscription:
        """Events of a session, starting with its current status (and last progress).

        A subscriber to a finished session gets its final status event at once.
        """
        return self.service.subscribe(session_id, loop=loop)

    def import_session(self, **kwargs: Any) -> ImportOutcome:
        """:meth:`SessionService.import_session` (see there for the arguments)."""
        return self.service.import_session(**kwargs)

    def reanalyze(self, session_id: int, **kwargs: Any) -> int:
        """A new result for a stored session (:func:`app.jobs.analysis.analyze_session`);
        returns its id."""
        return self.service.reanalyze(session_id, **kwargs)
