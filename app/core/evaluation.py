"""Evaluation of a calibrated session: accuracy, precision and RMSE per pose and axis.

For every valid frame inside an evaluation pose's dwell window, the tracker frame is
mapped to the measured pose of H' in H (notes §2.3) and compared with the reference pose
(notes §2.4): translation ``δ_HH'_meas − δ_HH'_ref`` along LR/SI/AP, rotation the "xyz"
Euler angles of ``R_ref^T R_meas`` as pitch/roll/yaw. Per pose: the mean error
(accuracy), the within-dwell standard deviation (precision), the RMSE against the
reference, the number of valid and total frames, and whether it was tracked (a valid
fraction of at least ``min_valid_fraction``). Untracked poses are kept and reported.

All per-frame work is vectorised; the per-pose reductions use ``np.bincount``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from app.core.calibration import Calibration, frames_of, window_indices
from app.core.data import PHASES, FrameSet, PoseTable
from app.core.protocols import angular_state, position_key, table_i_group
from app.core.transforms import AXES, EULER_SEQ

EVALUATION = PHASES[2]
DEFAULT_MIN_VALID_FRACTION = 0.8


@dataclass(frozen=True)
class Evaluation:
    """Per evaluation pose (rows in protocol order), arrays of six columns in AXES order."""

    index: NDArray[np.int64]  # rows of the PoseTable
    pose_id: tuple[str, ...]
    intended: NDArray[np.float64]
    achieved: NDArray[np.float64] | None
    reference: NDArray[np.float64]
    measured: NDArray[np.float64]  # NaN rows when no valid frame
    error: NDArray[np.float64]
    sd: NDArray[np.float64]
    rmse: NDArray[np.float64]
    n_frames: NDArray[np.int64]  # valid frames in the window
    n_total: NDArray[np.int64]
    valid_fraction: NDArray[np.float64]
    tracked: NDArray[np.bool_]
    min_valid_fraction: float

    def __len__(self) -> int:
        return len(self.pose_id)

    @property
    def max_rmse(self) -> NDArray[np.float64]:
        """Worst RMSE per axis over the tracked poses (NaN if none was tracked)."""
        if not self.tracked.any():
            return np.full(6, np.nan)
        return np.max(self.rmse[self.tracked], axis=0)

    @property
    def untracked(self) -> list[str]:
        return [p for p, t in zip(self.pose_id, self.tracked, strict=True) if not t]

    def table_i(self) -> list[dict[str, Any]]:
        """Seed Table I: per on-axis position (± pooled), the worst RMSE over its angular
        states, tracked poses only; positions off the axes are not in the table."""
        groups: dict[str, dict[str, Any]] = {}
        for i in range(len(self)):
            g = table_i_group(self.intended[i])
            if g is None:
                continue
            key, label = g
            row = groups.setdefault(
                key, {"group": key, "label": label, "rmse": None, "n_poses": 0, "n_untracked": 0}
            )
            if not self.tracked[i]:
                row["n_untracked"] += 1
                continue
            row["n_poses"] += 1
            r = self.rmse[i]
            row["rmse"] = r.copy() if row["rmse"] is None else np.maximum(row["rmse"], r)
        out = []
        for row in groups.values():
            rm = row["rmse"]
            row["rmse"] = _six(rm) if rm is not None else {a: None for a in AXES}
            out.append(row)
        return out

    def pose_dicts(self, status: list[str | None], judged: list[bool]) -> list[dict[str, Any]]:
        out = []
        for i, pid in enumerate(self.pose_id):
            v = self.intended[i]
            g = table_i_group(v)
            ok = bool(self.n_frames[i] > 0)
            out.append(
                {
                    "pose_id": pid,
                    "phase": EVALUATION,
                    "position": position_key(v),
                    "angular_state": angular_state(v),
                    "group": None if g is None else g[0],
                    "intended": _six(v),
                    "achieved": (
                        _six(self.achieved[i])
                        if self.achieved is not None and np.all(np.isfinite(self.achieved[i]))
                        else None
                    ),
                    "measured": _six(self.measured[i]) if ok else None,
                    "error": _six(self.error[i]) if ok else {a: None for a in AXES},
                    "sd": _six(self.sd[i]),
                    "rmse": _six(self.rmse[i]) if ok else {a: None for a in AXES},
                    "n_frames": int(self.n_frames[i]),
                    "n_total": int(self.n_total[i]),
                    "valid_fraction": float(self.valid_fraction[i]),
                    "tracked": bool(self.tracked[i]),
                    "judged": bool(judged[i]),
                    "status": status[i],
                }
            )
        return out


def _six(v: NDArray[np.float64]) -> dict[str, float | None]:
    return {a: (float(x) if np.isfinite(x) else None) for a, x in zip(AXES, v, strict=True)}


def frame_errors(
    calibration: Calibration,
    position_mm: NDArray[np.float64],
    quat_wxyz: NDArray[np.float64],
    reference: NDArray[np.float64],
    owner: NDArray[np.int64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-frame measured translation (n, 3) and six-axis error (n, 6) against
    ``reference[owner]``.

    Written so that only two Rotation products run per frame: with ``v = R_AM^T R_AH δ_HN``,
    ``(R_HH'_meas − I) δ_HN = R_HA R_AM' v − δ_HN``, and the error rotation is
    ``(R_ref^T R_HA) R_AM' (R_AM^T R_AH)`` with the outer factors per pose.
    """
    R_AMp = Rotation.from_quat(quat_wxyz, scalar_first=True)
    c = calibration
    v = (c.R_AM.inv() * c.R_AH).apply(c.delta_HN_mm)
    w = R_AMp.apply(v)
    delta = c.R_HA.apply(position_mm - c.delta_AM_mm - w) + c.delta_HN_mm
    R_ref = Rotation.from_euler(EULER_SEQ, reference[:, 3:], degrees=True)
    left = R_ref.inv() * c.R_HA
    right = c.R_AM.inv() * c.R_AH
    E = left[owner] * (R_AMp * right)
    err = np.empty((len(owner), 6))
    err[:, :3] = delta - reference[owner, :3]
    err[:, 3:] = E.as_euler(EULER_SEQ, degrees=True)
    return delta, err


def evaluate(
    poses: PoseTable,
    frames: FrameSet,
    calibration: Calibration,
    reference: NDArray[np.float64] | None = None,
    min_valid_fraction: float = DEFAULT_MIN_VALID_FRACTION,
) -> Evaluation:
    """Evaluate every evaluation pose of ``poses`` against ``reference`` (default intended)."""
    if not (0.0 <= min_valid_fraction <= 1.0):
        raise ValueError(f"min_valid_fraction must be in [0, 1], got {min_valid_fraction}")
    ref_all = poses.intended if reference is None else np.asarray(reference, dtype=float)
    sel = np.flatnonzero(poses.mask(EVALUATION))
    m = len(sel)
    ref = ref_all[sel]
    lo, hi = window_indices(poses, frames)
    idx, owner = frames_of(lo, hi, sel)
    n_total = np.maximum(hi[sel] - lo[sel], 0).astype(np.int64)
    ok = frames.valid[idx]
    idx, owner = idx[ok], owner[ok]
    n = np.bincount(owner, minlength=m).astype(np.int64)
    delta, err = frame_errors(
        calibration, frames.position_mm[idx], frames.quat_wxyz[idx], ref, owner
    )

    def per_pose(x: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.stack([np.bincount(owner, weights=x[:, k], minlength=m) for k in range(6)], 1)

    with np.errstate(invalid="ignore", divide="ignore"):
        mean = per_pose(err) / n[:, None]
        rmse = np.sqrt(per_pose(err**2) / n[:, None])
        dev = err - mean[owner]
        sd = np.sqrt(per_pose(dev**2) / (n[:, None] - 1))
        vf = np.where(n_total > 0, n / np.maximum(n_total, 1), 0.0)
    sd[n < 2] = np.nan
    mean[n == 0] = np.nan
    rmse[n == 0] = np.nan
    measured = np.full((m, 6), np.nan)
    have = n > 0
    if have.any():
        t_sum = np.stack([np.bincount(owner, weights=delta[:, k], minlength=m) for k in range(3)])
        measured[have, :3] = t_sum.T[have] / n[have, None]
        R_ref = Rotation.from_euler(EULER_SEQ, ref[have, 3:], degrees=True)
        R_mean_err = Rotation.from_euler(EULER_SEQ, mean[have, 3:], degrees=True)
        measured[have, 3:] = (R_ref * R_mean_err).as_euler(EULER_SEQ, degrees=True)
    tracked = (n > 0) & (vf >= min_valid_fraction - 1e-12)
    return Evaluation(
        index=sel.astype(np.int64),
        pose_id=tuple(poses.pose_id[i] for i in sel),
        intended=poses.intended[sel],
        achieved=None if poses.achieved is None else poses.achieved[sel],
        reference=ref,
        measured=measured,
        error=mean,
        sd=sd,
        rmse=rmse,
        n_frames=n,
        n_total=n_total,
        valid_fraction=vf,
        tracked=tracked,
        min_valid_fraction=float(min_valid_fraction),
    )
