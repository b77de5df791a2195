"""Sessions and their analysis: the operations the API, the in-server runner and the room
agent's endpoints share.

Every rule that must hold across processes is enforced in the database, in the
transaction that changes the session: a session takes its phantom's lease as it is
created (:mod:`app.storage.leases`), a status change records its event for the other
processes' streams, a final status gives the lease back. Nothing here holds a database
connection while it computes or waits: the analysis reads the raw data in one short
session, runs with no connection, and stores its result in another.

Usage::

    svc = SessionService(db, hub, owner="host:1234:ab12cd")
    sid = svc.create_acquisition(device_id=1, phantom_id=1, protocol_name="daily-quick")
    svc.abort(sid, "aborted by the operator")       # recorded; the lease owner stops it
    svc.wait_final(sid, timeout_s=10)
    out = svc.import_session(device_id=1, poses=..., frames=..., idempotency_key=k)
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import time
import uuid
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.data import FrameSet, PoseTable
from app.jobs.analysis import ANALYSIS_OPTIONS, analyze_session, run_analysis
from app.jobs.events import FINAL_STATUSES, EventHub, Subscription, status_event
from app.storage import leases
from app.storage import repository as repo
from app.storage.engine import Database, affected_rows
from app.storage.models import Device, Phantom, QASession
from app.storage.vocab import ACTIVE_STATUSES, Attachment, SessionSource, SessionStatus

log = logging.getLogger(__name__)

#: Statuses during which the phantom is in use.
PHANTOM_BUSY_STATUSES = (SessionStatus.QUEUED, SessionStatus.RUNNING)


def new_owner(kind: str = "server") -> str:
    """A lease owner id unique to this process and object: ``host:pid:kind:random``."""
    return f"{socket.gethostname()}:{os.getpid()}:{kind}:{uuid.uuid4().hex[:8]}"


class PhantomBusyError(repo.ConflictError):
    """The phantom is running another session (the API answers 409)."""

    def __init__(self, phantom_id: int, session_id: int | None) -> None:
        super().__init__(f"phantom {phantom_id} is busy with session {session_id}")
        self.phantom_id = phantom_id
        self.session_id = session_id


@dataclass(frozen=True)
class ImportOutcome:
    """What :func:`import_session` did: the session, and whether this call created it."""

    session_id: int
    created: bool
    status: str
    failure_reason: str | None
    result_id: int | None


class SessionService:
    """Session operations on one database for one lease owner (see the module docstring).

    ``hub`` receives this process's events; ``lease_ttl_s`` is how long a lease lasts
    without a heartbeat (the worker renews them; with no worker, pass a long one).
    """

    def __init__(
        self,
        db: Database,
        hub: EventHub | None = None,
        *,
        owner: str | None = None,
        lease_ttl_s: float = leases.DEFAULT_TTL_S,
    ) -> None:
        self.db = db
        self.hub = hub if hub is not None else EventHub()
        self.owner = owner or new_owner()
        self.lease_ttl_s = lease_ttl_s

    # -- status changes and their events ---------------------------------------------------
    def set_status(
        self,
        s: Session,
        session_id: int,
        status: str,
        *,
        reason: str | None = None,
        result_id: int | None = None,
    ) -> dict[str, Any]:
        """Change the status in ``s`` and queue its event for the other processes; a final
        status also releases this owner's lease. Call :meth:`publish` after the commit."""
        repo.set_status(s, session_id, status, reason=reason)
        event = status_event(status, reason, result_id)
        leases.record_event(s, session_id, event, self.owner)
        if status in FINAL_STATUSES:
            leases.release(s, session_id, self.owner)
        return event

    def publish(self, session_id: int, event: dict[str, Any]) -> None:
        """Deliver an event to this process's subscribers (the others poll the table)."""
        self.hub.publish(session_id, event)

    def finish(self, session_id: int, status: str, reason: str | None) -> bool:
        """End an active session with a final status, audited, and tell every stream.

        A session another process has already ended (a job that lost its lease was
        reaped as ``interrupted``) keeps its first final status: returns False then.
        """
        with self.db.transaction() as s:
            # The conditional UPDATE takes the row (PostgreSQL) or the write lock (SQLite)
            # first, so a concurrent reaper and this job cannot both end the session.
            claimed = affected_rows(
                s.execute(
                    update(QASession)
                    .where(QASession.id == session_id, QASession.status.in_(ACTIVE_STATUSES))
                    .values(status=QASession.status)
                )
            )
            if claimed != 1:
                log.warning("session %s already ended: not marking it %s", session_id, status)
                return False
            event = self.set_status(s, session_id, status, reason=reason)
            repo.audit(s, f"session.{status}", "session", session_id, detail={"reason": reason})
        self.publish(session_id, event)
        return True

    # -- acquisitions ------------------------------------------------------------------------
    def create_acquisition(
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
        for_agent: bool = False,
    ) -> QASession:
        """A queued session that holds its phantom's lease; :class:`PhantomBusyError` if
        another live lease holds the phantom (then nothing is written).

        ``for_agent``: the phantom is agent-attached and its room agent will claim the
        session (:mod:`app.jobs.agent`); without it, such a phantom is refused, so that
        the server never drives a port a room agent owns.
        """
        with self.db.transaction() as s:
            device = repo.get(s, Device, device_id)
            phantom = repo.get(s, Phantom, phantom_id)
            if (phantom.attachment == Attachment.AGENT) != for_agent:
                raise repo.ConflictError(
                    f"phantom {phantom_id} is run by its room agent"
                    if phantom.attachment == Attachment.AGENT
                    else f"phantom {phantom_id} is run by the server, not a room agent"
                )
            if not device.active:
                raise repo.InvalidError(f"device {device_id} is not active")
            if not phantom.active:
                raise repo.InvalidError(f"phantom {phantom_id} is not active")
            if not device.tracker_source:
                raise repo.InvalidError(
                    f"device {device_id} has no tracker source to record from; "
                    "import its recordings instead"
                )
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
                source=SessionSource.ACQUISITION,
                status=SessionStatus.QUEUED,
            )
            self._take_phantom(s, sess.id, phantom_id)
            repo.audit(
                s,
                "session.create",
                "session",
                sess.id,
                user_id=requested_by_id,
                detail={"device_id": device_id, "phantom_id": phantom_id,
                        "protocol": protocol.name, "protocol_version": protocol.version},
            )  # fmt: skip
        return sess

    def claim_queued(self, session_id: int) -> int:
        """Take the lease for an already created ``queued`` acquisition; returns its phantom.

        If the phantom is busy the session is marked ``failed`` and
        :class:`PhantomBusyError` raised.
        """
        busy: PhantomBusyError | None = None
        with self.db.transaction() as s:
            sess = repo.get(s, QASession, session_id)
            if sess.status != SessionStatus.QUEUED or sess.source != SessionSource.ACQUISITION:
                raise repo.ConflictError(
                    f"session {session_id} is {sess.status} ({sess.source}); "
                    "only a queued acquisition can be started"
                )
            if sess.phantom_id is None:
                raise repo.InvalidError(f"session {session_id} has no phantom")
            if sess.phantom is not None and sess.phantom.attachment == Attachment.AGENT:
                raise repo.ConflictError(f"session {session_id} waits for its phantom's room agent")
            phantom_id = sess.phantom_id
            try:
                with s.begin_nested():
                    self._take_phantom(s, session_id, phantom_id)
            except PhantomBusyError as exc:
                busy = exc
                event = self.set_status(s, session_id, SessionStatus.FAILED, reason=str(exc))
        if busy is not None:
            self.publish(session_id, event)
            raise busy
        return phantom_id

    def _take_phantom(self, s: Session, session_id: int, phantom_id: int) -> None:
        if not leases.acquire(
            s, session_id=session_id, phantom_id=phantom_id, owner=self.owner,
            ttl_s=self.lease_ttl_s,
        ):  # fmt: skip
            held = leases.holder(s, phantom_id)
            raise PhantomBusyError(phantom_id, held.session_id if held is not None else None)
        # Sessions on this phantom that no lease covers any more belong to a dead process
        # (this call may just have taken its expired lease over).
        for other in leases.unleased_active_sessions(s, phantom_id):
            if other != session_id:
                leases.interrupt(s, other, "the server stopped")

    def abort(self, session_id: int, reason: str = "aborted by the operator") -> bool:
        """Record an abort; True if a live lease owner will stop the phantom.

        A session whose lease is gone (nobody runs it) is ended ``aborted`` at once.
        A session being analysed, or already finished, raises
        :class:`~app.storage.repository.ConflictError`.
        """
        with self.db.transaction() as s:
            sess = repo.get(s, QASession, session_id)
            if sess.status in FINAL_STATUSES:
                raise repo.ConflictError(
                    f"session {session_id} was interrupted"
                    if sess.status == SessionStatus.INTERRUPTED
                    else f"session {session_id} has already {sess.status}"
                )
            if sess.status == SessionStatus.ANALYZING:
                raise repo.ConflictError(
                    f"session {session_id} has finished acquiring and is being analysed"
                )
            lease = leases.lease_of(s, session_id)
            waiting = lease is not None and lease.owner.startswith("agent-queue:")
            # A session still waiting for its room agent has nobody to stop: end it now.
            if not waiting and leases.request_abort(s, session_id, reason):
                return True
            event = self.set_status(s, session_id, SessionStatus.ABORTED, reason=reason)
            leases.release_any(s, session_id)
        self.publish(session_id, event)
        return False

    def wait_final(self, session_id: int, timeout_s: float = 10.0, poll_s: float = 0.05) -> str:
        """Wait (no connection held between looks) until the session leaves the
        acquiring statuses; returns the status it has then."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self.db.session() as s:
                status = repo.get(s, QASession, session_id).status
            if status not in PHANTOM_BUSY_STATUSES or time.monotonic() >= deadline:
                return status
            time.sleep(poll_s)

    # -- following a session -----------------------------------------------------------------
    def snapshot(self, session_id: int) -> dict[str, Any]:
        """The session's status as an event, with its current result and verdict."""
        with self.db.session() as s:
            sess = repo.get(s, QASession, session_id)
            res = repo.current_result(s, session_id)
            ev = status_event(sess.status, sess.failure_reason, None if res is None else res.id)
            ev["verdict"] = None if res is None else res.verdict_status
        ev["session_id"] = session_id
        return ev

    def subscribe(
        self, session_id: int, loop: asyncio.AbstractEventLoop | None = None
    ) -> Subscription:
        """Events of a session, starting with its current status (and last progress).

        A subscriber to a finished session gets its final status event at once. Pass the
        running ``loop`` to await events from a coroutine.
        """
        with self.db.session() as s:
            repo.get(s, QASession, session_id)  # NotFoundError before subscribing
        return self.hub.subscribe(
            session_id, snapshot=lambda: [self.snapshot(session_id)], loop=loop
        )

    # -- imports and analysis ----------------------------------------------------------------
    def import_session(
        self,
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
            with self.db.session() as s:
                repo.get(s, Device, device_id)
                prior = repo.find_session_by_idempotency_key(s, device_id, idempotency_key)
                if prior is not None:
                    return _outcome(s, prior, created=False)
        proto = poses.extra.get("protocol") if isinstance(poses.extra, dict) else None
        proto = proto if isinstance(proto, dict) else {}
        try:
            with self.db.transaction() as s:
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
                    source=SessionSource.IMPORT,
                    status=SessionStatus.ANALYZING,
                    idempotency_key=idempotency_key,
                )
                sess.started_at = sess.created_at
                # A restarting process leaves an import that is being analysed alone.
                leases.acquire(
                    s, session_id=sess.id, phantom_id=None, owner=self.owner,
                    ttl_s=max(self.lease_ttl_s, leases.IMPORT_TTL_S),
                )  # fmt: skip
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
            with self.db.session() as s:
                prior = repo.find_session_by_idempotency_key(s, device_id, idempotency_key)
                if prior is None:
                    raise
                return _outcome(s, prior, created=False)
        # The frames are in memory already, and stored losslessly: no need to decode them.
        self.analyze(sid, user_id=requested_by_id, frames=frames)
        with self.db.session() as s:
            return _outcome(s, repo.get(s, QASession, sid), created=True)

    def analyze(
        self,
        session_id: int,
        user_id: int | None = None,
        frames: FrameSet | None = None,
    ) -> int | None:
        """Analyse a stored session → ``completed`` with a result, or ``failed`` with the
        reason; returns the result id. The computation holds no database connection.
        ``frames`` are the session's frames exactly as just stored, to save decoding them
        again (the poses are always read back, as stored)."""
        result_id: int | None = None
        status: str
        reason: str | None
        try:
            document, method, protocol_snapshot = self._compute(session_id, frames)
        except repo.RepositoryError as exc:
            status, reason = SessionStatus.FAILED, str(exc)
        except Exception as exc:  # never leave a session "analyzing" behind
            log.exception("analysis of session %s crashed", session_id)
            status, reason = SessionStatus.FAILED, f"analysis crashed: {type(exc).__name__}: {exc}"
        else:
            status, reason = SessionStatus.COMPLETED, None
        with self.db.transaction() as s:
            if status == SessionStatus.COMPLETED:
                res = repo.save_result(
                    s, session_id, document, method=method,
                    protocol_snapshot=protocol_snapshot, created_by_id=user_id,
                )  # fmt: skip
                result_id = res.id
                repo.audit(s, "session.completed", "session", session_id, user_id=user_id,
                           detail={"result_id": res.id, "verdict": res.verdict_status})  # fmt: skip
            else:
                repo.audit(s, "session.failed", "session", session_id, detail={"reason": reason})
            event = self.set_status(s, session_id, status, reason=reason, result_id=result_id)
        self.publish(session_id, event)
        return result_id

    def _compute(
        self, session_id: int, frames: FrameSet | None = None
    ) -> tuple[dict[str, Any], str, dict[str, Any] | None]:
        with self.db.session() as s:
            sess = repo.get(s, QASession, session_id)
            if frames is None:
                poses, frames = repo.load_raw(s, session_id)
            else:
                poses = repo.load_poses(s, session_id)
            if len(poses) == 0:
                raise repo.ConflictError(f"session {session_id} has no poses to analyse")
            profile = repo.resolve_profile(s, sess.profile_name, sess.profile_version)
            options = {
                k: v for k, v in (sess.analysis_options or {}).items() if k in ANALYSIS_OPTIONS
            }
            protocol_snapshot = None
            if sess.protocol_name is not None:
                try:
                    protocol_snapshot = repo.resolve_protocol(
                        s, sess.protocol_name, sess.protocol_version
                    ).to_dict()
                except repo.NotFoundError:
                    protocol_snapshot = None
        try:
            document = run_analysis(poses, frames, profile, options)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            raise repo.InvalidError(f"session {session_id}: analysis failed: {exc}") from None
        return document, options.get("method", "joint"), protocol_snapshot

    def reanalyze(self, session_id: int, **kwargs: Any) -> int:
        """A new result for a stored session (:func:`app.jobs.analysis.analyze_session`);
        returns its id."""
        with self.db.transaction() as s:
            sess = repo.get(s, QASession, session_id)
            if sess.status in ACTIVE_STATUSES:
                raise repo.ConflictError(f"session {session_id} is still {sess.status}")
            res = analyze_session(s, session_id, **kwargs)
            return res.id

    # -- recovery ----------------------------------------------------------------------------
    def recover(self, *, unleased: bool = True) -> list[int]:
        """Mark ``interrupted`` the active sessions whose process is gone: those with an
        expired lease and (``unleased``, at start-up) those with none. Live leases of
        other processes are left alone. Returns the ids marked."""
        marked: list[int] = []
        with self.db.transaction() as s:
            marked += leases.reap_expired(s)
            if unleased:
                for sid in leases.unleased_active_sessions(s):
                    if leases.interrupt(s, sid, "the server stopped"):
                        marked.append(sid)
            events = {}
            for sid in marked:
                events[sid] = status_event(SessionStatus.INTERRUPTED)
                leases.record_event(s, sid, events[sid], self.owner)
        for sid, ev in events.items():
            self.publish(sid, ev)
        return marked


def _outcome(s: Session, sess: QASession, created: bool) -> ImportOutcome:
    res = repo.current_result(s, sess.id)
    return ImportOutcome(
        session_id=sess.id,
        created=created,
        status=sess.status,
        failure_reason=sess.failure_reason,
        result_id=None if res is None else res.id,
    )


def import_session(db: Database, **kwargs: Any) -> ImportOutcome:
    """:meth:`SessionService.import_session` without a worker (its lease is not renewed,
    so it lasts as long as a long analysis)."""
    service = SessionService(db, owner=new_owner("import"), lease_ttl_s=leases.IMPORT_TTL_S)
    return service.import_session(**kwargs)
