"""The clock-offset estimator as it was before it correlated only over the moves.

A frozen copy of the straightforward version: the intended profile on the whole session's
grid and one full-length FFT per candidate. ``tests/core/test_timing_segments.py`` checks
that :func:`app.core.timing.estimate_time_offset` agrees with it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.fft import next_fast_len
from scipy.ndimage import uniform_filter1d
from scipy.optimize import minimize_scalar

from app.core.data import FrameSet, PoseTable
from app.core.timing import (
    ALPHAS,
    FLOORS,
    MOVES_MARGIN,
    ROTATION_WEIGHT_MM_PER_DEG,
    SHAPE_MARGIN,
    SHAPES,
    TimeAlignmentError,
    TimeOffset,
    _grid_dt,
    _step_sizes,
    measured_speed_profile,
)


def intended_profile(
    poses: PoseTable,
    t0_s: float,
    n: int,
    dt_s: float,
    move_s: float,
    steps: NDArray[np.float64],
    smooth_s: float,
    alpha: float = 0.0,
    shape: str = "box",
    floor: float = 0.0,
    moves: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> NDArray[np.float64]:
    """The expected speed: one pulse of area ``steps[k]`` per move, starting at each
    ``t_end[k−1]`` and lasting ``move_s·max((1 − α) + α·step/largest step, floor)`` (at
    least two samples, at most the gap to the next dwell), with the speed profile
    ``shape``. ``α`` and ``floor`` describe a velocity-limited platform whose short moves
    still take a minimum time (acceleration and settling).

    Each sample is the average over its own interval ``[t_i − dt/2, t_i + dt/2]`` (the
    pulse's cumulative share at the two ends), so an edge between samples is split between
    them and the profile has no half-sample bias.

    With ``moves`` (a runner's per-pose move start and settled times, see
    :meth:`PoseTable.move_times`) each pulse is centred on its own recorded move, and
    ``move_s`` is the pulse's width as a share of that move's duration: the width absorbs
    the difference between the assumed and the real speed profile without moving the
    centre, so the phantom's response time is never mistaken for a clock offset. (Without
    them, a box anchored at the dwell's end and fitted narrower than a smooth move puts its
    centre early: on a runner's recording, where a hexapod's move lasts as long as its
    longest strut stroke, that read as a consistent −0.21 s.)
    """
    start = poses.t_end_s[:-1]
    gap = np.maximum(poses.t_start_s[1:] - start, dt_s)
    if moves is not None:
        t_go, t_done = moves[0][1:], moves[1][1:]
        dur = np.clip(move_s * (t_done - t_go), 2 * dt_s, None)
        start = 0.5 * (t_go + t_done) - 0.5 * dur
        gap = dur
        raw = dur
    else:
        share = (1.0 - alpha) + alpha * steps / max(float(steps.max()), 1e-12)
        raw = move_s * np.maximum(share, floor)
    dur = np.minimum(np.clip(raw, 2 * dt_s, None), gap)
    cdf = SHAPES[shape]
    L = int(np.ceil(float(dur.max()) / dt_s)) + 2
    j0 = np.floor((start - t0_s) / dt_s + 0.5).astype(np.int64)
    J = j0[:, None] + np.arange(L)[None, :]
    lo_t = t0_s + (J - 0.5) * dt_s
    tau_lo = np.clip((lo_t - start[:, None]) / dur[:, None], 0.0, 1.0)
    tau_hi = np.clip((lo_t + dt_s - start[:, None]) / dur[:, None], 0.0, 1.0)
    w = steps[:, None] * (cdf(tau_hi) - cdf(tau_lo)) / dt_s
    inside = (J >= 0) & (n > J)
    sig = np.bincount(J[inside], weights=w[inside], minlength=n)[:n]
    width = max(1, round(smooth_s / dt_s))
    return uniform_filter1d(sig, size=width, mode="nearest")


def estimate_time_offset_reference(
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

    When the pose table carries a runner's recorded moves, the pulses are centred on them
    (see :func:`intended_profile`), unless pulses starting at each dwell's end fit clearly
    better (by :data:`MOVES_MARGIN` in correlation): a tracker that only sees the
    phantom's read-back when it is read shows every move as a step at the read, not where
    the platform moved.
    """
    kw: dict[str, Any] = dict(
        grid_dt_s=grid_dt_s, smooth_s=smooth_s, weight_mm_per_deg=weight_mm_per_deg
    )
    moves = poses.move_times()
    if moves is None:
        return _estimate(poses, frames, max_offset_s, None, **kw)
    centred = _estimate(poses, frames, max_offset_s, moves, **kw)
    free = _estimate(poses, frames, max_offset_s, None, **kw)
    return free if free.correlation > centred.correlation + MOVES_MARGIN else centred


def _estimate(
    poses: PoseTable,
    frames: FrameSet,
    max_offset_s: float,
    moves: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
    *,
    grid_dt_s: float | None,
    smooth_s: float,
    weight_mm_per_deg: float,
) -> TimeOffset:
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
    norm_b = float(np.sqrt(np.sum(mb * mb)))
    if norm_b == 0:
        raise TimeAlignmentError("the frames show no motion at all")

    # Intended profile on its own grid, wide enough for every lag within ±max_offset_s.
    ta = float(poses.t_end_s[0]) - 1.0
    n_a = int(np.ceil((poses.t_end_s.max() + 1.0 - ta) / dt)) + 1
    gaps = poses.t_start_s[1:] - poses.t_end_s[:-1]
    max_move = max(float(np.median(gaps)), 2 * dt)
    move_grid = np.unique(np.geomspace(max(2 * dt, 0.1), max_move, 8))

    # A runner's recorded moves: the pulses' centres are known, only their width (a share
    # of each move) is fitted.
    if moves is not None:
        move_grid = np.geomspace(0.2, 1.0, 8)
        max_move = 1.0

    lags = np.arange(1 - len(mb), n_a)  # scipy.signal.correlation_lags(n_a, len(mb), "full")
    offsets = ta - tb + lags * dt
    inside = np.abs(offsets) <= max_offset_s
    if not inside.any():
        raise TimeAlignmentError("the frames and poses do not overlap within max_offset_s")

    # The measured profile's spectrum once; each filter then costs one rfft and one irfft
    # (``correlate(a, b) = convolve(a, b[::-1])``, the lags of ``correlation_lags``).
    # Only the lags inside ±max_offset_s are used, so the circular convolution need not be
    # padded to the full length: it is exact at output k when nfft ≥ n_a + n_b − 1 − k
    # (no wrapped term) and k < nfft, which for a ±30 s window halves the transforms.
    n_full = n_a + len(mb) - 1
    k_in = np.flatnonzero(inside)
    k0, k1 = int(k_in[0]), int(k_in[-1])
    nfft = next_fast_len(max(n_full - k0, k1 + 1), real=True)
    spec_b = np.fft.rfft(mb[::-1], nfft)

    def score(
        move_s: float, alpha: float = 0.0, shape: str = "box", floor: float = 0.0
    ) -> tuple[float, float, float, NDArray[np.float64], tuple[float, str, float]]:
        """(refined peak value, move_s, refined peak index, correlation, (α, shape, floor))."""
        a = intended_profile(
            poses, ta, n_a, dt, move_s, steps, smooth_s, alpha, shape, floor, moves=moves
        )
        ma = a - a.mean()
        norm_a = float(np.sqrt(np.sum(ma * ma)))
        c = np.full(n_full, -np.inf)
        window = np.fft.irfft(np.fft.rfft(ma, nfft) * spec_b, nfft)[k0 : k1 + 1]
        c[k0 : k1 + 1] = window / (norm_a * norm_b)
        k = int(np.argmax(c))
        peak, frac = float(c[k]), 0.0
        if 0 < k < len(c) - 1 and np.isfinite(c[k - 1]) and np.isfinite(c[k + 1]):
            denom = c[k - 1] - 2 * c[k] + c[k + 1]
            if denom < 0:
                frac = float(np.clip(0.5 * (c[k - 1] - c[k + 1]) / denom, -0.5, 0.5))
                peak = float(c[k] - 0.25 * (c[k - 1] - c[k + 1]) * frac)
        return peak, move_s, k + frac, c, (alpha, shape, floor)

    # The moves: constant speed or a minimum-jerk bell; constant duration (α = 0) or
    # longer the larger the step (α → 1: velocity-limited); and the longest move. A coarse
    # grid over all three, then a bounded 1-D search of the duration at the best shape and
    # α. Each candidate is one matched filter (one FFT). It matters: the filter locks onto
    # the centre of each move, so a wrong duration biases the offset by half the error.
    lo = float(move_grid[0]) if moves is not None else max(2 * dt, 0.1)
    ratio = (max_move / lo) ** (1 / 7) if max_move > lo else 1.0
    # Each shape is refined on its own: a bell tolerates a wrong duration better than a
    # box, so on the coarse grid alone it could win where a box at the right duration
    # fits better.
    per_shape: dict[str, Any] = {}
    for sh in SHAPES:
        coarse = max(
            (
                score(float(m), a, sh, fl)
                for m in move_grid
                for a in ((0.0,) if moves is not None else ALPHAS)
                for fl in (FLOORS if a > 0 else (0.0,))
            ),
            key=lambda r: r[0],
        )
        alpha, _, floor = coarse[4]
        fit = minimize_scalar(
            lambda m, a=alpha, sh=sh, fl=floor: -score(float(m), a, sh, fl)[0],
            bounds=(
                max(coarse[1] / ratio, dt if moves is None else 0.05),
                min(coarse[1] * ratio, max_move) + 1e-9,
            ),
            method="bounded",
            options={"xatol": 1e-3},
        )
        per_shape[sh] = max([coarse, score(float(fit.x), alpha, sh, floor)], key=lambda r: r[0])
    # Box and bell at their own best durations put a move's centre at different times
    # (a bell fits a box about 1.5× as long), so where the data cannot tell them apart
    # (short moves, slow frames) the constant-speed box is kept: a bell must fit clearly
    # better.
    best = per_shape["box"]
    if per_shape["bell"][0] > best[0] + SHAPE_MARGIN:
        best = per_shape["bell"]
    peak, move_s, kf, c, _ = best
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
        moves="recorded" if moves is not None else "assumed",
    )
