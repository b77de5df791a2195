"""Raw data: pose blocks written once and read back exactly."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.core.data import FrameSet, PoseTable
from app.core.vocab import AXES
from app.storage.models import (
    PoseBlock,
    QASession,
)
from app.storage.rawcodec import HEADER_BYTES, decode_frames, encode_frames, optional_columns
from app.storage.repository.base import ConflictError, InvalidError, _nan, _opt_float, _six, get

if TYPE_CHECKING:
    pass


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


def take_frames(frames: FrameSet, sl: slice) -> FrameSet:
    return FrameSet(
        t_s=frames.t_s[sl],
        position_mm=frames.position_mm[sl],
        quat_wxyz=frames.quat_wxyz[sl],
        valid=frames.valid[sl],
        host_time_s=None if frames.host_time_s is None else frames.host_time_s[sl],
        device_frame=None if frames.device_frame is None else frames.device_frame[sl],
        frame_status=None if frames.frame_status is None else frames.frame_status[sl],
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
                take_frames(frames, slices[k]),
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
        blocks.append(save_pose_block(s, session_id, take_frames(frames, tail), index=len(poses)))
    return blocks


def raw_size_bytes(s: Session, session_id: int) -> int:
    """Stored bytes of a session's frame blobs."""
    total = s.scalar(
        select(func.sum(func.length(PoseBlock.frames))).where(PoseBlock.session_id == session_id)
    )
    return int(total or 0)


def frame_blocks(s: Session, session_id: int) -> tuple[list[int], tuple[str, ...]]:
    """A session's raw block ids in order, and the optional frame columns all of them hold.

    Only each blob's header is read (``substr``), never the frames themselves: a caller
    streams the frames a block at a time (:func:`block_frames`).
    """
    rows = s.execute(
        select(PoseBlock.id, PoseBlock.n_frames, func.substr(PoseBlock.frames, 1, HEADER_BYTES))
        .where(PoseBlock.session_id == session_id)
        .order_by(PoseBlock.index)
    ).all()
    # as FrameSet.concatenate: a provenance column survives only if every part has it
    present = [set(optional_columns(bytes(head))) for _, n, head in rows if n]
    common = set.intersection(*present) if present else set()
    return [bid for bid, _, _ in rows], tuple(sorted(common))


def block_frames(s: Session, block_id: int) -> FrameSet | None:
    """The frames of one raw block, or None when there is no such block."""
    blob = s.scalar(select(PoseBlock.frames).where(PoseBlock.id == block_id))
    return None if blob is None else decode_frames(blob)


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
