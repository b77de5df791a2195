"""Calibration of the phantom frame H to the tracker frame A (method notes, section 2).

Two methods, both over the calibration poses' per-pose means:

* ``sequential``: the seed's method as the notes correct it. Kabsch (weighted
  ``Rotation.align_vectors``) between the centred intended displacements and the centred
  measured positions of the translation trajectory gives ``R_AH``;
  ``δ_AM = mean(δ_AM') − R_AH mean(δ_HH')`` (the seed's Eq. 3 has the opposite overall sign);
  ``R_AM`` is the mean measured orientation of that trajectory; the lever arm ``δ_HN`` is
  the least-squares solution of the stacked ``(R_HH'_i − I) δ_HN = δ_NN'_i − δ_HH'_i`` over
  all rotation poses (one pose alone is singular, so the seed's Eq. 4 inverse never exists).
* ``joint`` (default): nonlinear least squares over every calibration pose, positions and
  orientations, each whitened by the tracker's noise, started from the sequential result.
  Standard uncertainties come from the Jacobian at the solution.

Everything the analysis needs afterwards is in :class:`Calibration`: ``to_phantom`` maps
tracker frames to the measured pose of H' in H (notes §2.3).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq, least_squares
from scipy.spatial.transform import Rotation

from app.core import quaternion as quat
from app.core.data import PHASES, FrameSet, PoseTable, first_non_increasing
from app.core.transforms import AXES, EULER_SEQ, pose6_dict
from app.core.vocab import CalibrationMethod

CAL_T, CAL_R, _EVAL = PHASES
METHODS: tuple[str, ...] = tuple(CalibrationMethod)
MIN_TRANSLATION_POSES = 3
MIN_ROTATION_POSES = 2
#: A translation pose of the sequential method must not rotate more than this (degrees):
#: its Kabsch step assumes R_HH' = I and would charge the rotation to the tracker.
SEQUENTIAL_MAX_TRANSLATION_ROTATION_DEG = 0.05
#: Used only when the data cannot give a noise estimate (one frame per pose).
DEFAULT_NOISE_MM = 0.1
DEFAULT_NOISE_DEG = 0.05
#: The tracker's axes seen through its orientations and through its positions must agree.
ORIENTATION_AGREEMENT_DEG = 5.0


class CalibrationError(ValueError):
    """The calibration data cannot determine the frames; the message says why."""


@dataclass(frozen=True)
class FrameNoise:
    """Per-frame tracker noise, 1 σ, along the tracker's axes (A)."""

    position_mm: NDArray[np.float64]
    rotation_deg: NDArray[np.float64]
    estimated: bool = True
    #: Full pooled covariances (mm², rad²) in A, when estimated: a tracker's noise is
    #: anisotropic along axes that need not be A's, so the off-diagonal terms matter.
    position_cov_mm2: NDArray[np.float64] | None = None
    rotation_cov_rad2: NDArray[np.float64] | None = None

    def covariances(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(position mm², rotation rad²) 3×3 frame covariances."""
        cp = (
            self.position_cov_mm2
            if self.position_cov_mm2 is not None
            else np.diag(self.position_mm**2)
        )
        cr = (
            self.rotation_cov_rad2
            if self.rotation_cov_rad2 is not None
            else np.diag(np.deg2rad(self.rotation_deg) ** 2)
        )
        return cp, cr

    @classmethod
    def coerce(cls, value: Any) -> FrameNoise | None:
        """Accept a FrameNoise, a ``(position_mm, rotation_deg)`` pair (scalars or 3-vectors)
        or a dict with those keys."""
        if value is None or isinstance(value, FrameNoise):
            return value
        if isinstance(value, dict):
            pos, rot = value.get("position_mm"), value.get("rotation_deg")
        else:
            pos, rot = value
        p = np.broadcast_to(np.asarray(pos, dtype=float), (3,)).copy()
        r = np.broadcast_to(np.asarray(rot, dtype=float), (3,)).copy()
        if not (np.all(p > 0) and np.all(r > 0) and np.all(np.isfinite(p + r))):
            raise CalibrationError("frame noise must be positive and finite")
        return cls(p, r, estimated=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "position_mm": self.position_mm.tolist(),
            "rotation_deg": self.rotation_deg.tolist(),
            "estimated": self.estimated,
        }


# ----------------------------------------------------------------------------- windows


def window_indices(
    poses: PoseTable, frames: FrameSet
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """``[lo, hi)`` frame index range of each pose's dwell window (both ends inclusive in
    time). Frames must be sorted by time."""
    if first_non_increasing(frames.t_s) is not None:
        raise ValueError("frame times must strictly increase")
    lo = np.searchsorted(frames.t_s, poses.t_start_s, side="left")
    hi = np.searchsorted(frames.t_s, poses.t_end_s, side="right")
    return lo.astype(np.int64), hi.astype(np.int64)


@dataclass(frozen=True)
class PoseMeans:
    """Per-pose means of the valid frames of some poses (the calibration's input)."""

    index: NDArray[np.int64]  # rows of the PoseTable
    pose_id: tuple[str, ...]
    phase: tuple[str, ...]
    reference: NDArray[np.float64]  # (m, 6) pose of H' in H used as truth
    position_mm: NDArray[np.float64]  # (m, 3), NaN if no valid frame
    rotation: Rotation | None  # (k,) for the poses with valid frames
    n_valid: NDArray[np.int64]
    n_total: NDArray[np.int64]
    noise: FrameNoise


def _valid_rows(frames: FrameSet, lo: int, hi: int) -> slice | NDArray[np.intp]:
    """The valid frames of the window ``lo … hi − 1``: a slice when all are valid."""
    if hi <= lo:
        return slice(lo, lo)
    ok = frames.valid[lo:hi]
    return slice(lo, hi) if ok.all() else np.flatnonzero(ok) + lo


def _row_count(rows: slice | NDArray[np.intp]) -> int:
    return rows.stop - rows.start if isinstance(rows, slice) else len(rows)


def pose_means(
    poses: PoseTable,
    frames: FrameSet,
    select: NDArray[np.int64],
    reference: NDArray[np.float64],
) -> PoseMeans:
    """Mean position and orientation of each selected pose, and the pooled frame noise.

    One pose's frames at a time, so the working memory is one dwell's, not a gathered
    copy of every calibration frame: the means are the same sums in the same order as a
    ``bincount`` over all of them; the pooled covariances are summed pose by pose, the
    rotation deviations by the quaternion fast path (tests/core/test_blockwise.py holds
    them to scipy ``Rotation``).
    """
    lo, hi = window_indices(poses, frames)
    m = len(select)
    n_total = np.maximum(hi[select] - lo[select], 0).astype(np.int64)
    rows_of = [_valid_rows(frames, int(lo[j]), int(hi[j])) for j in select]
    n_valid = np.array([_row_count(r) for r in rows_of], dtype=np.int64)
    mean_pos = np.full((m, 3), np.nan)
    have = np.flatnonzero(n_valid > 0)
    dof = int(n_valid.sum()) - len(have)
    means: list[Rotation] = []
    cov_pos = np.zeros((3, 3))
    cov_rot = np.zeros((3, 3))
    for r in have:
        rows = rows_of[r]
        pos = frames.position_mm[rows]
        # bincount's sequential sum, as one over every pose gives it per pose
        zeros = np.zeros(len(pos), dtype=np.intp)
        sums = np.array([np.bincount(zeros, weights=pos[:, k], minlength=1)[0] for k in range(3)])
        mean_pos[r] = sums / n_valid[r]
        q = frames.quat_wxyz[rows]
        mean = Rotation.from_quat(q, scalar_first=True).mean()
        means.append(mean)
        if dof >= 3:
            dev_p = pos - mean_pos[r]
            # (Rotation(q) * mean.inv()).as_rotvec(), on quaternion component rows
            rows_q = np.ascontiguousarray(quat.normalised(q).T)
            inv = quat.conjugate(mean.as_quat(scalar_first=True))[:, None]
            dev_r = quat.rotvec_rows(quat.multiply_rows(rows_q, inv))
            cov_pos += dev_p.T @ dev_p
            cov_rot += dev_r @ dev_r.T
    rotation = Rotation.concatenate(means) if means else None
    noise_pos: NDArray[np.float64] | None = None
    noise_rot: NDArray[np.float64] | None = None
    if means and dof >= 3:
        cov_pos /= dof
        cov_rot /= dof
        noise_pos = np.sqrt(np.diag(cov_pos))
        noise_rot = np.rad2deg(np.sqrt(np.diag(cov_rot)))
    if noise_pos is None or noise_rot is None or np.any(noise_pos <= 0) or np.any(noise_rot <= 0):
        noise = FrameNoise(
            np.full(3, DEFAULT_NOISE_MM), np.full(3, DEFAULT_NOISE_DEG), estimated=False
        )
    else:
        noise = FrameNoise(noise_pos, noise_rot, True, cov_pos, cov_rot)
    return PoseMeans(
        index=np.asarray(select, dtype=np.int64),
        pose_id=tuple(poses.pose_id[i] for i in select),
        phase=tuple(poses.phase[i] for i in select),
        reference=reference[select],
        position_mm=mean_pos,
        rotation=rotation,
        n_valid=n_valid,
        n_total=n_total,
        noise=noise,
    )


# ----------------------------------------------------------------------------- result


@dataclass
class Calibration:
    """The calibrated frames: ``R_HA``, ``δ_AM``, ``R_AM`` and the lever arm ``δ_HN``."""

    method: str
    R_HA: Rotation
    delta_AM_mm: NDArray[np.float64]  # noqa: N815
    R_AM: Rotation
    delta_HN_mm: NDArray[np.float64]  # noqa: N815
    condition_number: float
    n_poses: dict[str, int]
    uncertainty: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    residuals: dict[str, Any] = field(default_factory=dict)
    noise: FrameNoise | None = None
    chi2_per_dof: float | None = None
    #: (12, 12) covariance of the parameters, in the order of :meth:`perturbed`.
    covariance: NDArray[np.float64] | None = None
    #: The pose-to-pose scatter (1 σ per axis) estimated as a variance component.
    pose_scatter_mm: float = 0.0
    pose_scatter_deg: float = 0.0

    def perturbed(self, dx: NDArray[np.float64]) -> Calibration:
        """A copy moved by ``dx`` (12): small rotations of ``R_HA`` (about H's axes, rad),
        ``δ_AM`` (mm), ``δ_HN`` (mm), small rotations of ``R_AM`` (about A's axes, rad).
        The parametrisation of :attr:`covariance`."""
        return Calibration(
            method=self.method,
            R_HA=Rotation.from_rotvec(dx[0:3]) * self.R_HA,
            delta_AM_mm=self.delta_AM_mm + dx[3:6],
            R_AM=Rotation.from_rotvec(dx[9:12]) * self.R_AM,
            delta_HN_mm=self.delta_HN_mm + dx[6:9],
            condition_number=self.condition_number,
            n_poses=self.n_poses,
        )

    @property
    def R_AH(self) -> Rotation:
        return self.R_HA.inv()

    @property
    def delta_BM_mm(self) -> NDArray[np.float64]:
        """``δ_BM = R_HA δ_AM`` (the corrected Eq. 3)."""
        return self.R_HA.apply(self.delta_AM_mm)

    @property
    def lever_arm_mm(self) -> float:
        return float(np.linalg.norm(self.delta_HN_mm))

    def to_phantom(
        self, position_mm: ArrayLike, rotation: Rotation
    ) -> tuple[NDArray[np.float64], Rotation]:
        """Measured pose of H' in H from tracker frames (notes §2.3)::

        R_HH' = R_HA R_AM' R_AM^T R_AH
        δ_HH' = R_HA (δ_AM' − δ_AM) − (R_HH' − I) δ_HN
        """
        R_HH = self.R_HA * rotation * self.R_AM.inv() * self.R_AH
        p = np.asarray(position_mm, dtype=float)
        d = self.R_HA.apply(p - self.delta_AM_mm) - (
            R_HH.apply(self.delta_HN_mm) - self.delta_HN_mm
        )
        return d, R_HH

    def predict(self, pose6_HH: ArrayLike) -> tuple[NDArray[np.float64], Rotation]:
        """Forward model: what the tracker should report with H' at ``pose6_HH``."""
        p = np.asarray(pose6_HH, dtype=float).reshape(-1, 6)
        R = Rotation.from_euler(EULER_SEQ, p[:, 3:], degrees=True)
        pos = self.delta_AM_mm + self.R_AH.apply(
            p[:, :3] + R.apply(self.delta_HN_mm) - self.delta_HN_mm
        )
        return pos, self.R_AH * R * self.R_HA * self.R_AM

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "R_HA": self.R_HA.as_matrix().tolist(),
            "delta_HN_mm": self.delta_HN_mm.tolist(),
            "delta_AM_mm": self.delta_AM_mm.tolist(),
            "R_AM": self.R_AM.as_matrix().tolist(),
            "delta_BM_mm": self.delta_BM_mm.tolist(),
            "lever_arm_mm": self.lever_arm_mm,
            "residuals": self.residuals,
            "uncertainty": {k: v.tolist() for k, v in self.uncertainty.items()},
            "condition_number": self.condition_number,
            "n_poses": dict(self.n_poses),
            "noise": self.noise.to_dict() if self.noise else None,
            "chi2_per_dof": self.chi2_per_dof,
            "pose_scatter_mm": self.pose_scatter_mm,
            "pose_scatter_deg": self.pose_scatter_deg,
            "covariance": None if self.covariance is None else self.covariance.tolist(),
        }


# ----------------------------------------------------------------------------- checks


def _kabsch(
    measured: NDArray[np.float64], intended: NDArray[np.float64], w: NDArray[np.float64]
) -> tuple[Rotation, float, float | None]:
    """Proper rotation ``C`` with ``measured ≈ C intended`` (both centred), its weighted RMS
    residual, and the RMS of the best *improper* fit (a reflection), when the points span
    three dimensions, to detect a handedness mismatch."""
    C, _ = Rotation.align_vectors(measured, intended, weights=w)
    ws = w / w.sum()
    rms = float(np.sqrt((ws * ((measured - C.apply(intended)) ** 2).sum(axis=1)).sum()))
    sv = np.linalg.svd(intended, compute_uv=False)
    improper: float | None = None
    if len(sv) == 3 and sv[2] > 1e-6 * sv[0]:
        C2, _ = Rotation.align_vectors(-measured, intended, weights=w)
        improper = float(np.sqrt((ws * ((measured + C2.apply(intended)) ** 2).sum(axis=1)).sum()))
    return C, rms, improper


def _check_handedness(
    rms: float, improper: float | None, what: str, unit: str, floor: float
) -> None:
    if improper is not None and rms > max(3.0 * improper, floor):
        raise CalibrationError(
            f"handedness mismatch in the {what}: the measured data are a mirror image of the "
            f"phantom's motion (a proper rotation fits with RMS {rms:.3g} {unit}, a "
            f"reflection with {improper:.3g} {unit}). Check the tracker's axis signs and "
            "order (an importer mapping with one axis flipped or two swapped)."
        )
    if rms > 10 * floor:
        raise CalibrationError(
            f"the {what} do not follow a rigid motion (RMS residual {rms:.3g} {unit} after "
            "the best rotation): check the tracker's axis mapping, units and the pose file"
        )


# ----------------------------------------------------------------------------- model
# The model, its whitening and its Jacobian are public: protocol design (app.core.design)
# builds the same Fisher information for poses that have not been measured yet.


@dataclass(frozen=True, eq=False)
class CalibrationModel:
    """Residuals of the forward model at the pose means, whitened by the pose-mean noise.

    Parameters ``x`` (12) perturb a base estimate: ``R_HA = exp(x[0:3]) R_HA0`` (H axes),
    ``δ_AM = x[3:6]``, ``δ_HN = x[6:9]``, ``R_AM = exp(x[9:12]) R_AM0`` (A axes).
    """

    R_HA0: Rotation
    R_AM0: Rotation
    delta: NDArray[np.float64]  # (m, 3) reference translations
    R_ref: Rotation  # (m,)
    pos: NDArray[np.float64]  # (m, 3)
    rot: Rotation  # (m,)
    Wp: NDArray[np.float64]  # (m, 3, 3) whitening (inverse Cholesky) of the position mean
    Wr: NDArray[np.float64]  # (m, 3, 3) same for orientation (radians)

    def unpack(
        self, x: NDArray[np.float64]
    ) -> tuple[Rotation, NDArray[np.float64], NDArray[np.float64], Rotation]:
        R_HA = Rotation.from_rotvec(x[0:3]) * self.R_HA0
        R_AM = Rotation.from_rotvec(x[9:12]) * self.R_AM0
        return R_HA, x[3:6], x[6:9], R_AM

    def raw(self, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Unwhitened residuals of every pose: position (m, 3) mm, orientation (m, 3) rad."""
        R_HA, d_AM, d_HN, R_AM = self.unpack(x)
        R_AH = R_HA.inv()
        pred = d_AM + R_AH.apply(self.delta + self.R_ref.apply(d_HN) - d_HN)
        pred_r = R_AH * self.R_ref * R_HA * R_AM
        return pred - self.pos, (self.rot * pred_r.inv()).as_rotvec()

    def residuals(
        self, x: NDArray[np.float64], sel: NDArray[np.bool_], parts: str = "pr"
    ) -> NDArray[np.float64]:
        """Whitened residuals of the selected poses. Plain matrix algebra (the rotations'
        matrices are cached), because the least-squares fit calls this a few hundred
        times; :meth:`raw` is the same model through ``Rotation``, and the tests hold
        the two together."""
        if not sel.any():
            return np.zeros(0)
        c = self._cache()
        R_HA = _expm(x[0:3]) @ c["R_HA0"]
        R_AM = _expm(x[9:12]) @ c["R_AM0"]
        R_AH = R_HA.T
        d_AM, d_HN = x[3:6], x[6:9]
        out = []
        Rr = c["R_ref"][sel]
        if "p" in parts:
            pred = d_AM + (self.delta[sel] + Rr @ d_HN - d_HN) @ R_AH.T
            e = pred - self.pos[sel]
            out.append(np.einsum("nij,nj->ni", self.Wp[sel], e).ravel())
        if "r" in parts:
            pred_r = R_AH @ Rr @ (R_HA @ R_AM)
            E = c["rot"][sel] @ np.swapaxes(pred_r, 1, 2)
            out.append(np.einsum("nij,nj->ni", self.Wr[sel], _logm(E)).ravel())
        return np.concatenate(out)

    def _cache(self) -> dict[str, NDArray[np.float64]]:
        c = self.__dict__.get("_matrices")
        if c is None:
            c = {
                "R_HA0": self.R_HA0.as_matrix(),
                "R_AM0": self.R_AM0.as_matrix(),
                "R_ref": self.R_ref.as_matrix().reshape(-1, 3, 3),
                "rot": self.rot.as_matrix().reshape(-1, 3, 3),
            }
            object.__setattr__(self, "_matrices", c)
        return c


def _expm(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    th = float(np.sqrt(v @ v))
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    if th < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K


def _logm(E: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation vectors (n, 3) of rotation matrices (n, 3, 3) well short of 180°: the
    residual rotations of a fit."""
    w = np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], 1)
    cos = np.clip((np.trace(E, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    th = np.arccos(cos)
    s = np.sin(th)
    f = np.where(s > 1e-8, th / np.where(s > 1e-8, 2 * s, 1.0), 0.5 + th**2 / 12)
    return w * f[:, None]


def whitening(
    cov_frame: NDArray[np.float64], n: NDArray[np.int64], floor: float
) -> NDArray[np.float64]:
    """Whitening matrices (m, 3, 3) of ``m`` pose means: the inverse Cholesky factors of
    ``cov_frame / n + floor² I`` (the mean of ``n`` frames, plus the pose scatter)."""
    cov = cov_frame[None, :, :] / n[:, None, None] + (floor**2) * np.eye(3)[None]
    cov = cov + 1e-30 * np.eye(3)[None]  # a noiseless simulation must still factor
    L = np.linalg.cholesky(cov)
    return np.linalg.inv(L)


def jacobian(fun: Any, x0: NDArray[np.float64], cols: slice, h: float) -> NDArray[np.float64]:
    """Central-difference Jacobian of ``fun`` over ``x0[cols]`` (12 parameters at most)."""
    idx = range(cols.start, cols.stop)
    J = []
    for k in idx:
        dx = np.zeros_like(x0)
        dx[k] = h
        J.append((fun(x0 + dx) - fun(x0 - dx)) / (2 * h))
    return np.column_stack(J)


def inverse_fisher(F: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse of a Fisher information; a direction the data do not determine gets a huge
    variance (not the zero a pseudo-inverse would give it)."""
    d = np.sqrt(np.clip(np.diag(F), 1e-300, None))
    Fs = F / np.outer(d, d)
    w, V = np.linalg.eigh(Fs)
    w_max = max(float(w.max()), 1e-300)
    inv_w = np.where(w > 1e-12 * w_max, 1.0 / np.maximum(w, 1e-300), 1e12 / w_max)
    return (V * inv_w) @ V.T / np.outer(d, d)


def _cov(
    J: NDArray[np.float64], r: NDArray[np.float64], inflate: bool = True
) -> tuple[NDArray[np.float64], float]:
    """Parameter covariance ``(JᵀJ)⁻¹`` and χ²/dof; with ``inflate``, scaled up by the
    reduced χ² when the data scatter more than the noise model says."""
    dof = max(len(r) - J.shape[1], 1)
    chi2 = float(r @ r) / dof
    cov = inverse_fisher(J.T @ J) * (max(1.0, chi2) if inflate else 1.0)
    return cov, chi2


def _scatter(e: NDArray[np.float64], S: NDArray[np.float64], dof: float) -> float:
    """Pose-to-pose scatter σ (isotropic, 1 σ per axis) as a variance component.

    ``e`` (m, 3) are raw residuals of the pose means, ``S`` (m, 3, 3) their covariance
    from the frame noise alone. σ² ≥ 0 solves ``Σ eᵢᵀ (Sᵢ + σ² I)⁻¹ eᵢ = dof`` (the
    residuals' χ² equals its degrees of freedom); it is 0 when the frame noise already
    explains the residuals. The left side falls monotonically with σ², so a bracketed
    root finder is exact.
    """
    if dof <= 0 or len(e) == 0:
        return 0.0
    w, V = np.linalg.eigh(S)
    proj = np.einsum("mij,mi->mj", V, e) ** 2  # (m, 3) residual along each eigenvector

    def g(s2: float) -> float:
        return float(np.sum(proj / (w + s2))) - dof

    if g(0.0) <= 0:
        return 0.0
    hi = max(float(np.sum(e**2)) / dof, 1e-30)
    while g(hi) > 0:
        hi *= 4
    return float(np.sqrt(brentq(g, 0.0, hi, xtol=1e-14 * hi + 1e-30, rtol=1e-10)))


def _sd(cov: NDArray[np.float64], sl: slice, deg: bool = False) -> NDArray[np.float64]:
    v = np.sqrt(np.clip(np.diag(cov)[sl], 0, None))
    return np.rad2deg(v) if deg else v


# ----------------------------------------------------------------------------- calibrate


def calibrate(
    poses: PoseTable,
    frames: FrameSet,
    method: str = "joint",
    reference: NDArray[np.float64] | None = None,
    frame_noise: Any = None,
    pose_floor_mm: float | None = None,
    pose_floor_deg: float | None = None,
) -> Calibration:
    """Calibrate from the calibration poses of a session.

    ``reference`` (n, 6) is the pose of H' in H taken as truth for every row of ``poses``
    (the intended poses by default; the achieved ones when the phantom measured them).
    ``frame_noise`` (a :class:`FrameNoise` or ``(position_mm, rotation_deg)``) overrides the
    noise estimated from the within-dwell scatter. The pose-to-pose scatter (the phantom's
    repeatability, and anything else that moves a pose mean but not its frames) is
    estimated from the residuals as a variance component, one for translation and one for
    rotation; ``pose_floor_*`` fixes it instead (0 for a perfect phantom).
    """
    if method not in METHODS:
        raise CalibrationError(f"unknown calibration method {method!r}; use one of {METHODS}")
    ref = poses.intended if reference is None else np.asarray(reference, dtype=float)
    t_sel = np.flatnonzero(poses.mask(CAL_T))
    r_sel = np.flatnonzero(poses.mask(CAL_R))
    select = np.concatenate([t_sel, r_sel])
    if len(t_sel) < MIN_TRANSLATION_POSES or len(r_sel) < MIN_ROTATION_POSES:
        raise CalibrationError(
            f"too few calibration poses: {len(t_sel)} translation and {len(r_sel)} rotation "
            f"(need at least {MIN_TRANSLATION_POSES} and {MIN_ROTATION_POSES})"
        )
    means = pose_means(poses, frames, select, ref)
    if means.rotation is None:
        raise CalibrationError(
            "no valid frame in any calibration pose (the tracker data are all NaN or invalid)"
        )
    noise = FrameNoise.coerce(frame_noise) or means.noise
    used = means.n_valid > 0
    is_t = np.array([p == CAL_T for p in means.phase])
    nt, nr = int((used & is_t).sum()), int((used & ~is_t).sum())
    if nt < MIN_TRANSLATION_POSES or nr < MIN_ROTATION_POSES:
        raise CalibrationError(
            f"too few calibration poses with valid frames: {nt} translation and {nr} rotation "
            f"(need at least {MIN_TRANSLATION_POSES} and {MIN_ROTATION_POSES})"
        )
    # Compact arrays over the used poses only.
    u = np.flatnonzero(used)
    delta = means.reference[u, :3]
    R_ref = Rotation.from_euler(EULER_SEQ, means.reference[u, 3:], degrees=True)
    pos = means.position_mm[u]
    rot = means.rotation  # already only the used poses, in order
    n = means.n_valid[u]
    ist = is_t[u]

    if method == "sequential":
        turn = np.rad2deg(R_ref[ist].magnitude())
        if turn.max() > SEQUENTIAL_MAX_TRANSLATION_ROTATION_DEG:
            k = int(np.flatnonzero(ist)[int(np.argmax(turn))])
            raise CalibrationError(
                f"the sequential method needs calibration-translation poses that do not "
                f"rotate, but {means.pose_id[u[k]]!r} rotates {turn.max():.3g}° (limit "
                f"{SEQUENTIAL_MAX_TRANSLATION_ROTATION_DEG:g}°); its Kabsch step would charge "
                "that rotation to the tracker. Use the joint method, which models it"
            )

    # --- sequential: R_AH by weighted Kabsch over the translation trajectory -------------
    w = n[ist].astype(float)
    dT, pT = delta[ist], pos[ist]
    d_bar = np.average(dT, axis=0, weights=w)
    p_bar = np.average(pT, axis=0, weights=w)
    sv = np.linalg.svd(dT - d_bar, compute_uv=False)
    if sv[1] <= 1e-6 * max(sv[0], 1e-12):
        raise CalibrationError(
            "the calibration translations are collinear (or all the same point): they cannot "
            "fix the orientation of the tracker; use a cube or plane of points"
        )
    R_AH, rms_t, improper_t = _kabsch(pT - p_bar, dT - d_bar, w)
    pos_floor = max(0.5, 5 * float(np.max(noise.position_mm)))
    _check_handedness(rms_t, improper_t, "calibration translations", "mm", pos_floor)
    R_HA = R_AH.inv()
    delta_AM = p_bar - R_AH.apply(d_bar)  # corrected Eq. (3): δ_BM = R_HA δ_AM
    # Each translation pose's own rotation (none in a protocol; a pose file may have one)
    # taken out before averaging: R_AM'_i = R_AH R_HH'_i R_HA R_AM.
    R_AM = ((R_AH * R_ref[ist] * R_HA).inv() * rot[ist]).mean(weights=w)

    # --- lever arm: stacked least squares over the rotation poses -------------------------
    R_rot = R_ref[~ist]
    axes = R_rot.as_rotvec()
    ang = np.linalg.norm(axes, axis=1)
    if np.any(ang < 1e-9):
        k = int(np.flatnonzero(~ist)[np.flatnonzero(ang < 1e-9)[0]])
        raise CalibrationError(f"calibration-rotation pose {means.pose_id[u[k]]!r} does not rotate")
    sv_axes = np.linalg.svd(axes / ang[:, None], compute_uv=False)
    if len(sv_axes) < 2 or sv_axes[1] < 1e-6 * sv_axes[0]:
        raise CalibrationError(
            "the calibration rotations span fewer than two axes, so the lever arm δ_HN along "
            "the rotation axis is undetermined ((R − I) is singular about its own axis); "
            "rotate about at least two of pitch, roll and yaw"
        )
    # Orientation handedness: each rotation pose's measured relative rotation, expressed as
    # a rotation vector in A, must be R_AH times the intended rotation vector.
    meas_rel = (rot[~ist] * R_AM.inv()).as_rotvec()
    _, rms_r, improper_r = _kabsch(meas_rel, axes, np.ones(len(axes)))
    rot_floor = np.deg2rad(max(0.5, 5 * float(np.max(noise.rotation_deg))))
    _check_handedness(
        np.rad2deg(rms_r),
        None if improper_r is None else np.rad2deg(improper_r),
        "calibration rotations",
        "deg",
        np.rad2deg(rot_floor),
    )
    # Rotation vectors are pseudovectors: a mirrored orientation mapping still fits *some*
    # proper rotation, but not the one the positions gave. Compare the two.
    # Compared pose by pose (not the two fitted rotations), so that rotations about nearly
    # one axis, which leave C_rot free about that axis, are not mistaken for a mirror.
    pred_rel = R_AH.apply(axes)
    rel = float(np.sqrt(np.sum((meas_rel - pred_rel) ** 2) / max(np.sum(axes**2), 1e-300)))
    disagree_deg = float(np.rad2deg(2 * np.arcsin(min(rel / 2, 1.0))))
    if disagree_deg > ORIENTATION_AGREEMENT_DEG:
        raise CalibrationError(
            "handedness mismatch in the calibration rotations: the measured orientations "
            f"turn about axes {disagree_deg:.1f}° away from those the positions imply (a "
            "flipped sign or swapped axes in the orientation mapping of the tracker or "
            "importer)"
        )
    A = (R_rot.as_matrix() - np.eye(3)[None]).reshape(-1, 3)
    b = (R_HA.apply(pos[~ist] - delta_AM) - delta[~ist]).reshape(-1)
    delta_HN, *_ = np.linalg.lstsq(A, b, rcond=None)
    cond = float(np.linalg.cond(A))

    cov_p, cov_r = noise.covariances()

    def make_model(sp_mm: float, sp_rad: float) -> CalibrationModel:
        return CalibrationModel(
            R_HA0=R_HA,
            R_AM0=R_AM,
            delta=delta,
            R_ref=R_ref,
            pos=pos,
            rot=rot,
            Wp=whitening(cov_p, n, sp_mm),
            Wr=whitening(cov_r, n, sp_rad),
        )

    fixed_mm = None if pose_floor_mm is None else float(pose_floor_mm)
    fixed_rad = None if pose_floor_deg is None else float(np.deg2rad(pose_floor_deg))
    x0 = np.concatenate([np.zeros(3), delta_AM, delta_HN, np.zeros(3)])
    everything = np.ones(len(u), dtype=bool)
    h = 1e-6
    # Residual degrees of freedom of each half (positions, orientations), sharing the 12
    # parameters equally: the variance components make each half's χ² equal to them.
    dof_half = 3 * len(u) - 6

    def scatter_at(model: CalibrationModel, x: NDArray[np.float64]) -> tuple[float, float]:
        e_p, e_r = model.raw(x)
        sp = (
            fixed_mm
            if fixed_mm is not None
            else _scatter(e_p, np.broadcast_to(cov_p, (len(n), 3, 3)) / n[:, None, None], dof_half)
        )
        sr = (
            fixed_rad
            if fixed_rad is not None
            else _scatter(e_r, np.broadcast_to(cov_r, (len(n), 3, 3)) / n[:, None, None], dof_half)
        )
        return sp, sr

    sp_mm, sp_rad = (fixed_mm or 0.0), (fixed_rad or 0.0)
    model = make_model(sp_mm, sp_rad)
    if method == "sequential":
        x = x0
        if fixed_mm is None or fixed_rad is None:
            sp_mm, sp_rad = scatter_at(model, x)
            model = make_model(sp_mm, sp_rad)
        chis = []
        full = np.zeros((12, 12))
        f: Callable[[NDArray[np.float64]], NDArray[np.float64]]
        f = lambda z: model.residuals(z, ist, "p")  # noqa: E731
        cov, c = _cov(jacobian(f, x, slice(0, 6), h), f(x))
        chis.append(c)
        full[0:6, 0:6] = cov
        f = lambda z: model.residuals(z, ~ist, "p")  # noqa: E731
        cov, c = _cov(jacobian(f, x, slice(6, 9), h), f(x))
        chis.append(c)
        full[6:9, 6:9] = cov
        f = lambda z: model.residuals(z, ist, "r")  # noqa: E731
        cov, c = _cov(jacobian(f, x, slice(9, 12), h), f(x))
        chis.append(c)
        full[9:12, 9:12] = cov
        # Blocks only: each sub-problem's own uncertainty, their correlations ignored.
        cov = full
        chi2 = float(np.mean(chis))
    else:
        x = x0
        if fixed_mm is None or fixed_rad is None:
            # A first guess of the components at the sequential solution saves a round.
            sp_mm, sp_rad = scatter_at(model, x)
            model = make_model(sp_mm, sp_rad)
        # Alternate the fit and the variance components (they only reweight poses against
        # each other, so two or three rounds agree to 5 %).
        for _ in range(4):
            sol = least_squares(
                lambda z, m=model: m.residuals(z, everything), x, method="lm", x_scale="jac"
            )
            x = sol.x
            if fixed_mm is not None and fixed_rad is not None:
                break
            new_mm, new_rad = scatter_at(model, x)
            done = abs(new_mm - sp_mm) <= 0.05 * max(new_mm, 1e-6) and abs(
                new_rad - sp_rad
            ) <= 0.05 * max(new_rad, 1e-8)
            if done:
                break
            sp_mm, sp_rad = new_mm, new_rad
            model = make_model(sp_mm, sp_rad)
        r = model.residuals(x, everything)
        J = sol.jac
        # The variance components already bring χ²/dof to 1 where the data say so, so
        # the covariance is not inflated again (and not shrunk when χ² comes out below 1).
        cov, chi2 = _cov(J, r, inflate=False)
    unc = {
        "R_HA_deg": _sd(cov, slice(0, 3), deg=True),
        "delta_AM_mm": _sd(cov, slice(3, 6)),
        "delta_HN_mm": _sd(cov, slice(6, 9)),
        "R_AM_deg": _sd(cov, slice(9, 12), deg=True),
    }
    R_HA_f, delta_AM_f, delta_HN_f, R_AM_f = model.unpack(x)
    cal = Calibration(
        method=method,
        R_HA=R_HA_f,
        delta_AM_mm=np.asarray(delta_AM_f, dtype=float).copy(),
        R_AM=R_AM_f,
        delta_HN_mm=np.asarray(delta_HN_f, dtype=float).copy(),
        condition_number=cond,
        n_poses={CAL_T: nt, CAL_R: nr},
        uncertainty={k: np.asarray(v) for k, v in unc.items()},
        noise=noise,
        chi2_per_dof=chi2,
        covariance=cov,
        pose_scatter_mm=float(sp_mm),
        pose_scatter_deg=float(np.rad2deg(sp_rad)),
    )
    cal.residuals = _residuals(cal, means, u)
    return cal


def _residuals(cal: Calibration, means: PoseMeans, used: NDArray[np.int64]) -> dict[str, Any]:
    """Per calibration pose: measured (calibrated) minus reference pose, six axes."""
    err = np.full((len(means.pose_id), 6), np.nan)
    if means.rotation is None:  # calibrate() refuses this case before getting here
        raise CalibrationError("no valid frame in any calibration pose")
    d, R = cal.to_phantom(means.position_mm[used], means.rotation)
    ref = means.reference[used]
    # Room-frame error rotation, as in the evaluation.
    R_err = R * Rotation.from_euler(EULER_SEQ, ref[:, 3:], degrees=True).inv()
    err[used, :3] = d - ref[:, :3]
    err[used, 3:] = R_err.as_euler(EULER_SEQ, degrees=True)
    t_norm = np.linalg.norm(err[used, :3], axis=1)
    r_mag = np.rad2deg(R_err.magnitude())
    is_used = means.n_valid > 0
    entries = []
    for i, pid in enumerate(means.pose_id):
        e: dict[str, Any] = {"pose_id": pid, "phase": means.phase[i]}
        e.update(pose6_dict(err[i]) if is_used[i] else {k: None for k in AXES})
        e["n_frames"] = int(means.n_valid[i])
        e["used"] = bool(is_used[i])
        entries.append(e)
    return {
        "translation_rms_mm": float(np.sqrt(np.mean(t_norm**2))),
        "translation_max_mm": float(np.max(t_norm)),
        "rotation_rms_deg": float(np.sqrt(np.mean(r_mag**2))),
        "rotation_max_deg": float(np.max(r_mag)),
        "poses": entries,
    }


def cramer_rao_bound(
    reference: ArrayLike,
    phases: tuple[str, ...] | list[str],
    n_frames: ArrayLike,
    noise: FrameNoise,
    R_HA: Rotation,
    delta_AM_mm: ArrayLike,
    delta_HN_mm: ArrayLike,
    R_AM: Rotation,
) -> dict[str, float]:
    """Cramér–Rao bound of the calibration for white frame noise, at a known truth.

    The Fisher information of the joint model (positions and orientations of every
    calibration pose, ``n_frames`` frames each, no phantom error) is ``JᵀJ`` of the whitened
    residuals; its inverse bounds the covariance of any unbiased estimator. Returns the RMS
    norms ``sqrt(trace)``: ``R_HA_deg``, ``delta_HN_mm``, ``delta_AM_mm``, ``R_AM_deg``.
    """
    ref = np.asarray(reference, dtype=float).reshape(-1, 6)
    keep = np.array([p in (CAL_T, CAL_R) for p in phases])
    ref = ref[keep]
    n = np.asarray(n_frames, dtype=np.int64)[keep]
    R_ref = Rotation.from_euler(EULER_SEQ, ref[:, 3:], degrees=True)
    d_AM = np.asarray(delta_AM_mm, dtype=float)
    d_HN = np.asarray(delta_HN_mm, dtype=float)
    R_AH = R_HA.inv()
    pos = d_AM + R_AH.apply(ref[:, :3] + R_ref.apply(d_HN) - d_HN)
    rot = R_AH * R_ref * R_HA * R_AM
    model = CalibrationModel(
        R_HA0=R_HA,
        R_AM0=R_AM,
        delta=ref[:, :3],
        R_ref=R_ref,
        pos=pos,
        rot=rot,
        Wp=whitening(np.diag(noise.position_mm**2), n, 0.0),
        Wr=whitening(np.diag(np.deg2rad(noise.rotation_deg) ** 2), n, 0.0),
    )
    x = np.concatenate([np.zeros(3), d_AM, d_HN, np.zeros(3)])
    everything = np.ones(len(ref), dtype=bool)
    J = jacobian(lambda z: model.residuals(z, everything), x, slice(0, 12), 1e-6)
    cov = np.linalg.inv(J.T @ J)

    def norm(sl: slice, deg: bool = False) -> float:
        v = float(np.sqrt(np.trace(cov[sl, sl])))
        return float(np.rad2deg(v)) if deg else v

    return {
        "R_HA_deg": norm(slice(0, 3), True),
        "delta_AM_mm": norm(slice(3, 6)),
        "delta_HN_mm": norm(slice(6, 9)),
        "R_AM_deg": norm(slice(9, 12), True),
    }
