"""The server's side of the room agent: queued sessions of agent-attached phantoms, their
claim, heartbeats, block uploads and completion.

A phantom is ``server``-attached (this server's worker drives its port) or
``agent``-attached (a room agent beside it drives it, over the REST API). A session on an
agent-attached phantom is created ``queued`` holding the phantom's lease under a *queue
owner* (``agent-queue:<phantom id>``) with a claim timeout; the server's worker never runs
it. The agent claims it by taking that lease over, atomically
(:func:`app.storage.leases.hand_over`), runs it locally, and:

* renews the lease with every heartbeat; the answer carries an abort request, if any;
* uploads each block (a completed pose's frames and six-vectors, or the frames after the
  last pose) under its sequence number: a repeat of a stored block is acknowledged, not
  stored twice, and a different block under a taken number is refused (409);
* reports completion with the number of blocks it sent; the server checks it has them
  all, then analyses the session (in a thread of its own, holding no connection while it
  computes).

A lease that expires (the agent died, or lost the network for longer than the lease) is
reaped like any other: the session ends ``interrupted`` and its blocks stay.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import threading
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from app.core.data import FrameSet
from app.jobs.events import FINAL_STATUSES
from app.jobs.service import SessionService, new_owner
from app.storage import leases
from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.models import Phantom, PoseBlock, QASession, SessionLease, utcnow
from app.storage.rawcodec import (
    _HEADER,
    KNOWN_FLAGS,
    MAGIC,
    RawCodecError,
    body_bytes,
    decode_frames,
    encode_frames,
    pose_block_fields,
    same_frames,
)
from app.storage.vocab import Attachment, SessionSource, SessionStatus

log = logging.getLogger(__name__)

#: Most frames one block may hold (a 60 s dwell at 400 Hz is 24 000).
MAX_BLOCK_FRAMES = 200_000
#: Most blocks one session may hold (the longest built-in protocol has about 100 poses).
MAX_BLOCKS = 5_000
#: Statuses in which an agent may still upload blocks it recorded before the run ended
#: (its journal flushing after a restart): raw data once recorded is never dropped.
LATE_UPLOAD_STATUSES = (SessionStatus.INTERRUPTED, SessionStatus.ABORTED, SessionStatus.FAILED)
#: The phantom's ``agent_seen_at`` is written at most this often.
SEEN_INTERVAL = dt.timedelta(seconds=2)


def queue_owner(phantom_id: int) -> str:
    """The lease owner of a session waiting for its phantom's room agent."""
    return f"agent-queue:{phantom_id}"


def agent_owner(phantom_id: int, agent_id: str) -> str:
    return f"agent:{phantom_id}:{agent_id}"


class AgentError(repo.RepositoryError):
    """A refused agent request: ``status`` and ``code`` for the API's answer."""

    def __init__(self, http_status: int, code: str, detail: str, **extra: Any) -> None:
        super().__init__(detail)
        self.status = http_status
        self.code = code
        self.detail = detail
        self.extra = extra


@dataclass(frozen=True)
class Block:
    """One uploaded block, already checked for shape (the API's schema)."""

    seq: int
    frames_blob: bytes
    n_frames: int
    pose_id: str | None = None
    phase: str | None = None
    intended: Sequence[float] | None = None
    achieved: Sequence[float] | None = None
    t_start_s: float | None = None
    t_end_s: float | None = None
    dwell_end: str | None = None
    t_move_s: float | None = None
    t_settled_s: float | None = None


def decode_block_frames(blob: bytes, n_frames: int) -> FrameSet:
    """Decode an uploaded frame blob with bounded memory, and check its values.

    The header's frame count is checked against ``n_frames`` and the limit before any
    decompression, and decompression stops at the size that count implies, so a small
    hostile blob cannot expand into gigabytes. Raw values are kept exactly; a *valid*
    frame must have finite numbers, an invalid one (the marker was not seen) may not.
    """
    if len(blob) < _HEADER.size:
        raise AgentError(422, "invalid_frames", f"frame blob too short ({len(blob)} bytes)")
    magic, flags, n = _HEADER.unpack_from(blob)
    if magic != MAGIC or flags & ~KNOWN_FLAGS:
        raise AgentError(422, "invalid_frames", "not a trackqa frame blob")
    if n != n_frames:
        raise AgentError(
            422, "invalid_frames", f"the blob holds {n} frames but n_frames says {n_frames}"
        )
    if n > MAX_BLOCK_FRAMES:
        raise AgentError(413, "too_large", f"{n} frames in one block; at most {MAX_BLOCK_FRAMES}")
    if flags & 1:
        expected = body_bytes(flags, n)
        d = zlib.decompressobj()
        try:
            body = d.decompress(blob[_HEADER.size :], expected + 1)
        except zlib.error as exc:
            raise AgentError(422, "invalid_frames", f"corrupt frame blob: {exc}") from None
        if len(body) != expected or d.unconsumed_tail or not d.eof:
            raise AgentError(422, "invalid_frames", "frame blob size does not match its count")
        blob = _HEADER.pack(MAGIC, flags & ~1, n) + body
    try:
        frames = decode_frames(blob)
    except RawCodecError as exc:
        raise AgentError(422, "invalid_frames", str(exc)) from None
    if not np.all(np.isfinite(frames.t_s)):
        raise AgentError(422, "invalid_frames", "every frame needs a finite t_s")
    v = frames.valid
    if not (
        np.all(np.isfinite(frames.position_mm[v])) and np.all(np.isfinite(frames.quat_wxyz[v]))
    ):
        raise AgentError(422, "invalid_frames", "a valid frame has a non-finite value")
    if frames.frame_status is not None and np.any(frames.frame_status[v] != 0):
        raise AgentError(422, "invalid_frames", "a valid frame has a frame status other than ok")
    return frames


class AgentSessions:
    """The room agent protocol on one database (see the module docstring).

    ``lease_ttl_s``: how long an agent's lease lasts without a heartbeat (also how long a
    network break may last before its session is interrupted); ``claim_timeout_s``: how
    long a queued session waits for its agent.
    """

    def __init__(
        self,
        db: Database,
        hub: Any = None,
        *,
        lease_ttl_s: float = 30.0,
        heartbeat_s: float = 0.25,
        claim_timeout_s: float = 600.0,
    ) -> None:
        self.db = db
        self.hub = hub
        self.lease_ttl_s = lease_ttl_s
        self.heartbeat_s = heartbeat_s
        self.claim_timeout_s = claim_timeout_s
        self._threads: list[threading.Thread] = []

    def _service(self, owner: str, ttl_s: float | None = None) -> SessionService:
        return SessionService(self.db, self.hub, owner=owner, lease_ttl_s=ttl_s or self.lease_ttl_s)

    # -- queueing (the sessions API) ---------------------------------------------------
    def queue(self, **kwargs: Any) -> QASession:
        """A queued session for an agent-attached phantom; takes
        :meth:`SessionService.create_acquisition`'s arguments."""
        svc = self._service(queue_owner(int(kwargs["phantom_id"])), self.claim_timeout_s)
        return svc.create_acquisition(for_agent=True, **kwargs)

    # -- the agent's calls -------------------------------------------------------------
    def _seen(self, s: Any, phantom_id: int) -> None:
        ph = s.get(Phantom, phantom_id)
        now = utcnow()
        if ph is not None and (ph.agent_seen_at is None or now - ph.agent_seen_at > SEEN_INTERVAL):
            ph.agent_seen_at = now

    def claim(
        self, phantom_id: int, agent_id: str, phantom_name: str | None = None
    ) -> dict[str, Any] | None:
        """Take the oldest queued session of the phantom for this agent and mark it
        ``running``; returns what the agent needs to run it, or None if none waits."""
        owner = agent_owner(phantom_id, agent_id)
        svc = self._service(owner)
        event = None
        with self.db.transaction() as s:
            self._seen(s, phantom_id)
            ph = repo.get(s, Phantom, phantom_id)
            if phantom_name is not None and phantom_name != ph.name:
                raise AgentError(
                    403, "forbidden",
                    f"this token is for phantom {ph.name!r}, not {phantom_name!r}",
                )  # fmt: skip
            if ph.attachment != Attachment.AGENT:
                raise AgentError(
                    409, "not_agent_attached", f"phantom {phantom_id} is run by the server"
                )
            row = s.execute(
                select(SessionLease.session_id, SessionLease.abort_reason)
                .join(QASession, QASession.id == SessionLease.session_id)
                .where(
                    SessionLease.phantom_id == phantom_id,
                    SessionLease.owner == queue_owner(phantom_id),
                    SessionLease.expires_at >= utcnow(),
                    QASession.status == SessionStatus.QUEUED,
                )
            ).first()
            if row is None:
                return None
            sid, abort_reason = row
            if not leases.hand_over(s, sid, queue_owner(phantom_id), owner, self.lease_ttl_s):
                return None  # another agent of this phantom was quicker
            sess = repo.get(s, QASession, sid)
            if abort_reason is not None:  # aborted while it waited
                event = svc.set_status(s, sid, SessionStatus.ABORTED, reason=abort_reason)
                claimed = None
            else:
                protocol = repo.resolve_protocol(s, str(sess.protocol_name), sess.protocol_version)
                event = svc.set_status(s, sid, SessionStatus.RUNNING)
                repo.audit(
                    s, "session.claim", "session", sid,
                    detail={"phantom_id": phantom_id, "agent": agent_id},
                )  # fmt: skip
                claimed = {
                    "session_id": sid,
                    "protocol": protocol.to_dict(),
                    "geometry": ph.geometry,
                    "tracker_source": sess.device.tracker_source,
                    "seed": sid,
                    "lease_ttl_s": self.lease_ttl_s,
                    "heartbeat_s": self.heartbeat_s,
                }
        if event is not None:
            svc.publish(sid, event)
        return claimed

    def _session(self, s: Any, session_id: int, phantom_id: int) -> QASession:
        sess = s.get(QASession, session_id)
        # Another phantom's session reads as missing: the token cannot probe for ids.
        if sess is None or sess.phantom_id != phantom_id:
            raise AgentError(404, "not_found", f"session {session_id} not found")
        return sess

    def _lease(self, s: Any, session_id: int, owner: str) -> SessionLease | None:
        lease = leases.lease_of(s, session_id)
        return lease if lease is not None and lease.owner == owner else None

    def heartbeat(self, session_id: int, phantom_id: int, agent_id: str) -> dict[str, Any]:
        """Renew the agent's lease; the answer says whether to abort. A lost lease (it
        expired and the session was interrupted) is :class:`AgentError` 409."""
        owner = agent_owner(phantom_id, agent_id)
        with self.db.transaction() as s:
            self._seen(s, phantom_id)
            sess = self._session(s, session_id, phantom_id)
            held = {h.session_id: h for h in leases.renew(s, owner, self.lease_ttl_s)}
            h = held.get(session_id)
            if h is None:
                raise AgentError(
                    409,
                    "lease_lost",
                    f"session {session_id} is {sess.status}: this agent no longer holds it; "
                    "stop the phantom",
                    session_status=sess.status,
                )
            return {"session_id": session_id, "status": sess.status, "abort": h.abort_reason}

    def upload(
        self, session_id: int, phantom_id: int, agent_id: str, block: Block
    ) -> dict[str, Any]:
        """Store one block under its sequence number (idempotent; see the module docstring)."""
        frames = decode_block_frames(block.frames_blob, block.n_frames)
        owner = agent_owner(phantom_id, agent_id)
        blob = encode_frames(frames)
        for attempt in range(2):
            with self.db.transaction() as s:
                sess = self._session(s, session_id, phantom_id)
                if self._lease(s, session_id, owner) is None and (
                    sess.status not in LATE_UPLOAD_STATUSES
                    or sess.source != SessionSource.ACQUISITION
                ):
                    raise AgentError(
                        409, "lease_lost",
                        f"session {session_id} is {sess.status}; this agent does not hold it",
                        session_status=sess.status,
                    )  # fmt: skip
                existing = s.scalars(
                    select(PoseBlock).where(
                        PoseBlock.session_id == session_id, PoseBlock.index == block.seq
                    )
                ).first()
                if existing is not None:
                    if existing.pose_id == block.pose_id and same_frames(existing.frames, blob):
                        return {"seq": block.seq, "stored": False, "n_frames": existing.n_frames}
                    raise AgentError(
                        409, "conflict",
                        f"block {block.seq} of session {session_id} is stored with other "
                        "content; raw data is never rewritten",
                    )  # fmt: skip
                n_have = int(
                    s.scalar(select(func.count()).where(PoseBlock.session_id == session_id)) or 0
                )
                if block.seq != n_have:
                    raise AgentError(
                        409, "out_of_order",
                        f"session {session_id} has blocks 0..{n_have - 1}; send block {n_have}",
                        expected_seq=n_have,
                    )  # fmt: skip
                if n_have >= MAX_BLOCKS:
                    raise AgentError(413, "too_large", f"at most {MAX_BLOCKS} blocks a session")
                self._check_pose(s, sess, block)
                try:
                    with s.begin_nested():
                        repo.save_pose_block(
                            s, session_id, frames, index=block.seq, **pose_block_fields(block)
                        )
                except IntegrityError:  # a concurrent repeat stored it first: look again
                    if attempt == 0:
                        continue
                    raise
                event = None
                if sess.status in LATE_UPLOAD_STATUSES:
                    repo.audit(s, "session.late_block", "session", session_id,
                               detail={"seq": block.seq, "n_frames": len(frames)})  # fmt: skip
                elif block.pose_id is not None:
                    event = self._progress(s, sess, block, owner)
            if event is not None and self.hub is not None:
                self.hub.publish(session_id, event)
            return {"seq": block.seq, "stored": True, "n_frames": len(frames)}
        raise AgentError(409, "conflict", "the block was stored concurrently; send it again")

    def _progress(self, s: Any, sess: QASession, block: Block, owner: str) -> dict[str, Any]:
        """The progress event of a stored pose block: what the server's own runner would
        report at the end of that pose's dwell (the agent sends no progress of its own)."""
        protocol = repo.resolve_protocol(s, str(sess.protocol_name), sess.protocol_version)
        ids = [p.pose_id for p in protocol.poses]
        k = ids.index(str(block.pose_id)) + 1
        rest = protocol.poses[k:]
        eta_s = sum(protocol.dwell_of(p) + protocol.settle_margin_s + 2.0 for p in rest)
        event = {
            "type": "progress", "phase": block.phase, "state": "dwell", "k": k,
            "n": len(ids), "pose_id": block.pose_id, "eta_s": round(eta_s, 1),
            "eta_wall_s": round(eta_s, 1), "elapsed_s": None,
        }  # fmt: skip
        sess.progress = {key: v for key, v in event.items() if key != "type"}
        leases.record_event(s, sess.id, event, owner)
        return event

    def _check_pose(self, s: Any, sess: QASession, block: Block) -> None:
        if block.pose_id is None:
            if block.intended is not None or block.phase is not None:
                raise AgentError(422, "validation_error", "a block without pose_id is frames only")
            return
        protocol = repo.resolve_protocol(s, str(sess.protocol_name), sess.protocol_version)
        by_id = {p.pose_id: p for p in protocol.poses}
        pose = by_id.get(block.pose_id)
        if pose is None:
            raise AgentError(
                422, "validation_error",
                f"pose {block.pose_id!r} is not in protocol {protocol.name} v{protocol.version}",
            )  # fmt: skip
        if block.phase != pose.phase or block.intended is None:
            raise AgentError(
                422, "validation_error", f"pose {block.pose_id!r}: phase or intended pose differ"
            )
        if not np.allclose(block.intended, pose.vector, rtol=0, atol=1e-9):
            raise AgentError(
                422, "validation_error",
                f"pose {block.pose_id!r}: intended pose differs from the protocol's",
            )  # fmt: skip

    def complete(
        self,
        session_id: int,
        phantom_id: int,
        agent_id: str,
        *,
        status: str,
        reason: str | None,
        n_blocks: int,
    ) -> dict[str, Any]:
        """End the agent's run: ``completed`` goes on to the analysis (in a thread), other
        statuses end the session. Refused (409) until every block has arrived."""
        owner = agent_owner(phantom_id, agent_id)
        svc = self._service(owner)
        analysis_owner = new_owner("agent-analysis")
        with self.db.transaction() as s:
            sess = self._session(s, session_id, phantom_id)
            n_have = int(
                s.scalar(select(func.count()).where(PoseBlock.session_id == session_id)) or 0
            )
            if self._lease(s, session_id, owner) is None:
                if sess.status in FINAL_STATUSES or sess.status == SessionStatus.ANALYZING:
                    # A repeat of a completion the server already acted on, or a run the
                    # server gave up on: either way nothing is left to do.
                    return {"session_id": session_id, "status": sess.status, "n_blocks": n_have}
                raise AgentError(409, "lease_lost", f"session {session_id} is {sess.status}")
            if n_have != n_blocks:
                raise AgentError(
                    409, "missing_blocks",
                    f"session {session_id} has {n_have} block(s), the agent sent {n_blocks}",
                    n_blocks=n_have,
                )  # fmt: skip
            if status == SessionStatus.COMPLETED:
                leases.hand_over(s, session_id, owner, analysis_owner, leases.IMPORT_TTL_S)
                event = svc.set_status(s, session_id, SessionStatus.ANALYZING)
            else:
                event = svc.set_status(s, session_id, status, reason=reason)
                repo.audit(s, f"session.{status}", "session", session_id, detail={"reason": reason})
        svc.publish(session_id, event)
        if status == SessionStatus.COMPLETED:
            analyst = self._service(analysis_owner, leases.IMPORT_TTL_S)
            t = threading.Thread(
                target=analyst.analyze, args=(session_id,),
                name=f"trackqa-agent-analysis-{session_id}", daemon=True,
            )  # fmt: skip
            self._threads = [x for x in self._threads if x.is_alive()] + [t]
            t.start()
            return {"session_id": session_id, "status": SessionStatus.ANALYZING, "n_blocks": n_have}
        return {"session_id": session_id, "status": status, "n_blocks": n_have}

    def join(self, timeout_s: float = 30.0) -> None:
        """Wait for analyses in flight (at shutdown)."""
        for t in list(self._threads):
            with contextlib.suppress(RuntimeError):
                t.join(timeout_s)
