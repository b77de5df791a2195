"""What the API and the jobs do with the database, as plain functions on a ``Session``.

Every function takes an open :class:`~sqlalchemy.orm.Session` first, flushes what it
adds, and never commits: the caller owns the transaction (``with db.transaction() as s``,
or a request's session followed by ``s.commit()``). Errors a client can fix are
:class:`NotFoundError` (404), :class:`ConflictError` (409) and :class:`InvalidError` (422),
each with a one-line message.

Raw data is written once (:func:`save_pose_block`, :func:`save_raw`) and read back exactly
(:func:`load_raw`). Analyses add results (:func:`save_result`, :func:`analyze_session`);
an older result stays, only ``is_current`` moves.
"""

from __future__ import annotations

import datetime as dt
import itertools
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Text, cast, func, select, true, update
from sqlalchemy.orm import Session

from app import __version__
from app.core.data import FrameSet, PoseTable
from app.core.jsonsafe import plain_json
from app.core.protocols import BUILTIN_PROTOCOLS, Protocol, ProtocolError
from app.core.vocab import AXES, VerdictStatus
from app.storage.audit import audit, document_sha256
from app.storage.db import SURROGATE_ESCAPE_RE, safe_json_loads
from app.storage.models import (
    AnalysisResult,
    AuditEvent,
    Base,
    Device,
    PoseBlock,
    ProfileVersion,
    ProtocolVersion,
    QASession,
    ResultPose,
    utcnow,
)
from app.storage.rawcodec import decode_frames, encode_frames
from app.storage.vocab import (
    ACTIVE_STATUSES,
    TERMINAL_STATUSES,
    SessionSource,
    SessionStatus,
)

if TYPE_CHECKING:
    from app.core.tolerances import ToleranceProfile

M = TypeVar("M", bound=Base)

__all__ = ["TERMINAL_STATUSES"]  # re-exported: spelt in app.storage.vocab


class RepositoryError(Exception):
    """Base of the errors below; ``str(exc)`` is the message for the client."""


class NotFoundError(RepositoryError):
    pass


class ConflictError(RepositoryError):
    pass


class InvalidError(RepositoryError, ValueError):
    pass


def get(s: Session, model: type[M], id_: int) -> M:
    """The row of ``model`` with primary key ``id_``, or :class:`NotFoundError`."""
    obj = s.get(model, id_)
    if obj is None:
        name = getattr(model, "__tablename__", model.__name__).rstrip("s").replace("_", " ")
        raise NotFoundError(f"{name} {id_} does not exist")
    return obj


@dataclass
class Page:
    """One page of a list: ``items``, the ``total`` matching, and the window asked for."""

    items: list[Any]
    total: int
    limit: int
    offset: int


# --------------------------------------------------------------------------- audit


# ``audit`` (imported above) is app.storage.audit's writer, the only one: repo.audit(...).


def list_audit(
    s: Session,
    *,
    entity: str | None = None,
    entity_id: object | None = None,
    user_id: int | None = None,
    action: str | None = None,
    since: dt.datetime | None = None,
    until: dt.datetime | None = None,
    limit: int = 100,
    offset: int = 0,
) -> Page:
    """Audit events, newest first; ``since`` inclusive, ``until`` exclusive."""
    q = select(AuditEvent)
    if action is not None:
        q = q.where(AuditEvent.action == action)
    if since is not None:
        q = q.where(AuditEvent.at >= since)
    if until is not None:
        q = q.where(AuditEvent.at < until)
    if entity is not None:
        q = q.where(AuditEvent.entity == entity)
    if entity_id is not None:
        q = q.where(AuditEvent.entity_id == str(entity_id))
    if user_id is not None:
        q = q.where(AuditEvent.user_id == user_id)
    return _page(s, q, AuditEvent.id.desc(), limit, offset)


# --------------------------------------------------------------------------- protocols, profiles


def _builtin_profiles() -> dict[str, ToleranceProfile]:
    from app.core.tolerances import BUILTIN_PROFILES

    return dict(BUILTIN_PROFILES)


def ensure_builtins(s: Session) -> None:
    """Register the built-in protocols and tolerance profiles, if not there yet."""
    have_p = {tuple(r) for r in s.execute(select(ProtocolVersion.name, ProtocolVersion.version))}
    for p in BUILTIN_PROTOCOLS.values():
        if (p.name, p.version) not in have_p:
            s.add(
                ProtocolVersion(
                    name=p.name, version=p.version, definition=p.to_dict(), builtin=True
                )
            )
    from app.core.tolerances import BUILTIN_PROFILE_VERSIONS

    have_t = {tuple(r) for r in s.execute(select(ProfileVersion.name, ProfileVersion.version))}
    for t in BUILTIN_PROFILE_VERSIONS:
        if (t.name, t.version) not in have_t:
            s.add(
                ProfileVersion(name=t.name, version=t.version, definition=t.to_dict(), builtin=True)
            )
    s.flush()


def _latest(
    s: Session, model: type[ProtocolVersion] | type[ProfileVersion], name: str, version: int | None
) -> Any:
    q = select(model).where(model.name == name)
    q = (
        q.where(model.version == version)
        if version is not None
        else q.order_by(model.version.desc())
    )
    return s.scalars(q.limit(1)).first()


def resolve_protocol(s: Session, name: str, version: int | None = None) -> Protocol:
    """A stored protocol version (the newest when ``version`` is None), else a built-in."""
    row = _latest(s, ProtocolVersion, name, version)
    if row is not None:
        p = Protocol.from_dict({**row.definition, "version": row.version})
        return replace(p, builtin=row.builtin)
    builtin = BUILTIN_PROTOCOLS.get(name)
    if builtin is not None and version in (None, builtin.version):
        return builtin
    what = f"protocol {name!r}" + (f" version {version}" if version is not None else "")
    raise NotFoundError(f"{what} does not exist")


def resolve_profile(s: Session, name: str, version: int | None = None) -> ToleranceProfile:
    """A stored tolerance profile version (the newest when ``version`` is None), else a built-in."""
    from app.core.tolerances import ToleranceProfile

    row = _latest(s, ProfileVersion, name, version)
    if row is not None:
        return ToleranceProfile.from_dict({**row.definition, "version": row.version})
    from app.core.tolerances import BUILTIN_PROFILE_VERSIONS

    builtin = _builtin_profiles().get(name)
    if builtin is not None and version in (None, builtin.version):
        return builtin
    for old in BUILTIN_PROFILE_VERSIONS:
        if old.name == name and old.version == version:
            return old
    what = f"tolerance profile {name!r}" + (f" version {version}" if version is not None else "")
    raise NotFoundError(f"{what} does not exist")


def add_protocol_version(
    s: Session, definition: dict[str, Any], *, user_id: int | None = None
) -> ProtocolVersion:
    """Store ``definition`` as the next version of its protocol (validated first)."""
    try:
        p = Protocol.from_dict({**definition, "version": 1})
    except ProtocolError as exc:
        raise InvalidError(str(exc)) from None
    current = s.scalar(
        select(func.max(ProtocolVersion.version)).where(ProtocolVersion.name == p.name)
    )
    version = (current or 0) + 1
    row = ProtocolVersion(
        name=p.name,
        version=version,
        definition={**p.to_dict(), "version": version, "builtin": False},
        builtin=False,
        created_by_id=user_id,
    )
    s.add(row)
    s.flush()
    return row


def add_profile_version(
    s: Session, definition: dict[str, Any], *, user_id: int | None = None
) -> ProfileVersion:
    """Store ``definition`` as the next version of its tolerance profile (validated first)."""
    from app.core.tolerances import ToleranceProfile

    name = definition.get("name") if isinstance(definition, dict) else None
    if not isinstance(name, str) or not name.strip():
        raise InvalidError("profile 'name' must be a non-empty string")
    current = s.scalar(select(func.max(ProfileVersion.version)).where(ProfileVersion.name == name))
    version = (current or 0) + 1
    try:
        prof = ToleranceProfile.from_dict({**definition, "version": version})
    except (ValueError, TypeError, KeyError) as exc:
        raise InvalidError(f"invalid tolerance profile: {exc}") from None
    row = ProfileVersion(
        name=prof.name,
        version=version,
        definition=prof.to_dict(),
        builtin=False,
        created_by_id=user_id,
    )
    s.add(row)
    s.flush()
    return row


def list_versions(
    s: Session, model: type[ProtocolVersion] | type[ProfileVersion], *, latest_only: bool = False
) -> list[Any]:
    rows: list[Any] = list(s.scalars(select(model).order_by(model.name, model.version)))
    if not latest_only:
        return rows
    newest: dict[str, Any] = {}
    for r in rows:
        newest[r.name] = r  # a ProtocolVersion or ProfileVersion
    return list(newest.values())


# --------------------------------------------------------------------------- sessions


def create_session(
    s: Session,
    *,
    device_id: int,
    profile_name: str,
    profile_version: int,
    phantom_id: int | None = None,
    protocol_name: str | None = None,
    protocol_version: int | None = None,
    requested_by_id: int | None = None,
    conditions: dict[str, Any] | None = None,
    analysis_options: dict[str, Any] | None = None,
    source: str = SessionSource.ACQUISITION,
    status: str = SessionStatus.QUEUED,
    idempotency_key: str | None = None,
    created_at: dt.datetime | None = None,
) -> QASession:
    if source not in tuple(SessionSource):
        raise InvalidError(f"source must be one of {', '.join(SessionSource)}, got {source!r}")
    if status not in tuple(SessionStatus):
        raise InvalidError(f"status must be one of {', '.join(SessionStatus)}, got {status!r}")
    get(s, Device, device_id)
    row = QASession(
        device_id=device_id,
        phantom_id=phantom_id,
        protocol_name=protocol_name,
        protocol_version=protocol_version,
        profile_name=profile_name,
        profile_version=profile_version,
        requested_by_id=requested_by_id,
        conditions=plain_json(conditions or {}),
        analysis_options=plain_json(analysis_options or {}),
        source=source,
        status=status,
        idempotency_key=idempotency_key,
        created_at=created_at or utcnow(),
        progress=None,
    )
    s.add(row)
    s.flush()
    return row


def find_session_by_idempotency_key(s: Session, device_id: int, key: str) -> QASession | None:
    """The session an earlier request with this ``Idempotency-Key`` created for this device."""
    q = select(QASession).where(QASession.device_id == device_id, QASession.idempotency_key == key)
    return s.scalars(q).first()


def set_status(
    s: Session,
    session_id: int,
    status: str,
    *,
    reason: str | None = None,
    progress: dict[str, Any] | None = None,
) -> QASession:
    """Move a session to ``status``; stamps ``started_at`` / ``finished_at`` as it goes."""
    if status not in tuple(SessionStatus):
        raise InvalidError(f"unknown session status {status!r}")
    row = get(s, QASession, session_id)
    now = utcnow()
    row.status = status
    if status == SessionStatus.RUNNING and row.started_at is None:
        row.started_at = now
    if status in TERMINAL_STATUSES:
        row.finished_at = now
    if reason is not None:
        row.failure_reason = reason
    if progress is not None:
        row.progress = plain_json(progress)
    s.flush()
    return row


def list_sessions(
    s: Session,
    *,
    device_id: int | None = None,
    phantom_id: int | None = None,
    status: str | Sequence[str] | None = None,
    since: dt.datetime | None = None,
    until: dt.datetime | None = None,
    source: str | None = None,
    review: str | None = None,
    verdict: str | None = None,
    limit: int = 50,
    offset: int = 0,
) -> Page:
    """Sessions newest first, filtered; ``since`` is inclusive, ``until`` exclusive.

    ``review`` (``unreviewed``, ``approved``, ``rejected``) keeps sessions whose current
    result is in that review state (see :mod:`app.storage.reviews`)."""
    q = select(QASession)
    if device_id is not None:
        q = q.where(QASession.device_id == device_id)
    if phantom_id is not None:
        q = q.where(QASession.phantom_id == phantom_id)
    if status is not None:
        statuses = [status] if isinstance(status, str) else list(status)
        bad = sorted(set(statuses) - set(tuple(SessionStatus)))
        if bad:
            raise InvalidError(
                f"unknown session status {bad[0]!r}; expected one of {', '.join(SessionStatus)}"
            )
        q = q.where(QASession.status.in_(statuses))
    if since is not None:
        q = q.where(QASession.created_at >= since)
    if until is not None:
        q = q.where(QASession.created_at < until)
    if source is not None:
        q = q.where(QASession.source == source)
    if review is not None:
        from app.storage.reviews import review_condition

        q = q.where(review_condition(review))
    if verdict is not None:  # the current result's verdict
        if verdict not in set(VerdictStatus):
            raise InvalidError(f"unknown verdict {verdict!r}; expected ok, tolerance or action")
        q = q.where(
            select(AnalysisResult.id)
            .where(AnalysisResult.session_id == QASession.id, AnalysisResult.is_current.is_(True),
                   AnalysisResult.verdict_status == verdict)
            .exists()
        )  # fmt: skip
    return _page(s, q, QASession.created_at.desc(), limit, offset, tiebreak=QASession.id.desc())


def active_session_on_phantom(s: Session, phantom_id: int) -> QASession | None:
    q = select(QASession).where(
        QASession.phantom_id == phantom_id, QASession.status.in_(ACTIVE_STATUSES)
    )
    return s.scalars(q.limit(1)).first()


def _page(
    s: Session, q: Any, order: Any, limit: int, offset: int, tiebreak: Any | None = None
) -> Page:
    if not (1 <= limit <= 1000):
        raise InvalidError("limit must be between 1 and 1000")
    if offset < 0:
        raise InvalidError("offset must not be negative")
    total = s.scalar(select(func.count()).select_from(q.order_by(None).subquery())) or 0
    ordered = q.order_by(order, tiebreak) if tiebreak is not None else q.order_by(order)
    items = list(s.scalars(ordered.limit(limit).offset(offset)))
    return Page(items=items, total=int(total), limit=limit, offset=offset)


# --------------------------------------------------------------------------- raw data


def _six(values: NDArray[np.float64] | Sequence[float] | None) -> list[float | None]:
    if values is None:
        return [None] * 6
    arr = np.asarray(values, dtype=float).reshape(6)
    return [None if math.isnan(v) else float(v) for v in arr]


def _opt_float(v: float | None) -> float | None:
    return None if v is None or math.isnan(float(v)) else float(v)


def save_pose_block(
    s: Session,
    session_id: int,
    frames: FrameSet,
    *,
    pose_id: str | None = None,
    phase: str | None = None,
    intended: NDArray[np.float64] | Sequence[float] | None = None,
    achieved: NDArray[np.float64] | Sequence[float] | None = None,
    t_start_s: float | None = None,
    t_end_s: float | None = None,
    index: int | None = None,
    dwell_end: str | None = None,
    t_move_s: float | None = None,
    t_settled_s: float | None = None,
) -> PoseBlock:
    """Write one block of raw data: a pose (or, with ``pose_id`` None, orphan frames).

    ``index`` defaults to the next free one. The block is never updated afterwards.
    """
    if pose_id is not None and (phase is None or intended is None):
        raise InvalidError(f"pose {pose_id!r}: a pose block needs its phase and intended pose")
    if index is None:
        current = s.scalar(
            select(func.max(PoseBlock.index)).where(PoseBlock.session_id == session_id)
        )
        index = 0 if current is None else current + 1
    kw: dict[str, Any] = {}
    for prefix, vec in (("intended", intended), ("achieved", achieved)):
        for axis, v in zip(AXES, _six(vec), strict=True):
            kw[f"{prefix}_{axis}"] = v
    block = PoseBlock(
        session_id=session_id,
        index=index,
        pose_id=pose_id,
        phase=phase,
        t_start_s=_opt_float(t_start_s),
        t_end_s=_opt_float(t_end_s),
        dwell_end=_dwell_end(dwell_end),
        t_move_s=_opt_float(t_move_s),
        t_settled_s=_opt_float(t_settled_s),
        n_frames=len(frames),
        frames=encode_frames(frames),
        **kw,
    )
    s.add(block)
    s.flush()
    return block


def _dwell_end(reason: str | None) -> str | None:
    from app.core.dwell import DWELL_END_REASONS

    if reason is not None and reason not in DWELL_END_REASONS:
        raise InvalidError(f"dwell_end must be one of {', '.join(DWELL_END_REASONS)}")
    return reason


def split_frames(poses: PoseTable, frames: FrameSet) -> list[slice]:
    """Contiguous frame ranges, one per pose plus a final orphan range.

    Range k holds the frames after range k-1 up to the end of pose k's dwell window (on a
    running maximum of the timestamps, so unsorted or NaN times still give contiguous
    ranges). Concatenating the ranges in order gives back ``frames`` exactly.
    """
    n = len(frames)
    if n == 0:
        return [slice(0, 0)] * (len(poses) + 1)
    t = np.where(np.isnan(frames.t_s), -np.inf, frames.t_s)
    running = np.maximum.accumulate(t)
    ends = np.maximum.accumulate(np.where(np.isnan(poses.t_end_s), -np.inf, poses.t_end_s))
    cuts = np.searchsorted(running, ends, side="right")
    bounds = np.concatenate([[0], cuts, [n]])
    return [slice(int(a), int(b)) for a, b in itertools.pairwise(bounds)]


def _take(frames: FrameSet, sl: slice) -> FrameSet:
    return FrameSet(
        t_s=frames.t_s[sl],
        position_mm=frames.position_mm[sl],
        quat_wxyz=frames.quat_wxyz[sl],
        valid=frames.valid[sl],
        host_time_s=None if frames.host_time_s is None else frames.host_time_s[sl],
        device_frame=None if frames.device_frame is None else frames.device_frame[sl],
    )


def save_raw(s: Session, session_id: int, poses: PoseTable, frames: FrameSet) -> list[PoseBlock]:
    """Write a whole recording (an import) as pose blocks; see :func:`split_frames`."""
    existing = s.scalar(select(func.count()).where(PoseBlock.session_id == session_id))
    if existing:
        raise ConflictError(f"session {session_id} already has raw data; it is never rewritten")
    slices = split_frames(poses, frames)
    moves = poses.recorded_moves()  # a runner's record, kept as a live session keeps it
    blocks = []
    for k in range(len(poses)):
        blocks.append(
            save_pose_block(
                s,
                session_id,
                _take(frames, slices[k]),
                pose_id=poses.pose_id[k],
                phase=poses.phase[k],
                intended=poses.intended[k],
                achieved=None if poses.achieved is None else poses.achieved[k],
                t_start_s=float(poses.t_start_s[k]),
                t_end_s=float(poses.t_end_s[k]),
                index=k,
                dwell_end=None if moves is None else moves[0][k],
                t_move_s=None if moves is None else float(moves[1][k]),
                t_settled_s=None if moves is None else float(moves[2][k]),
            )
        )
    tail = slices[-1]
    if tail.stop > tail.start:
        blocks.append(save_pose_block(s, session_id, _take(frames, tail), index=len(poses)))
    return blocks


def raw_size_bytes(s: Session, session_id: int) -> int:
    """Stored bytes of a session's frame blobs."""
    total = s.scalar(
        select(func.sum(func.length(PoseBlock.frames))).where(PoseBlock.session_id == session_id)
    )
    return int(total or 0)


def load_raw(s: Session, session_id: int) -> tuple[PoseTable, FrameSet]:
    """A session's poses and every frame, exactly as written."""
    blocks = list(
        s.scalars(
            select(PoseBlock).where(PoseBlock.session_id == session_id).order_by(PoseBlock.index)
        )
    )
    poses = _poses_of(get(s, QASession, session_id), blocks)
    frames = FrameSet.concatenate([decode_frames(b.frames) for b in blocks])
    return poses, frames


def load_poses(s: Session, session_id: int) -> PoseTable:
    """A session's poses as :func:`load_raw` gives them, without loading any frame."""
    from sqlalchemy.orm import defer

    blocks = list(
        s.scalars(
            select(PoseBlock)
            .options(defer(PoseBlock.frames))
            .where(PoseBlock.session_id == session_id, PoseBlock.pose_id.is_not(None))
            .order_by(PoseBlock.index)
        )
    )
    return _poses_of(get(s, QASession, session_id), blocks)


def _poses_of(sess: QASession, blocks: list[PoseBlock]) -> PoseTable:
    pose_blocks = [b for b in blocks if b.pose_id is not None]

    def six(b: PoseBlock, prefix: str) -> list[float]:
        vals = [getattr(b, f"{prefix}_{a}") for a in AXES]
        return [math.nan if v is None else v for v in vals]

    n = len(pose_blocks)
    intended = np.array([six(b, "intended") for b in pose_blocks], dtype=float).reshape(n, 6)
    achieved_rows = np.array([six(b, "achieved") for b in pose_blocks], dtype=float).reshape(n, 6)
    achieved = None if n == 0 or np.all(np.isnan(achieved_rows)) else achieved_rows
    extra: dict[str, object] = {}
    if sess.protocol_name is not None:
        extra["protocol"] = {"name": sess.protocol_name, "version": sess.protocol_version}
    if pose_blocks and all(b.dwell_end is not None for b in pose_blocks):  # a live run's
        extra["dwell_end"] = tuple(str(b.dwell_end) for b in pose_blocks)
        extra["t_move_s"] = np.array([_nan(b.t_move_s) for b in pose_blocks], dtype=float)
        extra["t_settled_s"] = np.array([_nan(b.t_settled_s) for b in pose_blocks], dtype=float)
    poses = PoseTable(
        pose_id=tuple(str(b.pose_id) for b in pose_blocks),
        phase=tuple(str(b.phase) for b in pose_blocks),
        intended=intended,
        t_start_s=np.array([_nan(b.t_start_s) for b in pose_blocks], dtype=float),
        t_end_s=np.array([_nan(b.t_end_s) for b in pose_blocks], dtype=float),
        achieved=achieved,
        extra=extra,
    )
    return poses


def _nan(v: float | None) -> float:
    return math.nan if v is None else float(v)


# --------------------------------------------------------------------------- results


def summarize(document: dict[str, Any]) -> dict[str, float]:
    """Flat numeric metrics of a result document, the names trends are asked for.

    ``max_rmse.<axis>``, ``table_i.<group>.<axis>``, ``calibration.lever_arm_mm``,
    ``calibration.condition_number``, ``calibration.residuals.<name>``,
    ``verdict.n_judged`` and ``time_offset_s``.
    """
    out: dict[str, float] = {}
    ev = document.get("evaluation") or {}
    for axis, v in (ev.get("max_rmse") or {}).items():
        _put(out, f"max_rmse.{axis}", v)
    for row in ev.get("table_i") or []:
        for axis, v in (row.get("rmse") or {}).items():
            _put(out, f"table_i.{row.get('group')}.{axis}", v)
    cal = document.get("calibration") or {}
    for key in ("lever_arm_mm", "condition_number"):
        _put(out, f"calibration.{key}", cal.get(key))
    for key, v in (cal.get("residuals") or {}).items():
        _put(out, f"calibration.residuals.{key}", v)
    verdict = document.get("verdict") or {}
    for key in ("n_judged", "n_not_judged"):
        _put(out, f"verdict.{key}", verdict.get(key))
    _put(out, "time_offset_s", document.get("time_offset_s"))
    ev_poses = ev.get("poses") or []
    _put(out, "evaluation.n_untracked", len(ev.get("untracked") or []) if ev_poses else None)
    return out


def _put(out: dict[str, float], key: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return
    if math.isfinite(v):
        out[key] = float(v)


def save_result(
    s: Session,
    session_id: int,
    document: dict[str, Any],
    *,
    method: str | None = None,
    protocol_snapshot: dict[str, Any] | None = None,
    created_by_id: int | None = None,
    created_at: dt.datetime | None = None,
) -> AnalysisResult:
    """Store an analysis document as the session's current result; older ones stay."""
    document = plain_json(document)
    verdict = document.get("verdict") or {}
    status = verdict.get("status")
    if status not in tuple(VerdictStatus):
        raise InvalidError(f"result document has no valid verdict status (got {status!r})")
    profile = document.get("profile") or {}
    cal = document.get("calibration") or {}
    document["content_sha256"] = content_sha256 = document_sha256(document)
    # One current result per session, under any concurrency: lock the session row
    # (PostgreSQL; SQLite's write lock already serialises writers), then flip the flag.
    # The partial unique index ux_analysis_results_one_current is the backstop.
    s.execute(select(QASession.id).where(QASession.id == session_id).with_for_update())
    s.execute(
        update(AnalysisResult)
        .where(AnalysisResult.session_id == session_id, AnalysisResult.is_current.is_(True))
        .values(is_current=False)
    )
    sess = get(s, QASession, session_id)
    protocol_ref = (
        _stored_version(s, ProtocolVersion, sess.protocol_name, sess.protocol_version,
                        protocol_snapshot)
        if protocol_snapshot is not None and sess.protocol_name is not None
        else None
    )  # fmt: skip
    profile_name = str(verdict.get("profile") or profile.get("name") or "")
    profile_version = int(verdict.get("profile_version") or profile.get("version") or 1)
    profile_ref = _stored_version(s, ProfileVersion, profile_name, profile_version, profile)
    res = AnalysisResult(
        session_id=session_id,
        created_at=created_at or utcnow(),
        created_by_id=created_by_id,
        software_version=str(document.get("software_version") or __version__),
        method=str(method or cal.get("method") or "joint"),
        reference=str(document.get("reference") or "intended"),
        document=document,
        summary=summarize(document),
        verdict_status=status,
        profile_name=profile_name,
        profile_version=profile_version,
        # A stored version is referenced, not copied (migration 0009).
        protocol_snapshot=None if protocol_ref is not None else protocol_snapshot,
        protocol_version_id=protocol_ref,
        profile_snapshot=None if profile_ref is not None else profile,
        profile_version_id=profile_ref,
        is_current=True,
        content_sha256=content_sha256,
    )
    res.poses = [_result_pose(p) for p in (document.get("evaluation") or {}).get("poses") or []]
    s.add(res)
    s.flush()
    audit(
        s,
        "result.create",
        "session",
        session_id,
        user_id=created_by_id,
        detail={
            "result_id": res.id,
            "verdict": status,
            "method": res.method,
            "profile": f"{res.profile_name}@{res.profile_version}",
            "content_sha256": content_sha256,
        },
    )
    return res


def _stored_version(
    s: Session,
    model: type[ProtocolVersion] | type[ProfileVersion],
    name: str,
    version: int | None,
    definition: dict[str, Any],
) -> int | None:
    """The id of the stored version whose definition is exactly ``definition``, or None."""
    if version is None:
        return None
    row = s.execute(
        select(model.id, model.definition).where(model.name == name, model.version == version)
    ).first()
    if row is None or _canonical(row.definition) != _canonical(definition):
        return None
    return int(row.id)


def _canonical(value: Any) -> str:
    return json.dumps(plain_json(value), sort_keys=True, separators=(",", ":"))


def _result_pose(p: dict[str, Any]) -> ResultPose:
    kw: dict[str, Any] = {}
    for what in ("rmse", "error"):
        values = p.get(what) or {}
        for axis in AXES:
            v = values.get(axis)
            kw[f"{what}_{axis}"] = (
                float(v) if isinstance(v, int | float) and math.isfinite(v) else None
            )
    return ResultPose(
        pose_id=str(p.get("pose_id")),
        phase=str(p.get("phase") or "evaluation"),
        group=p.get("group"),
        position=p.get("position"),
        angular_state=p.get("angular_state"),
        n_frames=p.get("n_frames"),
        tracked=bool(p.get("tracked")),
        judged=bool(p.get("judged")),
        status=p.get("status"),
        **kw,
    )


def current_result(s: Session, session_id: int) -> AnalysisResult | None:
    q = select(AnalysisResult).where(
        AnalysisResult.session_id == session_id, AnalysisResult.is_current.is_(True)
    )
    return s.scalars(q.order_by(AnalysisResult.id.desc()).limit(1)).first()


_CONTENT_SHA_RE = re.compile(r'"content_sha256"\s*:\s*"([0-9a-f]{64})"')


def current_document_json(s: Session, session_id: int) -> str | None:
    """The current result's document, with its ``content_sha256``, as JSON text; or None.

    The same JSON as ``{**document, "content_sha256": <the stored hash>}``, but served
    from the text the database holds: decoding a large document into Python objects
    only to encode it again was most of the time of ``GET /sessions/{id}/result``.
    Documents stored with their hash (every new one) go out as they are; an older one
    gets the key added; one whose own hash differs from the stored one is re-encoded.
    """
    q = select(cast(AnalysisResult.document, Text), AnalysisResult.content_sha256).where(
        AnalysisResult.session_id == session_id, AnalysisResult.is_current.is_(True)
    )
    row = s.execute(q.order_by(AnalysisResult.id.desc()).limit(1)).first()
    if row is None:
        return None
    text, sha = row[0].strip(), row[1]
    if SURROGATE_ESCAPE_RE.search(text):  # read as the ORM would: U+FFFD for lone ones
        return json.dumps({**safe_json_loads(text), "content_sha256": sha})
    if '"content_sha256"' not in text and text.endswith("}"):
        inner = text[:-1].rstrip()
        comma = "" if inner.endswith("{") else ", "
        return f'{inner}{comma}"content_sha256": {json.dumps(sha)}}}'
    found = _CONTENT_SHA_RE.findall(text)
    if found == [sha]:
        return text
    return json.dumps({**json.loads(text), "content_sha256": sha})


def list_results(s: Session, session_id: int) -> list[AnalysisResult]:
    q = select(AnalysisResult).where(AnalysisResult.session_id == session_id)
    return list(s.scalars(q.order_by(AnalysisResult.id)))


def run_analysis(
    poses: PoseTable,
    frames: FrameSet,
    profile: ToleranceProfile | str = "srs",
    options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run :class:`~app.core.analysis.TrackingQA` exactly as ``trackqa analyze`` does."""
    from app.core.analysis import TrackingQA

    opts = dict(options or {})
    res = TrackingQA(poses, frames).analyze(
        profile=profile,
        method=opts.get("method", "joint"),
        min_valid_fraction=(
            None if opts.get("min_valid_fraction") is None else float(opts["min_valid_fraction"])
        ),
        reference=opts.get("reference", "intended"),
        time_offset_s=None if opts.get("time_offset_s") is None else float(opts["time_offset_s"]),
    )
    return res.to_dict()


ANALYSIS_OPTIONS = ("method", "reference", "min_valid_fraction", "time_offset_s")


def analyze_session(
    s: Session,
    session_id: int,
    *,
    method: str | None = None,
    reference: str | None = None,
    profile_name: str | None = None,
    profile_version: int | None = None,
    created_by_id: int | None = None,
) -> AnalysisResult:
    """Analyse a session's stored raw data and store the result as its current one.

    With no arguments this repeats the session's own settings (its profile version and
    analysis options) with today's software: a re-analysis. ``method``, ``reference`` or
    another profile make it a re-analysis with those. The raw data is only read.
    """
    sess = get(s, QASession, session_id)
    poses, frames = load_raw(s, session_id)
    if len(poses) == 0:
        raise ConflictError(f"session {session_id} has no poses to analyse")
    if profile_name is None:
        profile = resolve_profile(s, sess.profile_name, sess.profile_version)
    else:
        profile = resolve_profile(s, profile_name, profile_version)
    options = {k: v for k, v in (sess.analysis_options or {}).items() if k in ANALYSIS_OPTIONS}
    if method is not None:
        options["method"] = method
    if reference is not None:
        options["reference"] = reference
    try:
        document = run_analysis(poses, frames, profile, options)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        raise InvalidError(f"session {session_id}: analysis failed: {exc}") from None
    protocol_snapshot = None
    if sess.protocol_name is not None:
        try:
            protocol_snapshot = resolve_protocol(
                s, sess.protocol_name, sess.protocol_version
            ).to_dict()
        except NotFoundError:
            protocol_snapshot = None
    return save_result(
        s,
        session_id,
        document,
        method=options.get("method", "joint"),
        protocol_snapshot=protocol_snapshot,
        created_by_id=created_by_id,
    )


# --------------------------------------------------------------------------- trends

_METRIC_RE = re.compile(
    r"^(?:max_rmse\.(?P<axis>[a-z_]+)"
    r"|table_i\.(?P<group>[a-z0-9_+\-.]+)\.(?P<taxis>[a-z_]+)"
    r"|pose\.(?P<pose>[^.]+(?:\.[^.]+)*?)\.(?P<what>rmse|error)\.(?P<paxis>[a-z_]+)"
    r"|(?P<other>(?:calibration|verdict|evaluation)\.[a-z_.]+|time_offset_s))$"
)


@dataclass
class TrendPoint:
    session_id: int
    result_id: int
    at: dt.datetime
    value: float | None
    verdict: str
    conditions: dict[str, Any]
    profile: str
    profile_version: int
    tolerance: float | None
    action: float | None

    def to_dict(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        d["at"] = self.at.isoformat()
        return d


@dataclass
class Trend:
    device_id: int
    metric: str
    unit: str | None
    points: list[TrendPoint] = field(default_factory=list)
    #: the newest point's profile levels (each point also carries its own)
    tolerance: float | None = None
    action: float | None = None
    profile: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "device_id": self.device_id,
            "metric": self.metric,
            "unit": self.unit,
            "tolerance": self.tolerance,
            "action": self.action,
            "profile": self.profile,
            "points": [p.to_dict() for p in self.points],
        }


def _unit(metric: str) -> str | None:
    for u in ("mm", "deg", "s"):
        if metric.endswith(f"_{u}"):
            return u
    return None


def _levels(snapshot: dict[str, Any], unit: str | None) -> tuple[float | None, float | None]:
    if unit == "mm":
        return snapshot.get("translation_tolerance_mm"), snapshot.get("translation_action_mm")
    if unit == "deg":
        return snapshot.get("rotation_tolerance_deg"), snapshot.get("rotation_action_deg")
    return None, None


def profile_levels(
    s: Session, profiles: set[tuple[str, int]], unit: str | None
) -> dict[tuple[str, int], tuple[float | None, float | None]]:
    """The (tolerance, action) levels of each (profile name, version) for a unit."""
    out: dict[tuple[str, int], tuple[float | None, float | None]] = {}
    for name, version in profiles:
        # The result's own copy, or the stored version it references (migration 0009).
        row = s.execute(
            select(AnalysisResult.profile_snapshot, ProfileVersion.definition)
            .outerjoin(ProfileVersion, ProfileVersion.id == AnalysisResult.profile_version_id)
            .where(AnalysisResult.profile_name == name, AnalysisResult.profile_version == version)
            .limit(1)
        ).first()
        snap = None if row is None else (row[0] if row[0] is not None else row[1])
        out[(name, version)] = _levels(snap or {}, unit)
    return out


def trends(
    s: Session,
    device_id: int,
    metric: str,
    *,
    since: dt.datetime | None = None,
    until: dt.datetime | None = None,
    include_not_current: bool = False,
) -> Trend:
    """A metric of a device's current results over time, oldest first.

    ``metric`` is a summary name (see :func:`summarize`: ``max_rmse.si_mm``,
    ``table_i.lr5.si_mm``, ...) or a pose's value, ``pose.<pose_id>.rmse.<axis>`` /
    ``pose.<pose_id>.error.<axis>``. Each point has the session time, the verdict, the
    session's conditions and the tolerance/action levels of the profile it was judged with.
    """
    m = _METRIC_RE.match(metric or "")
    axis = (m.group("axis") or m.group("taxis") or m.group("paxis")) if m else None
    if m is None or (axis is not None and axis not in AXES):
        raise InvalidError(
            f"unknown metric {metric!r}; use e.g. max_rmse.si_mm, table_i.lr5.si_mm, "
            "pose.E-iso-none.rmse.yaw_deg or calibration.lever_arm_mm "
            f"(axes: {', '.join(AXES)})"
        )
    get(s, Device, device_id)
    unit = _unit(metric)
    cols = [
        QASession.id,
        AnalysisResult.id,
        QASession.created_at,
        AnalysisResult.verdict_status,
        # As text: a history repeats a few conditions, each decoded once below.
        cast(QASession.conditions, Text),
        AnalysisResult.profile_name,
        AnalysisResult.profile_version,
    ]
    pose_id = m.group("pose")
    if pose_id is not None:
        col = getattr(ResultPose, f"{m.group('what')}_{axis}")
        q = (
            select(*cols, col)
            .join(AnalysisResult, AnalysisResult.session_id == QASession.id)
            .join(
                ResultPose,
                (ResultPose.result_id == AnalysisResult.id) & (ResultPose.pose_id == pose_id),
            )
        )
    else:
        # The database extracts the one number (JSON_EXTRACT / ->>): decoding every
        # result's whole summary in Python was most of a long trend's time.
        q = select(*cols, AnalysisResult.summary[metric].as_float()).join(
            AnalysisResult, AnalysisResult.session_id == QASession.id
        )
    q = q.where(QASession.device_id == device_id)
    if not include_not_current:
        q = q.where(AnalysisResult.is_current == true())  # "= true" can use the index
    if since is not None:
        q = q.where(QASession.created_at >= since)
    if until is not None:
        q = q.where(QASession.created_at < until)
    rows: list[Any] = list(
        s.execute(q.order_by(QASession.created_at, QASession.id, AnalysisResult.id)).all()
    )

    snapshots = profile_levels(s, {(str(r[5]), int(r[6])) for r in rows}, unit)

    trend = Trend(device_id=device_id, metric=metric, unit=unit)
    decoded: dict[str | None, dict[str, Any]] = {}
    for sid, rid, at, verdict, conditions_text, pname, pversion, value in rows:
        tol, act = snapshots[(pname, pversion)]
        conditions = decoded.get(conditions_text)
        if conditions is None:
            conditions = decoded[conditions_text] = safe_json_loads(conditions_text or "{}") or {}
        trend.points.append(
            TrendPoint(
                session_id=sid,
                result_id=rid,
                at=at,
                value=None if value is None else float(value),
                verdict=verdict,
                conditions=conditions,
                profile=pname,
                profile_version=pversion,
                tolerance=tol,
                action=act,
            )
        )
    if trend.points:
        last = trend.points[-1]
        trend.tolerance, trend.action, trend.profile = last.tolerance, last.action, last.profile
    return trend


def latest_sessions(
    s: Session, device_ids: Sequence[int], status: str = SessionStatus.COMPLETED
) -> dict[int, QASession]:
    """Each device's newest session with ``status`` (newest ``created_at``, then id), in one
    query for all devices."""
    if not device_ids:
        return {}
    rank = (
        func.row_number()
        .over(
            partition_by=QASession.device_id,
            order_by=(QASession.created_at.desc(), QASession.id.desc()),
        )
        .label("rank")
    )
    ranked = (
        select(QASession.id, rank)
        .where(QASession.device_id.in_(device_ids), QASession.status == status)
        .subquery()
    )
    q = select(QASession).join(ranked, ranked.c.id == QASession.id).where(ranked.c.rank == 1)
    return {row.device_id: row for row in s.scalars(q)}


def worst_of_trends(
    s: Session, device_ids: Sequence[int], metrics: Sequence[str], since: dt.datetime
) -> dict[int, list[dict[str, Any]]]:
    """Per device, the largest of ``metrics`` (summary names) in each current result of a
    session created at or after ``since``, oldest first: ``{session_id, at, value}``.

    What the overview's sparklines draw, for every device in one query instead of one
    trend request per device and metric. Sessions with none of the metrics are left out.
    """
    if not device_ids:
        return {}
    values = [AnalysisResult.summary[m].as_float() for m in metrics]
    q = (
        select(QASession.device_id, QASession.id, QASession.created_at, *values)
        .join(AnalysisResult, AnalysisResult.session_id == QASession.id)
        .where(
            QASession.device_id.in_(device_ids),
            QASession.created_at >= since,
            AnalysisResult.is_current == true(),
        )
        .order_by(QASession.created_at, QASession.id, AnalysisResult.id)
    )
    out: dict[int, list[dict[str, Any]]] = {d: [] for d in device_ids}
    for device_id, session_id, at, *vals in s.execute(q):
        present = [v for v in vals if v is not None]
        if present:
            out[device_id].append(
                {"session_id": session_id, "at": at.isoformat(), "value": max(present)}
            )
    return out


# --------------------------------------------------------------------------- helpers
