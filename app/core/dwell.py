"""Adaptive dwell: end a pose's dwell once its mean is known well enough.

A fixed dwell (the seed's 15 s) is a guess. The tracker's own scatter says when the
standard error of a pose's mean has reached a target: a small fraction of the tolerance
profile's per-axis limits, part of the protocol (:class:`AdaptiveDwell`). This module is
the pure decision; the trajectory runner asks it at every check during a dwell.

The standard error must hold **on every axis** of the phantom, but during a run the
tracker's axes are not yet related to the phantom's (the calibration comes later). So it
is taken along the worst direction: ``sqrt(λ_max(Σ) / n_eff)`` of the position and of the
rotation-vector covariance of the frames so far, which bounds the standard error along any
axis, whatever the rotation between the two frames. ``n_eff`` corrects for correlated
frames (lag-1 autocorrelation ρ, ``n (1 − ρ) / (1 + ρ)``, ρ clipped to [0, 0.9]).

A dwell ends, checked in this order:

* ``target``: at least ``min_frames`` valid frames, at least ``min_dwell_s`` elapsed (so
  settling and slow drifts still show in the window) and both standard errors at or below
  their targets;
* ``lost_tracking``: at least ``min_dwell_s`` elapsed and no valid frame for
  ``lost_after_s``;
* ``max_dwell``: ``max_dwell_s`` elapsed.

A protocol without adaptive dwell ends every dwell ``fixed``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from app.core.jsonsafe import check_fields

#: Why a dwell ended.
DWELL_END_REASONS: tuple[str, ...] = ("target", "max_dwell", "lost_tracking", "fixed")
#: Default target: this share of the profile's per-axis tolerance, as a standard error.
DEFAULT_TARGET_FRACTION = 0.025
MAX_RHO = 0.9


class DwellError(ValueError):
    """An adaptive-dwell definition that cannot be used."""


@dataclass(frozen=True)
class AdaptiveDwell:
    """The adaptive-dwell part of a protocol.

    ``target_se_mm`` / ``target_se_deg``, when given, are absolute targets; otherwise each
    is ``target_fraction`` × the profile's per-axis tolerance (:meth:`targets`).
    """

    target_fraction: float = DEFAULT_TARGET_FRACTION
    target_se_mm: float | None = None
    target_se_deg: float | None = None
    min_frames: int = 10
    min_dwell_s: float = 2.0
    max_dwell_s: float = 15.0
    lost_after_s: float = 2.0

    def __post_init__(self) -> None:
        def pos(name: str, hi: float) -> None:
            v = getattr(self, name)
            if v is None:
                return
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise DwellError(f"adaptive dwell: {name} must be a finite number, got {v!r}")
            if not 0 < v <= hi:
                raise DwellError(f"adaptive dwell: {name} must be in (0, {hi:g}], got {v!r}")

        pos("target_fraction", 1.0)
        pos("target_se_mm", 10.0)
        pos("target_se_deg", 10.0)
        pos("min_dwell_s", 600.0)
        pos("max_dwell_s", 600.0)
        pos("lost_after_s", 600.0)
        mf = self.min_frames
        if isinstance(mf, bool) or not isinstance(mf, int) or not 2 <= mf <= 100_000:
            raise DwellError(
                f"adaptive dwell: min_frames must be an integer in [2, 100000], got {mf!r}"
            )
        if self.min_dwell_s > self.max_dwell_s:
            raise DwellError("adaptive dwell: min_dwell_s must not exceed max_dwell_s")

    def targets(
        self, translation_tolerance_mm: float, rotation_tolerance_deg: float
    ) -> tuple[float, float]:
        """(mm, degrees) standard-error targets for a profile with these tolerances."""
        mm = self.target_se_mm or self.target_fraction * translation_tolerance_mm
        deg = self.target_se_deg or self.target_fraction * rotation_tolerance_deg
        return float(mm), float(deg)

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if v is not None}

    @classmethod
    def from_dict(cls, data: Any) -> AdaptiveDwell:
        not_object = "adaptive dwell must be an object"
        fields = cls.__dataclass_fields__
        kw = dict(check_fields(data, fields, "adaptive dwell", DwellError, not_object))
        for k, v in kw.items():  # ints are fine where floats are meant (JSON has one number)
            if k != "min_frames" and isinstance(v, int) and not isinstance(v, bool):
                kw[k] = float(v)
        return cls(**kw)


@dataclass(frozen=True)
class DwellState:
    """What the frames of a dwell so far say."""

    elapsed_s: float
    n_valid: int
    n_eff: float
    se_mm: float  # worst-direction standard error of the mean position
    se_deg: float  # ... of the mean orientation
    since_valid_s: float  # time since the last valid frame (or the dwell's start)


def _lag1(x: NDArray[np.float64]) -> float:
    """Mean lag-1 autocorrelation over the columns of ``x`` (n, k)."""
    d = x - x.mean(axis=0)
    den = np.sum(d * d, axis=0)
    ok = den > len(x) * 1e-18  # a column that does not vary (SD below 1e-9) says nothing
    if not ok.any() or len(x) < 3:
        return 0.0
    num = np.sum(d[1:] * d[:-1], axis=0)
    return float(np.mean(num[ok] / den[ok]))


def dwell_state(
    t_s: NDArray[np.float64],
    position_mm: NDArray[np.float64],
    quat_wxyz: NDArray[np.float64],
    valid: NDArray[np.bool_],
    t_start_s: float,
    now_s: float,
) -> DwellState:
    """The state of a dwell that began at ``t_start_s``, from the frames with
    ``t_start_s ≤ t ≤ now_s`` (others are ignored)."""
    t = np.asarray(t_s, dtype=float)
    inside = (t >= t_start_s) & (t <= now_s)
    pos = np.asarray(position_mm, dtype=float)
    quat = np.asarray(quat_wxyz, dtype=float)
    ok = inside & np.asarray(valid, dtype=bool)
    ok &= np.isfinite(pos).all(axis=1) & np.isfinite(quat).all(axis=1)
    n = int(ok.sum())
    elapsed = float(now_s - t_start_s)
    last = float(t[ok].max()) if n else float(t_start_s)
    since = float(now_s - last)
    if n < 2:
        return DwellState(elapsed, n, float(n), math.inf, math.inf, since)
    p = pos[ok]
    r = Rotation.from_quat(quat[ok], scalar_first=True)
    rv = np.degrees((r * r[0].inv()).as_rotvec())  # small angles about the first frame
    rho = float(np.clip(_lag1(np.column_stack([p, rv])), 0.0, MAX_RHO))
    n_eff = n * (1.0 - rho) / (1.0 + rho)
    lam_p = float(np.linalg.eigvalsh(np.cov(p, rowvar=False))[-1])
    lam_r = float(np.linalg.eigvalsh(np.cov(rv, rowvar=False))[-1])
    se_mm = math.sqrt(max(lam_p, 0.0) / n_eff)
    se_deg = math.sqrt(max(lam_r, 0.0) / n_eff)
    return DwellState(elapsed, n, n_eff, se_mm, se_deg, since)


def dwell_decision(
    state: DwellState, policy: AdaptiveDwell, target_mm: float, target_deg: float
) -> str | None:
    """Why the dwell ends now (one of :data:`DWELL_END_REASONS`), or None to go on."""
    settled_long_enough = state.elapsed_s >= policy.min_dwell_s
    if (
        settled_long_enough
        and state.n_valid >= policy.min_frames
        and state.se_mm <= target_mm
        and state.se_deg <= target_deg
    ):
        return "target"
    if settled_long_enough and state.since_valid_s >= policy.lost_after_s:
        return "lost_tracking"
    if state.elapsed_s >= policy.max_dwell_s:
        return "max_dwell"
    return None
