"""Evaluation of a calibrated session: accuracy, precision and RMSE per pose and axis.

For every valid frame inside an evaluation pose's dwell window, the tracker frame is
mapped to the measured pose of H' in H (notes §2.3) and compared with the reference pose
(notes §2.4): translation ``δ_HH'_meas − δ_HH'_ref`` along LR/SI/AP, rotation the "xyz"
Euler angles of ``R_meas R_ref^T`` (the error rotation in the room frame H, like the
translation) as pitch/roll/yaw. Per pose: the mean error (accuracy) with its standard
uncertainty (frame noise, the calibration's own covariance and the pose-to-pose scatter),
the 3D length of the translation error and the angle of the rotation error, the
within-dwell standard deviation (precision), the RMSE against the reference (the seed's
figure), the valid frames against those expected (frame rate × dwell), the longest gap,
and whether tracking was lost (too few valid frames to measure, or a sustained gap).
Untracked poses are kept and reported.

All per-frame work is vectorised; the per-pose reductions use ``np.bincount``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from app.core import quaternion as quat
from app.core.calibration import Calibration, window_indices
from app.core.data import PHASES, FrameSet, PoseTable
from app.core.protocols import angular_state, position_key, table_i_group
from app.core.timing import pose_batches
from app.core.transforms import AXES, EULER_SEQ

assert EULER_SEQ == "xyz", "the quaternion fast path computes extrinsic xyz angles"

EVALUATION = PHASES[2]
#: Availability (valid / expected frames) below which a pose is reported as dropout.
DEFAULT_MIN_VALID_FRACTION = 0.5
#: Fewer valid frames than this cannot give a mean and an SD with an uncertainty.
DEFAULT_MIN_FRAMES = 3
#: A gap without valid frames longer than this share of the dwell is lost tracking.
DEFAULT_MAX_GAP_FRACTION = 0.5
Z95 = 1.959963984540054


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
    n_total: NDArray[np.int64]  # rows in the window, valid or not
    valid_fraction: NDArray[np.float64]  # n_frames / n_total (rows present)
    tracked: NDArray[np.bool_]  # not lost: enough valid frames and no sustained gap
    min_valid_fraction: float  # the dropout limit on availability
    n_expected: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    availability: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    max_gap_s: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    lost_reason: tuple[str | None, ...] = ()
    frame_rate_hz: float = float("nan")
    u_error: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 6)))
    u_calibration: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 6)))
    vector_error_mm: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    u_vector_mm: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    angle_error_deg: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    u_angle_deg: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    moving: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    drift_mm: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    drift_deg: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))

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
                    "accuracy_ci95": (
                        {
                            a: (
                                [float(e - Z95 * u), float(e + Z95 * u)]
                                if np.isfinite(e) and np.isfinite(u)
                                else None
                            )
                            for a, e, u in zip(AXES, self.error[i], self.u_error[i], strict=True)
                        }
                        if ok
                        else None
                    ),
                    "u_error": _six(self.u_error[i]) if ok else None,
                    "u_calibration": _six(self.u_calibration[i]) if ok else None,
                    "vector_error_mm": _num(self.vector_error_mm[i]) if ok else None,
                    "vector_error_ci95_mm": _interval(self.vector_error_mm[i], self.u_vector_mm[i])
                    if ok
                    else None,
                    "angle_error_deg": _num(self.angle_error_deg[i]) if ok else None,
                    "angle_error_ci95_deg": _interval(self.angle_error_deg[i], self.u_angle_deg[i])
                    if ok
                    else None,
                    "n_frames": int(self.n_frames[i]),
                    "n_total": int(self.n_total[i]),
                    "n_expected": int(self.n_expected[i]),
                    "availability": float(self.availability[i]),
                    "valid_fraction": float(self.valid_fraction[i]),
                    "max_gap_s": _num(self.max_gap_s[i]),
                    "motion": bool(self.moving[i]),
                    "drift_mm": _num(self.drift_mm[i]),
                    "drift_deg": _num(self.drift_deg[i]),
                    "tracked": bool(self.tracked[i]),
                    "lost_reason": self.lost_reason[i],
                    "judged": bool(judged[i]),
                    "status": status[i],
                }
            )
        return out


def _num(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _interval(value: float, u: float) -> list[float] | None:
    """95 % interval of a length (never below zero)."""
    if not (np.isfinite(value) and np.isfinite(u)):
        return None
    return [float(max(value - Z95 * u, 0.0)), float(value + Z95 * u)]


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

    Written so that only two rotation products run per frame: with ``v = R_AM^T R_AH δ_HN``,
    ``(R_HH'_meas − I) δ_HN = R_HA R_AM' v − δ_HN``, and the error rotation, in the room
    frame H, is ``R_HH'_meas R_ref^T = R_HA R_AM' (R_AM^T R_AH R_ref^T)`` with the last
    factor per pose. The per-frame products run on plain quaternion arrays
    (:mod:`app.core.quaternion`); :func:`frame_errors_reference` is the same with scipy's
    ``Rotation`` throughout, and the tests hold the two together.
    """
    c = calibration
    q = quat.normalised(quat_wxyz)
    n = len(owner)
    v = (c.R_AM.inv() * c.R_AH).apply(c.delta_HN_mm)
    # The per-frame sums on contiguous component rows (the same operations as on the
    # columns, term for term, so the same bits), not on strided (n, k) columns.
    qw, ux, uy, uz = np.ascontiguousarray(q.T)
    p = np.ascontiguousarray(np.asarray(position_mm, dtype=float).T)
    p -= np.asarray(c.delta_AM_mm, dtype=float)[:, None]
    p -= quat.rotate_rows((qw, ux, uy, uz), v)
    delta = p.T @ c.R_HA.as_matrix().T + c.delta_HN_mm
    R_ref = Rotation.from_euler(EULER_SEQ, reference[:, 3:], degrees=True)
    right = (c.R_AM.inv() * c.R_AH * R_ref.inv()).as_quat(scalar_first=True)
    left = c.R_HA.as_quat(scalar_first=True)
    E = quat.sandwich(left, q, right, owner)  # left ⊗ q ⊗ right[owner]
    err = np.empty((n, 6))
    np.subtract(delta, reference[owner, :3], out=err[:, :3])
    err[:, 3:] = quat.euler_xyz_deg_rows(np.ascontiguousarray(E.T)).T
    return delta, err


def frame_errors_reference(
    calibration: Calibration,
    position_mm: NDArray[np.float64],
    quat_wxyz: NDArray[np.float64],
    reference: NDArray[np.float64],
    owner: NDArray[np.int64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`frame_errors` written with scipy ``Rotation`` only: the reference path."""
    R_AMp = Rotation.from_quat(quat_wxyz, scalar_first=True)
    c = calibration
    v = (c.R_AM.inv() * c.R_AH).apply(c.delta_HN_mm)
    w = R_AMp.apply(v)
    delta = c.R_HA.apply(position_mm - c.delta_AM_mm - w) + c.delta_HN_mm
    R_ref = Rotation.from_euler(EULER_SEQ, reference[:, 3:], degrees=True)
    right = c.R_AM.inv() * c.R_AH * R_ref.inv()
    E = c.R_HA * (R_AMp * right[owner])
    err = np.empty((len(owner), 6))
    err[:, :3] = delta - reference[owner, :3]
    err[:, 3:] = E.as_euler(EULER_SEQ, degrees=True)
    return delta, err


def estimate_frame_rate(frames: FrameSet) -> float:
    """Frames per second from the median spacing of the rows present (robust to missing
    rows and to a few long gaps). NaN with fewer than two frames."""
    if len(frames) < 2:
        return float("nan")
    step = float(np.median(np.diff(frames.t_s), overwrite_input=True))
    return 1.0 / step if step > 0 else float("nan")


def calibration_error_covariance(
    calibration: Calibration,
    position_mm: NDArray[np.float64],
    quat_wxyz: NDArray[np.float64],
    reference: NDArray[np.float64],
    h: float = 1e-6,
) -> NDArray[np.float64] | None:
    """(m, 6, 6) covariance of each pose's six-axis error due to the calibration alone.

    The error of one representative frame per pose is differentiated numerically with
    respect to the twelve calibration parameters (small rotations of ``R_HA`` in H and of
    ``R_AM`` in A, ``δ_AM``, ``δ_HN``) and the calibration's covariance is propagated:
    ``Σ_i = J_i C J_iᵀ``. ``None`` when the calibration carries no covariance.
    """
    C = calibration.covariance
    if C is None or len(position_mm) == 0:
        return None
    m = len(position_mm)
    owner = np.arange(m)
    # Forward differences: the error is smooth in the parameters and h is tiny. One frame
    # per pose, so the scipy reference path: dividing by h magnifies any rounding change.
    frame_errors = frame_errors_reference
    base = frame_errors(calibration, position_mm, quat_wxyz, reference, owner)[1]
    cols = []
    for k in range(12):
        dx = np.zeros(12)
        dx[k] = h
        moved = frame_errors(calibration.perturbed(dx), position_mm, quat_wxyz, reference, owner)
        cols.append((moved[1] - base) / h)
    J = np.stack(cols, axis=2)  # (m, 6, 12)
    return np.einsum("mik,kl,mjl->mij", J, C, J)


def _per_pose(counts: NDArray[np.int64], x: NDArray[np.float64]) -> NDArray[np.float64]:
    """(m, k) sums of the rows of ``x`` (n, k), which come as runs of ``counts`` rows per
    pose (frames sorted by pose): one reduction over each run, all columns at once."""
    out = np.zeros((len(counts), x.shape[1]))
    have = counts > 0
    if have.any():
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        out[have] = np.add.reduceat(x, starts[have], axis=0)
    return out


def _valid_rows(
    valid: NDArray[np.bool_], lo: NDArray[np.int64], hi: NDArray[np.int64]
) -> list[NDArray[np.int64]]:
    """The valid rows of each window ``[lo, hi)``, one index array per window."""
    return [a + np.flatnonzero(valid[a:b]) for a, b in zip(lo.tolist(), hi.tolist(), strict=True)]


def evaluate(
    poses: PoseTable,
    frames: FrameSet,
    calibration: Calibration,
    reference: NDArray[np.float64] | None = None,
    min_valid_fraction: float = DEFAULT_MIN_VALID_FRACTION,
    *,
    min_frames: int = DEFAULT_MIN_FRAMES,
    max_gap_fraction: float | None = DEFAULT_MAX_GAP_FRACTION,
    frame_rate_hz: float | None = None,
    moving: NDArray[np.bool_] | None = None,
    drift_mm: NDArray[np.float64] | None = None,
    drift_deg: NDArray[np.float64] | None = None,
) -> Evaluation:
    """Evaluate every evaluation pose of ``poses`` against ``reference`` (default intended).

    ``min_valid_fraction`` is the dropout limit on availability (reported, judged by the
    profile); ``min_frames`` and ``max_gap_fraction`` decide lost tracking. ``moving`` and
    the drifts (per row of ``poses``) come from :func:`app.core.timing.dwell_motion`.
    """
    if not (0.0 <= min_valid_fraction <= 1.0):
        raise ValueError(f"min_valid_fraction must be in [0, 1], got {min_valid_fraction}")
    ref_all = poses.intended if reference is None else np.asarray(reference, dtype=float)
    sel = np.flatnonzero(poses.mask(EVALUATION))
    m = len(sel)
    ref = ref_all[sel]
    lo, hi = window_indices(poses, frames)
    n_total = np.maximum(hi[sel] - lo[sel], 0).astype(np.int64)
    n = np.zeros(m, dtype=np.int64)
    mean, rmse, sd = np.zeros((m, 6)), np.zeros((m, 6)), np.zeros((m, 6))
    t_sum = np.zeros((m, 3))
    first, last, inner = np.full(m, np.inf), np.full(m, -np.inf), np.zeros(m)
    rep = np.zeros(m, dtype=np.int64)  # each pose's first valid frame
    # A batch of poses at a time: every figure is per pose, so the batches give the same
    # sums in the same order as all frames at once, without a million-row temporary.
    for group in pose_batches(n_total):
        gm = len(group)
        # The valid frames of each window, pose after pose (no index of every row).
        runs = _valid_rows(frames.valid, lo[sel[group]], hi[sel[group]])
        ng = np.array([len(r) for r in runs], dtype=np.int64)
        idx = np.concatenate(runs) if runs else np.zeros(0, dtype=np.int64)
        del runs
        owner = np.repeat(np.arange(gm), ng)
        delta, err = frame_errors(
            calibration, frames.position_mm[idx], frames.quat_wxyz[idx], ref[group], owner
        )

        with np.errstate(invalid="ignore", divide="ignore"):
            mean_g = _per_pose(ng, err) / ng[:, None]
            sq = np.multiply(err, err)
            rmse[group] = np.sqrt(_per_pose(ng, sq) / ng[:, None])
            dev = np.subtract(err, np.repeat(mean_g, ng, axis=0), out=err)
            sd[group] = np.sqrt(_per_pose(ng, np.multiply(dev, dev, out=sq)) / (ng[:, None] - 1))
        mean[group] = mean_g
        n[group] = ng
        t_sum[group] = _per_pose(ng, delta)
        del delta, err, dev, sq
        if len(idx):
            # Each pose's frames are one run of increasing times: its first and last
            # frames and the longest step inside the run.
            t = frames.t_s[idx]
            starts = np.concatenate([[0], np.cumsum(ng)[:-1]])
            have_g = ng > 0
            a, b = starts[have_g], starts[have_g] + ng[have_g]
            first[group[have_g]], last[group[have_g]] = t[a], t[b - 1]
            two = ng >= 2
            if two.any():
                step = np.append(np.diff(t), 0.0)
                bounds = np.column_stack([starts[two], starts[two] + ng[two] - 1]).ravel()
                inner[group[two]] = np.maximum.reduceat(step, bounds)[::2]
            rep[group[have_g]] = idx[a]
    with np.errstate(invalid="ignore", divide="ignore"):
        vf = np.where(n_total > 0, n / np.maximum(n_total, 1), 0.0)
    sd[n < 2] = np.nan
    mean[n == 0] = np.nan
    rmse[n == 0] = np.nan
    measured = np.full((m, 6), np.nan)
    have = n > 0
    if have.any():
        measured[have, :3] = t_sum[have] / n[have, None]
        R_ref = Rotation.from_euler(EULER_SEQ, ref[have, 3:], degrees=True)
        R_mean_err = Rotation.from_euler(EULER_SEQ, mean[have, 3:], degrees=True)
        measured[have, 3:] = (R_mean_err * R_ref).as_euler(EULER_SEQ, degrees=True)

    # Availability: valid frames against those the frame rate promises over the dwell.
    rate = estimate_frame_rate(frames) if frame_rate_hz is None else float(frame_rate_hz)
    dwell = poses.t_end_s[sel] - poses.t_start_s[sel]
    n_expected = (
        np.maximum(np.round(dwell * rate), 1).astype(np.int64)
        if np.isfinite(rate)
        else np.maximum(n_total, 1)
    )
    availability = np.minimum(n / n_expected, 1.0)
    # The longest stretch of the window without a valid frame (its edges included).
    gap = dwell.astype(float).copy()
    if have.any():
        edge = np.maximum(first - poses.t_start_s[sel], poses.t_end_s[sel] - last)
        gap = np.where(have, np.maximum(inner, np.maximum(edge, 0.0)), gap)
    lost_reason: list[str | None] = []
    for i in range(m):
        if n[i] == 0:
            lost_reason.append(
                "no frames in its dwell window" if n_total[i] == 0 else "no valid frame"
            )
        elif n[i] < min_frames:
            lost_reason.append(f"only {int(n[i])} valid frame(s), fewer than {min_frames}")
        elif max_gap_fraction is not None and gap[i] > max_gap_fraction * dwell[i] + 1e-9:
            lost_reason.append(f"no valid frame for {gap[i]:.3g} s of its {dwell[i]:.3g} s dwell")
        else:
            lost_reason.append(None)
    tracked = np.array([r is None for r in lost_reason], dtype=bool)

    # Uncertainty of the mean error: frame noise, the calibration, the pose scatter.
    scatter = np.array(
        [calibration.pose_scatter_mm] * 3 + [calibration.pose_scatter_deg] * 3, dtype=float
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        var_frames = sd**2 / n[:, None]
    cov = np.zeros((m, 6, 6))
    cov[:, range(6), range(6)] = np.nan_to_num(var_frames, nan=0.0) + scatter**2
    u_cal = np.zeros((m, 6))
    if have.any():
        c_cal = calibration_error_covariance(
            calibration, frames.position_mm[rep[have]], frames.quat_wxyz[rep[have]], ref[have]
        )
        if c_cal is not None:
            cov[have] += c_cal
            u_cal[have] = np.sqrt(np.clip(np.diagonal(c_cal, axis1=1, axis2=2), 0, None))
    u_err = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0, None))
    u_err[~have] = np.nan
    vec = np.linalg.norm(mean[:, :3], axis=1)
    ang = np.full(m, np.nan)
    if have.any():
        ang[have] = np.rad2deg(
            Rotation.from_euler(EULER_SEQ, mean[have, 3:], degrees=True).magnitude()
        )

    # Uncertainty of a length along its own direction (isotropic if it is zero).
    def along(v: NDArray[np.float64], c: NDArray[np.float64]) -> NDArray[np.float64]:
        norm = np.linalg.norm(v, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = np.where(norm > 0, v / norm, 1 / np.sqrt(3))
        return np.sqrt(np.clip(np.einsum("mi,mij,mj->m", d, c, d), 0, None))

    u_vec = along(np.nan_to_num(mean[:, :3]), cov[:, :3, :3])
    u_ang = along(np.nan_to_num(mean[:, 3:]), cov[:, 3:, 3:])
    u_vec[~have] = np.nan
    u_ang[~have] = np.nan

    def per_eval(x: NDArray[Any] | None, fill: Any) -> NDArray[Any]:
        return np.full(m, fill) if x is None else np.asarray(x)[sel]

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
        n_expected=n_expected,
        availability=availability,
        max_gap_s=gap,
        lost_reason=tuple(lost_reason),
        frame_rate_hz=rate,
        u_error=u_err,
        u_calibration=u_cal,
        vector_error_mm=vec,
        u_vector_mm=u_vec,
        angle_error_deg=ang,
        u_angle_deg=u_ang,
        moving=per_eval(moving, False).astype(bool),
        drift_mm=per_eval(drift_mm, 0.0).astype(float),
        drift_deg=per_eval(drift_deg, 0.0).astype(float),
    )
