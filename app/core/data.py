"""In-memory session data: the phantom's poses with their dwell windows, and tracker frames.

These are the shared currency of every layer. They are plain arrays, so that a million
frames cost a few tens of MB and every analysis step is vectorised.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from app.core.vocab import PHASES

__all__ = ["PHASES", "FrameSet", "PoseTable"]  # PHASES re-exported: spelt in app.core.vocab
#: ``PoseTable.extra`` keys of a runner's per-pose move times (command sent, settled).
MOVE_TIME_KEYS: tuple[str, str] = ("t_move_s", "t_settled_s")


def finite_rows(a: NDArray[np.float64]) -> NDArray[np.bool_]:
    """``np.isfinite(a).all(axis=1)`` of an (n, k) array, a column at a time: the same
    flags, without a reduction over a short last axis (4x slower on a million rows)."""
    out = np.isfinite(a[:, 0])
    for j in range(1, a.shape[1]):
        out &= np.isfinite(a[:, j])
    return out


#: The optional per-frame columns of a :class:`FrameSet`, carried through untouched.
PROVENANCE: tuple[str, ...] = ("host_time_s", "device_frame", "frame_status")

#: Rows a whole-session check takes at a time: its temporaries stay below a megabyte.
CHECK_ROWS = 1 << 16


def first_non_increasing(t: NDArray[np.float64]) -> int | None:
    """The first ``k`` with ``t[k] <= t[k − 1]`` (or NaN beside it), or None when ``t``
    strictly increases: ``np.diff(t) <= 0`` a block at a time, without its full arrays."""
    for s in range(1, len(t), CHECK_ROWS):
        e = min(s + CHECK_ROWS, len(t))
        ok = t[s:e] > t[s - 1 : e - 1]
        if not ok.all():
            return s + int(np.argmin(ok))
    return None


@dataclass(frozen=True)
class FrameSet:
    """Timestamped 6DOF tracker frames, in the tracker's own frame A.

    ``t_s`` is on the same clock as the dwell windows of the matching :class:`PoseTable`.
    ``position_mm`` is ``δ_AM'`` (n, 3); ``quat_wxyz`` is ``R_AM'`` as scalar-first unit
    quaternions (n, 4); an invalid frame may hold NaN. ``host_time_s`` and
    ``device_frame`` are optional provenance (host receive time, the device's own
    timestamp or frame number) and are carried through untouched; so is ``frame_status``,
    why the tracker said a frame is valid or not, as the index of each frame's status in
    :data:`app.core.vocab.FRAME_STATUSES` (a tracker that says so: NDI's port status).
    """

    t_s: NDArray[np.float64]
    position_mm: NDArray[np.float64]
    quat_wxyz: NDArray[np.float64]
    valid: NDArray[np.bool_]
    host_time_s: NDArray[np.float64] | None = None
    device_frame: NDArray[np.float64] | None = None
    frame_status: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        n = len(self.t_s)
        if self.position_mm.shape != (n, 3) or self.quat_wxyz.shape != (n, 4):
            raise ValueError(
                f"frame arrays disagree: {n} times, positions {self.position_mm.shape}, "
                f"quaternions {self.quat_wxyz.shape}"
            )
        if self.valid.shape != (n,):
            raise ValueError(f"valid has shape {self.valid.shape}, expected ({n},)")
        for name in PROVENANCE:
            extra = getattr(self, name)
            if extra is not None and extra.shape != (n,):
                raise ValueError(f"{name} has shape {extra.shape}, expected ({n},)")

    def __len__(self) -> int:
        return len(self.t_s)

    @classmethod
    def empty(cls) -> FrameSet:
        return cls(
            t_s=np.zeros(0),
            position_mm=np.zeros((0, 3)),
            quat_wxyz=np.zeros((0, 4)),
            valid=np.zeros(0, dtype=bool),
        )

    @classmethod
    def concatenate(cls, parts: list[FrameSet]) -> FrameSet:
        """Join frame sets in order; provenance columns survive only if every part has them."""
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()

        def opt(name: str) -> NDArray[np.float64] | None:
            cols = [getattr(p, name) for p in parts]
            return None if any(c is None for c in cols) else np.concatenate(cols)

        return cls(
            t_s=np.concatenate([p.t_s for p in parts]),
            position_mm=np.concatenate([p.position_mm for p in parts]),
            quat_wxyz=np.concatenate([p.quat_wxyz for p in parts]),
            valid=np.concatenate([p.valid for p in parts]),
            host_time_s=opt("host_time_s"),
            device_frame=opt("device_frame"),
            frame_status=opt("frame_status"),
        )

    def shifted(self, offset_s: float) -> FrameSet:
        """A copy with ``offset_s`` added to ``t_s``; the raw arrays are never modified."""
        return FrameSet(
            t_s=self.t_s + offset_s,
            position_mm=self.position_mm,
            quat_wxyz=self.quat_wxyz,
            valid=self.valid,
            host_time_s=self.host_time_s,
            device_frame=self.device_frame,
            frame_status=self.frame_status,
        )


@dataclass(frozen=True)
class PoseTable:
    """The phantom poses of one session, in protocol order.

    ``intended`` (n, 6) is ``[lr_mm, si_mm, ap_mm, pitch_deg, roll_deg, yaw_deg]`` of H' in H.
    ``achieved`` (n, 6), when known, is the forward kinematics of the encoder read-back;
    NaN rows mean "not measured". ``[t_start_s, t_end_s]`` is the dwell window.
    """

    pose_id: tuple[str, ...]
    phase: tuple[str, ...]
    intended: NDArray[np.float64]
    t_start_s: NDArray[np.float64]
    t_end_s: NDArray[np.float64]
    achieved: NDArray[np.float64] | None = None
    extra: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.pose_id)
        if len(self.phase) != n or self.intended.shape != (n, 6):
            raise ValueError("pose table columns disagree in length")
        if self.t_start_s.shape != (n,) or self.t_end_s.shape != (n,):
            raise ValueError("dwell window columns disagree in length")
        if self.achieved is not None and self.achieved.shape != (n, 6):
            raise ValueError(f"achieved has shape {self.achieved.shape}, expected ({n}, 6)")
        bad = sorted(set(self.phase) - set(PHASES))
        if bad:
            raise ValueError(f"unknown phase {bad[0]!r}; expected one of {', '.join(PHASES)}")

    def __len__(self) -> int:
        return len(self.pose_id)

    def mask(self, phase: str) -> NDArray[np.bool_]:
        return np.array([p == phase for p in self.phase], dtype=bool)

    def shifted(self, offset_s: float) -> PoseTable:
        extra = dict(self.extra)
        for key in MOVE_TIME_KEYS:  # a runner's move times are on the windows' clock
            if key in extra:
                extra[key] = np.asarray(extra[key], dtype=float) + offset_s
        return PoseTable(
            pose_id=self.pose_id,
            phase=self.phase,
            intended=self.intended,
            t_start_s=self.t_start_s + offset_s,
            t_end_s=self.t_end_s + offset_s,
            achieved=self.achieved,
            extra=extra,
        )

    def move_times(self) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """(move start, move settled) per pose, when a runner recorded them all; else None."""
        t0, t1 = (self.extra.get(k) for k in MOVE_TIME_KEYS)
        if t0 is None or t1 is None:
            return None
        a = np.asarray(t0, dtype=float).reshape(-1)
        b = np.asarray(t1, dtype=float).reshape(-1)
        if a.shape != (len(self),) or b.shape != a.shape:
            return None
        if not (np.isfinite(a).all() and np.isfinite(b).all() and np.all(b >= a)):
            return None
        return a, b

    def recorded_moves(
        self,
    ) -> tuple[tuple[str, ...], NDArray[np.float64], NDArray[np.float64]] | None:
        """(``dwell_end``, ``t_move_s``, ``t_settled_s``) per pose as a runner records them,
        or None when ``extra`` lacks any of the three. Unlike :meth:`move_times` the times
        may hold NaN ("not recorded"): this is what is stored and written, not what is used.
        """
        ends = self.extra.get("dwell_end")
        t0, t1 = (self.extra.get(k) for k in MOVE_TIME_KEYS)
        if not isinstance(ends, tuple | list) or len(ends) != len(self) or t0 is None or t1 is None:
            return None
        a = np.asarray(t0, dtype=float).reshape(-1)
        b = np.asarray(t1, dtype=float).reshape(-1)
        if a.shape != (len(self),) or b.shape != a.shape:
            return None
        return tuple(str(e) for e in ends), a, b
