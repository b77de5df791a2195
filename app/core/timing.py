"""Time alignment of a tracker's clock to the phantom's, by cross-correlating motion.

A tracker's timestamps run on its own clock. The dwell windows of a :class:`PoseTable`
are on the tracker clock only if the two were synchronised; for an offline recording they
often are not. :func:`estimate_time_offset` finds the offset ``offset_s`` such that
``frames.shifted(offset_s)`` is on the poses' clock.

Both sides are reduced to a **motion profile** that does not depend on the unknown
extrinsics (the tracker's frame A and the marker's mounting):

* measured: the speed of the marker, ``|dδ_AM'/dt| + w·|ω|`` (mm/s plus a weight in mm
  per degree times the angular speed in deg/s), from the valid frames resampled on a
  uniform grid and smoothed. Speeds and rotation angles are invariant under the unknown
  rigid transforms, so no calibration is needed first;
* intended: the phantom leaves pose ``k−1`` when its dwell ends (``t_end``) and moves to
  pose ``k``. Each move is a box starting at ``t_end[k−1]`` whose area is the size of the
  step, ``|Δt| + w·|Δθ|``; the move's duration is unknown, so it is fitted (a small grid of
  durations, each a matched filter) together with the offset.

The profiles are correlated with ``scipy.signal.correlate`` (FFT) over lags within
``±max_offset_s``; the peak is refined to sub-sample precision by a parabola through the
three samples around it. Because the steps differ in size, the correlation has one clear
peak rather than a comb at multiples of the dwell period; ``second_correlation`` (the best
value more than half a pose period away from the peak) says how clear it is.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import uniform_filter1d
from scipy.optimize import minimize_scalar
from scipy.signal import correlate, correlation_lags
from scipy.spatial.transform import Rotation

from app.core.data import FrameSet, PoseTable
from app.core.transforms import rotation_from_angles_deg

#: mm of motion that one degree of rotation counts as: a marker ~57 mm from the axis.
ROTATION_WEIGHT_MM_PER_DEG = 1.0
MIN_CORRELATION = 0.3
MAX_SECOND_RATIO = 0.95


class TimeAlignmentError(ValueError):
    """The data cannot determine a time offset (too few frames, no motion, no steps)."""


@dataclass(frozen=True)
class TimeOffset:
    """The clock offset found: add ``offset_s`` to the frames' times to reach the poses'."""

    offset_s: float
    correlation: float  # normalised cross-correlation at the peak (1 = perfect match)
    second_correlation: float  # best value at least half a pose period from the peak
    move_s: float  # fitted duration of a phantom move
    grid_dt_s: float
    n_frames_used: int
    max_offset_s: float

    @property
    def reliable(self) -> bool:
        """A clear, strong peak: correlation ≥ 0.3 and the runner-up below 95 % of it."""
        return (
            self.correlation >= MIN_CORRELATION
            and self.second_correlation < MAX_SECOND_RATIO * self.correlation
        )

    def to_dict(self) -> dict[str, float | int | bool]:
        d: dict[str, float | int | bool] = dict(asdict(self))
        d["reliable"] = self.reliable
        return d


def _grid_dt(t: NDArray[np.float64]) -> float:
    step = np.diff(t)
    step = step[step > 0]
    period = float(np.median(step)) if len(step) else 0.05
    return float(np.clip(period, 0.01, 0.1))


def measured_speed_profile(
    frames: FrameSet, dt_s: float, smooth_s: float, weight_mm_per_deg: float
) -> tuple[float, NDArray[np.float64], int]:
    """(start time, speed samples on the grid, frames used) of the valid frames."""
    ok = (
        frames.valid & np.isfinite(frames.position_mm).all(1) & np.isfinite(frames.quat_wxyz).all(1)
    )
    t = frames.t_s[ok]
    if len(t) < 10:
        raise TimeAlignmentError(f"only {len(t)} valid frames: too few to align clocks")
    order = np.argsort(t, kind="stable")
    t = t[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t = t[keep]
    pos = frames.position_mm[ok][order][keep]
    rot = Rotation.from_quat(frames.quat_wxyz[ok][order][keep][:, [1, 2, 3, 0]])
    # Rotation relative to the first frame, in the marker's own frame: its angle and rate
    # do not depend on the unknown extrinsics.
    rel_deg = np.degrees((rot[0].inv() * rot).as_rotvec())
    grid = t[0] + np.arange(int(np.floor((t[-1] - t[0]) / dt_s)) + 1) * dt_s
    series = np.column_stack(
        [np.interp(grid, t, pos[:, k]) for k in range(3)]
        + [np.interp(grid, t, rel_deg[:, k]) for k in range(3)]
    )
    width = max(1, round(smooth_s / dt_s))
    series = uniform_filter1d(series, size=width, axis=0, mode="nearest")
    vel = np.gradient(series, dt_s, axis=0)
    speed = np.linalg.norm(vel[:, :3], axis=1) + weight_mm_per_deg * np.linalg.norm(
        vel[:, 3:], axis=1
    )
    return float(grid[0]), speed, len(t)


def _step_sizes(poses: PoseTable, weight_mm_per_deg: float) -> NDArray[np.float64]:
    """Size of each move k−1 → k (k ≥ 1): translation plus weighted rotation angle."""
    p = poses.achieved if poses.achieved is not None else poses.intended
    p = np.where(np.isfinite(p), p, poses.intended)
    dt = np.linalg.norm(np.diff(p[:, :3], axis=0), axis=1)
    r = rotation_from_angles_deg(p[:, 3:])
    dtheta = np.degrees((r[:-1].inv() * r[1:]).magnitude())
    return dt + weight_mm_per_deg * dtheta


def intended_profile(
    poses: PoseTable,
    t0_s: float,
    n: int,
    dt_s: float,
    move_s: float,
    steps: NDArray[np.float64],
    smooth_s: float,
) -> NDArray[np.float64]:
    """Boxes of area ``steps`` starting at each ``t_end[k−1]``, lasting ``move_s`` (≤ gap)."""
    start = poses.t_end_s[:-1]
    gap = np.maximum(poses.t_start_s[1:] - start, dt_s)
    dur = np.minimum(move_s, gap)
    # Each sample is the average over its own interval [t_i − dt/2, t_i + dt/2], so that
    # an edge between samples is split between them and the profile has no half-sample bias.
    height = steps / dur
    edges = np.zeros(n + 2)
    for pos_s, h in ((start, height), (start + dur, -height)):
        u = (pos_s - t0_s) / dt_s
        j = np.ceil(u - 0.5)
        w = j + 0.5 - u  # in (0, 1]: the share of sample j after the edge
        j = j.astype(int)
        inside = (j >= 0) & (j <= n)
        np.add.at(edges, j[inside], h[inside] * w[inside])
        np.add.at(edges, j[inside] + 1, h[inside] * (1 - w[inside]))
    sig = np.cumsum(edges)[:n]
    width = max(1, round(smooth_s / dt_s))
    return uniform_filter1d(sig, size=width, mode="nearest")


def estimate_time_offset(
    poses: PoseTable,
    frames: FrameSet,
    max_offset_s: float = 30.0,
    *,
    grid_dt_s: float | None = None,
    smooth_s: float = 0.5,
    weight_mm_per_deg: float = ROTATION_WEIGHT_MM_PER_DEG,
) -> TimeOffset:
    """Offset (s) to add to ``frames.t_s`` so that the measured motion matches the poses.

    Raises :class:`TimeAlignmentError` when the data cannot determine it. Check
    :attr:`TimeOffset.reliable` before trusting the result blindly.
    """
    if not max_offset_s > 0:
        raise ValueError("max_offset_s must be positive")
    if len(poses) < 3:
        raise TimeAlignmentError("need at least three poses to align clocks")
    steps = _step_sizes(poses, weight_mm_per_deg)
    if not (steps > 1e-6).any():
        raise TimeAlignmentError("the poses never move: nothing to align")
    dt = grid_dt_s if grid_dt_s is not None else _grid_dt(frames.t_s)
    tb, measured, n_used = measured_speed_profile(frames, dt, smooth_s, weight_mm_per_deg)
    mb = measured - measured.mean()
    norm_b = float(np.linalg.norm(mb))
    if norm_b == 0:
        raise TimeAlignmentError("the frames show no motion at all")

    # Intended profile on its own grid, wide enough for every lag within ±max_offset_s.
    ta = float(poses.t_end_s[0]) - 1.0
    n_a = int(np.ceil((poses.t_end_s.max() + 1.0 - ta) / dt)) + 1
    gaps = poses.t_start_s[1:] - poses.t_end_s[:-1]
    max_move = max(float(np.median(gaps)), 2 * dt)
    move_grid = np.unique(np.geomspace(max(2 * dt, 0.1), max_move, 8))

    lags = correlation_lags(n_a, len(mb), mode="full")
    offsets = ta - tb + lags * dt
    inside = np.abs(offsets) <= max_offset_s
    if not inside.any():
        raise TimeAlignmentError("the frames and poses do not overlap within max_offset_s")

    def score(move_s: float) -> tuple[float, float, float, NDArray[np.float64]]:
        """(refined peak value, move_s, refined peak index, correlation) of one filter."""
        a = intended_profile(poses, ta, n_a, dt, move_s, steps, smooth_s)
        ma = a - a.mean()
        c = correlate(ma, mb, mode="full", method="fft") / (np.linalg.norm(ma) * norm_b)
        c = np.where(inside, c, -np.inf)
        k = int(np.argmax(c))
        peak, frac = float(c[k]), 0.0
        if 0 < k < len(c) - 1 and np.isfinite(c[k - 1]) and np.isfinite(c[k + 1]):
            denom = c[k - 1] - 2 * c[k] + c[k + 1]
            if denom < 0:
                frac = float(np.clip(0.5 * (c[k - 1] - c[k + 1]) / denom, -0.5, 0.5))
                peak = float(c[k] - 0.25 * (c[k - 1] - c[k + 1]) * frac)
        return peak, move_s, k + frac, c

    # The move duration: a coarse geometric grid, then a bounded 1-D search around the
    # best. Each candidate is one matched filter (one FFT). It matters: the filter locks
    # onto the centre of each move, so a wrong duration biases the offset by half the error.
    lo = max(2 * dt, 0.1)
    ratio = (max_move / lo) ** (1 / 7) if max_move > lo else 1.0
    coarse = max((score(float(m)) for m in move_grid), key=lambda r: r[0])
    fit = minimize_scalar(
        lambda m: -score(float(m))[0],
        bounds=(max(coarse[1] / ratio, dt), min(coarse[1] * ratio, max_move) + 1e-9),
        method="bounded",
        options={"xatol": 1e-3},
    )
    best = max([coarse, score(float(fit.x))], key=lambda r: r[0])
    peak, move_s, kf, c = best
    offset = ta - tb + float(np.interp(kf, np.arange(len(lags)), lags)) * dt

    period = float(np.median(poses.t_end_s[1:] - poses.t_end_s[:-1]))
    far = np.abs(np.arange(len(c)) - kf) * dt > 0.5 * period
    second = float(np.max(c[far & np.isfinite(c)])) if (far & np.isfinite(c)).any() else -1.0
    return TimeOffset(
        offset_s=float(offset),
        correlation=peak,
        second_correlation=second,
        move_s=move_s,
        grid_dt_s=dt,
        n_frames_used=n_used,
        max_offset_s=float(max_offset_s),
    )
