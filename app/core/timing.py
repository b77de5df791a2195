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

The profiles are correlated (as ``scipy.signal.correlate`` would, normalised) over lags
within ``±max_offset_s``, over each move's segment only (see :class:`_Correlator`: exact,
since the intended profile is zero between moves); the peak is refined to sub-sample
precision by a parabola through the three samples around it. Because the steps differ in
size, the correlation has one clear peak rather than a comb at multiples of the dwell
period; ``second_correlation`` (the best value more than half a pose period away from the
peak) says how clear it is.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.fft import next_fast_len
from scipy.ndimage import uniform_filter1d
from scipy.optimize import minimize_scalar

from app.core import quaternion as quat
from app.core.data import FrameSet, PoseTable, finite_rows
from app.core.transforms import rotation_from_angles_deg

#: mm of motion that one degree of rotation counts as: a marker ~57 mm from the axis.
ROTATION_WEIGHT_MM_PER_DEG = 1.0
MIN_CORRELATION = 0.3
#: Shares of each move's duration that scale with the step's size (see intended_profile).
ALPHAS: tuple[float, ...] = (0.0, 1.0)
#: How much better (in correlation) a minimum-jerk bell must fit than a box to be used.
SHAPE_MARGIN = 0.004
#: ... and the shortest move as a share of the longest.
FLOORS: tuple[float, ...] = (0.25,)
MAX_SECOND_RATIO = 0.95
#: How much better (in correlation) pulses at the dwells' ends must fit than pulses on a
#: runner's recorded moves to be used instead.
MOVES_MARGIN = 0.02
#: Correlate over the moves' segments (True), over the whole session (False), or whichever
#: costs less (None). Both give the same figures; tests compare them.
SEGMENTS: bool | None = None
#: Frames handled at once by the per-frame passes (clock offset, dwell motion, evaluation):
#: their temporaries stay a few MB however long the session.
BATCH_FRAMES = 1 << 16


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
    #: "recorded": pulses centred on a runner's recorded moves; "assumed": starting at each
    #: dwell's end, duration fitted
    moves: str = "assumed"

    @property
    def reliable(self) -> bool:
        """A clear, strong peak: correlation ≥ 0.3 and the runner-up below 95 % of it."""
        return (
            self.correlation >= MIN_CORRELATION
            and self.second_correlation < MAX_SECOND_RATIO * self.correlation
        )

    def to_dict(self) -> dict[str, float | int | bool | str]:
        d: dict[str, float | int | bool | str] = dict(asdict(self))
        d["reliable"] = self.reliable
        return d


def _grid_dt(t: NDArray[np.float64]) -> float:
    step = np.diff(t)
    if not (step > 0).all():
        step = step[step > 0]
    period = float(np.median(step, overwrite_input=True)) if len(step) else 0.05
    return float(np.clip(period, 0.01, 0.1))


def measured_speed_profile(
    frames: FrameSet, dt_s: float, smooth_s: float, weight_mm_per_deg: float
) -> tuple[float, NDArray[np.float64], int]:
    """(start time, speed samples on the grid, frames used) of the valid frames."""
    ok = frames.valid & finite_rows(frames.position_mm) & finite_rows(frames.quat_wxyz)
    # Every frame usable (the usual case): views of the frame arrays, not gathered copies.
    sel: NDArray[np.integer] | None = None if ok.all() else np.flatnonzero(ok)
    if sel is not None and len(ok) < 2**31:
        sel = sel.astype(np.int32)  # half the index's memory; the same rows
    t = frames.t_s if sel is None else frames.t_s[sel]
    if len(t) < 10:
        raise TimeAlignmentError(f"only {len(t)} valid frames: too few to align clocks")
    step = np.diff(t)
    if not (step > 0).all():  # loaded frames always increase; others are sorted first
        sel = np.arange(len(t)) if sel is None else sel
        order = np.argsort(t, kind="stable")
        sel, t = sel[order], t[order]
        keep = np.concatenate([[True], np.diff(t) > 0])
        sel, t = sel[keep], t[keep]
    del step, ok
    n_grid = int(np.floor((t[-1] - t[0]) / dt_s)) + 1
    width = max(1, round(smooth_s / dt_s))
    # A stretch of the grid at a time, each with a margin beyond the smoothing's and the
    # derivative's reach: resampled (np.interp on the frames it reaches: the same interval
    # and slope for every sample as on the whole grid), smoothed, differentiated and
    # summed in squares, so only the speed itself is held at the grid's length. Only the
    # smoothing's running sum restarts at each stretch (a rounding difference, ~1e-16).
    speed = np.empty(n_grid)
    halo = width // 2 + 2
    step = BATCH_FRAMES // 4  # the quaternion work is a dozen arrays of its frames
    q0 = quat.conjugate(quat.normalised(_quat_rows(frames, sel, 0, 1)))[0][:, None]
    for i0 in range(0, n_grid, step):
        i1 = min(i0 + step, n_grid)
        a, b = max(i0 - halo, 0), min(i1 + halo, n_grid)
        lo, hi = _frames_reaching(t, dt_s, a, b)
        grid = _grid(t, dt_s, a, b)
        q = np.ascontiguousarray(quat.normalised(_quat_rows(frames, sel, lo, hi)).T)
        # rotation vectors relative to the first frame, in the marker's own frame
        # (Rotation(q[0]).inv() * Rotation(q)): their rate does not depend on the
        # unknown extrinsics
        rel_deg = np.degrees(quat.rotvec_rows(quat.multiply_rows(q0, q)))
        del q
        smooth = np.empty(b - a)
        rows = [np.interp(grid, t[lo:hi], rel_deg[k]) for k in range(3)]
        squares_deg = _speed_squares(rows, width, dt_s, smooth)
        del rel_deg, rows
        positions = slice(lo, hi) if sel is None else sel[lo:hi]
        rows = [np.interp(grid, t[lo:hi], frames.position_mm[positions, k]) for k in range(3)]
        squares_mm = _speed_squares(rows, width, dt_s, smooth)
        del rows
        # sqrt(mm²) + w·sqrt(deg²)
        inner = slice(i0 - a, i1 - a)
        out = speed[i0:i1]
        np.sqrt(squares_mm[inner], out=out)
        out += np.sqrt(squares_deg[inner]) * weight_mm_per_deg
    return float(_grid(t, dt_s, 0, 1)[0]), speed, len(t)


def _quat_rows(
    frames: FrameSet, sel: NDArray[np.integer] | None, a: int, b: int
) -> NDArray[np.float64]:
    """Quaternions of the usable frames ``a … b − 1`` (``sel`` the usable rows; all if None)."""
    return frames.quat_wxyz[a:b] if sel is None else frames.quat_wxyz[sel[a:b]]


def _grid(t: NDArray[np.float64], dt_s: float, i0: int, i1: int) -> NDArray[np.float64]:
    """Samples ``i0 … i1 − 1`` of the uniform grid ``t[0] + i·dt`` (the same values as the
    whole grid's)."""
    grid: NDArray[np.float64] = t[0] + np.arange(i0, i1) * dt_s
    return grid


def _frames_reaching(t: NDArray[np.float64], dt_s: float, i0: int, i1: int) -> tuple[int, int]:
    """(lo, hi): grid samples ``i0 … i1 − 1`` lie within frames ``lo … hi − 1`` (at least
    two, unless there is one)."""
    n = len(t)
    first, last = _grid(t, dt_s, i0, i0 + 1)[0], _grid(t, dt_s, i1 - 1, i1)[0]
    lo = max(int(np.searchsorted(t, first, side="right")) - 1, 0)
    hi = min(max(int(np.searchsorted(t, last, side="left")), lo + 1), n - 1) + 1
    return lo, hi


def _speed_squares(
    rows: list[NDArray[np.float64]],
    width: int,
    dt_s: float,
    smooth: NDArray[np.float64],
    total: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """``total`` plus the squared derivative of each of ``rows`` (components on the grid,
    overwritten) smoothed; ``smooth`` is the work array. Without ``total`` the first
    row holds the sum (``0 + x`` is ``x``: the same figures as a sum started at zero)."""
    for row in rows:
        uniform_filter1d(row, size=width, mode="nearest", output=smooth)
        _gradient(smooth, dt_s, row)
        np.multiply(row, row, out=row)
        if total is None:
            total = row
        else:
            total += row
    assert total is not None
    return total


def _gradient(f: NDArray[np.float64], dx: float, out: NDArray[np.float64]) -> None:
    """``np.gradient(f, dx)`` of a 1-D array (first-order edges), written into ``out``."""
    if len(f) < 2:
        out[:] = np.gradient(f, dx)  # raises, as np.gradient does on one sample
        return
    np.subtract(f[2:], f[:-2], out=out[1:-1])
    out[1:-1] /= 2.0 * dx
    out[0] = (f[1] - f[0]) / dx
    out[-1] = (f[-1] - f[-2]) / dx


def _step_sizes(poses: PoseTable, weight_mm_per_deg: float) -> NDArray[np.float64]:
    """Size of each move k−1 → k (k ≥ 1): translation plus weighted rotation angle."""
    p = poses.achieved if poses.achieved is not None else poses.intended
    p = np.where(np.isfinite(p), p, poses.intended)
    dt = np.linalg.norm(np.diff(p[:, :3], axis=0), axis=1)
    r = rotation_from_angles_deg(p[:, 3:])
    dtheta = np.degrees((r[:-1].inv() * r[1:]).magnitude())
    return dt + weight_mm_per_deg * dtheta


def _min_jerk(x: NDArray[np.float64]) -> NDArray[np.float64]:
    return x**3 * (10 - 15 * x + 6 * x**2)


#: Speed profiles of one move, as the share of the move done by a fraction of its time:
#: constant speed (``box``) or a minimum-jerk bell (``bell``), as smooth controllers move.
SHAPES = {"box": lambda x: x, "bell": _min_jerk}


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
    j0, w = _pulses(poses, t0_s, dt_s, move_s, steps, alpha, shape, floor, moves)
    J = j0[:, None] + np.arange(w.shape[1])[None, :]
    inside = (J >= 0) & (n > J)
    sig = np.bincount(J[inside], weights=w[inside], minlength=n)[:n]
    width = max(1, round(smooth_s / dt_s))
    return uniform_filter1d(sig, size=width, mode="nearest")


def _pulses(
    poses: PoseTable,
    t0_s: float,
    dt_s: float,
    move_s: float,
    steps: NDArray[np.float64],
    alpha: float,
    shape: str,
    floor: float,
    moves: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The unsmoothed pulses of :func:`intended_profile`: move ``k`` puts ``w[k, i]`` on
    grid sample ``j0[k] + i`` (samples outside the grid are dropped by the caller)."""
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
    return j0, steps[:, None] * (cdf(tau_hi) - cdf(tau_lo)) / dt_s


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

    When the pose table carries a runner's recorded moves, the pulses are centred on them
    (see :func:`intended_profile`), unless pulses starting at each dwell's end fit clearly
    better (by :data:`MOVES_MARGIN` in correlation): a tracker that only sees the
    phantom's read-back when it is read shows every move as a step at the read, not where
    the platform moved.
    """
    if not max_offset_s > 0:
        raise ValueError("max_offset_s must be positive")
    if len(poses) < 3:
        raise TimeAlignmentError("need at least three poses to align clocks")
    steps = _step_sizes(poses, weight_mm_per_deg)
    if not (steps > 1e-6).any():
        raise TimeAlignmentError("the poses never move: nothing to align")
    dt = grid_dt_s if grid_dt_s is not None else _grid_dt(frames.t_s)
    # the measured side does not depend on the pulses: made once for both candidates, and
    # centred in place (the correlation's only use of it)
    measured = measured_speed_profile(frames, dt, smooth_s, weight_mm_per_deg)
    speed = measured[1]
    speed -= speed.mean()
    args = (poses, measured, steps, dt, max_offset_s, smooth_s)
    moves = poses.move_times()
    if moves is None:
        return _estimate(*args, None)
    centred = _estimate(*args, moves)
    free = _estimate(*args, None)
    return free if free.correlation > centred.correlation + MOVES_MARGIN else centred


class _Correlator:
    """The normalised cross-correlation of intended profiles with the measured one, at the
    lags within ±max_offset_s only: ``correlate(a − ā, b − b̄, "full")[k0 : k1 + 1]``
    divided by both norms, as :func:`scipy.signal.correlate` would give it.

    The intended profile is flat (zero) except near each move, so the correlation is a sum
    over the moves' segments: each segment of ``a`` against the stretch of ``b`` it can
    meet at those lags, one short FFT per move, summed in the frequency domain before one
    inverse transform. The mean ``ā`` enters through a cumulative sum of ``b``. This is
    exact, not an approximation; where the segments would cost more than transforming the
    whole session (few long moves, or a very wide lag window) it uses the full FFT.
    """

    def __init__(
        self,
        poses: PoseTable,
        mb: NDArray[np.float64],
        n_a: int,
        k0: int,
        k1: int,
        dt_s: float,
        smooth_s: float,
        moves: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
    ) -> None:
        self.mb, self.n_a, self.k0, self.k1 = mb, n_a, k0, k1
        n_b = len(mb)
        self.norm_b = float(np.sqrt(np.dot(mb, mb)))  # no temporary the length of mb
        self.width = max(1, round(smooth_s / dt_s))
        self.segments = False
        # Where each move's pulse can lie, whatever the fitted duration: from the dwell's
        # end to the next dwell's start, or over a runner's recorded move (a pulse is at
        # most the move long, and at least two samples, centred on it).
        if moves is None:
            lo_t = poses.t_end_s[:-1]
            hi_t = lo_t + np.maximum(poses.t_start_s[1:] - lo_t, dt_s)
        else:
            mid = 0.5 * (moves[0][1:] + moves[1][1:])
            half = 0.5 * np.maximum(moves[1][1:] - moves[0][1:], 2 * dt_s)
            lo_t, hi_t = mid - half, mid + half
        t0 = poses.t_end_s[0] - 1.0  # the intended grid's origin (see _estimate)
        # beyond the samples a pulse can touch, the smoothing's reach and one sample more
        pad = self.width // 2 + 2
        s = np.floor((lo_t - t0) / dt_s).astype(np.int64) - 1 - pad
        e = np.ceil((hi_t - t0) / dt_s).astype(np.int64) + 2 + pad
        n_lags = k1 - k0 + 1
        seg_len = int((e - s).max())
        n_fft = next_fast_len(seg_len + n_lags - 1, real=True)
        n_full = n_a + n_b - 1
        # The full path transforms forward and back and smooths the whole session at every
        # call; the segments take one batched forward transform of short rows (cheaper per
        # sample than one long mixed-radix transform) and one short inverse: at 500k frames
        # 111 segments of 3,840 against 506,250 samples ran 5x faster.
        cheaper = len(s) * n_fft < 2.0 * next_fast_len(max(n_full - k0, k1 + 1), real=True)
        use = cheaper if SEGMENTS is None else SEGMENTS
        if s.min() < 0 or s.max() + seg_len > n_a or not use:
            self.n_fft = next_fast_len(max(n_full - k0, k1 + 1), real=True)
            self.spec_b = np.fft.rfft(mb[::-1], self.n_fft)
            return
        self.segments = True
        self.start, self.seg_len, self.n_fft, self.pad = s, seg_len, n_fft, pad
        # lag = k − (n_b − 1); segment r meets b[start_r + i − lag] for i < seg_len
        lag_hi = k1 - (n_b - 1)
        idx = (s - lag_hi)[:, None] + np.arange(seg_len + n_lags - 1)[None, :]
        ok = (idx >= 0) & (idx < n_b)
        win = np.where(ok, mb[np.clip(idx, 0, n_b - 1)], 0.0)
        self.spec_w = np.fft.rfft(win, n_fft, axis=1)
        # segments may overlap (short dwells): the profile's sums are taken on their union
        cells = s[:, None] + np.arange(seg_len)[None, :]
        union, self.cell = np.unique(cells, return_inverse=True)
        self.cell = self.cell.reshape(-1)
        self.n_union = len(union)
        # Σ b over the overlap of b with a shifted by each lag: the mean of a times this
        lags = np.arange(k0, k1 + 1) - (n_b - 1)
        lo = np.clip(-lags, 0, n_b)
        hi = np.clip(n_a - lags, 0, n_b)
        cs_hi, cs_lo = _prefix_sums_at(mb, hi), _prefix_sums_at(mb, np.minimum(lo, hi))
        self.sum_b = np.where(hi > lo, cs_hi - cs_lo, 0.0)

    def __call__(
        self,
        poses: PoseTable,
        t0_s: float,
        dt_s: float,
        move_s: float,
        steps: NDArray[np.float64],
        smooth_s: float,
        alpha: float,
        shape: str,
        floor: float,
        moves: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
    ) -> NDArray[np.float64]:
        """The normalised correlation at ``k0 … k1`` of this candidate's intended profile."""
        if self.segments:
            j0, w = _pulses(poses, t0_s, dt_s, move_s, steps, alpha, shape, floor, moves)
            local = (j0 - self.start)[:, None] + np.arange(w.shape[1])[None, :]
            ok = (local >= self.pad) & (local < self.seg_len - self.pad)
            if not np.any(w[~ok]):  # every pulse inside its segment (always, by design)
                return self._segments(local, ok, w)
        a = intended_profile(
            poses, t0_s, self.n_a, dt_s, move_s, steps, smooth_s, alpha, shape, floor, moves
        )
        ma = a - a.mean()
        norm_a = float(np.sqrt(np.sum(ma * ma)))
        n_fft = (
            self.n_fft
            if not self.segments
            else next_fast_len(self.n_a + len(self.mb) - 1 - self.k0, real=True)
        )
        spec_b = np.fft.rfft(self.mb[::-1], n_fft) if self.segments else self.spec_b
        window = np.fft.irfft(np.fft.rfft(ma, n_fft) * spec_b, n_fft)[self.k0 : self.k1 + 1]
        out: NDArray[np.float64] = window / (norm_a * self.norm_b)
        return out

    def _segments(
        self, local: NDArray[np.int64], ok: NDArray[np.bool_], w: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        m, n = len(self.start), self.seg_len
        rows = np.broadcast_to(np.arange(m)[:, None], local.shape)
        sig = np.bincount(rows[ok] * n + local[ok], weights=w[ok], minlength=m * n)
        # each segment ends in zeros at least the smoothing's reach long, so smoothing it
        # alone gives the session's smoothed profile there
        a = uniform_filter1d(sig.reshape(m, n), size=self.width, axis=1, mode="nearest")
        cells = np.bincount(self.cell, weights=a.reshape(-1), minlength=self.n_union)
        mean_a = float(cells.sum()) / self.n_a
        ss = float(np.sum((cells - mean_a) ** 2)) + (self.n_a - self.n_union) * mean_a**2
        norm_a = float(np.sqrt(ss))
        spec = np.einsum("ij,ij->j", self.spec_w, np.conj(np.fft.rfft(a, self.n_fft, axis=1)))
        n_lags = self.k1 - self.k0 + 1
        corr = np.fft.irfft(spec, self.n_fft)[:n_lags][::-1]
        out: NDArray[np.float64] = (corr - mean_a * self.sum_b) / (norm_a * self.norm_b)
        return out


def _prefix_sums_at(x: NDArray[np.float64], at: NDArray[np.int64]) -> NDArray[np.float64]:
    """``cs[at]`` of ``cs = [0, *np.cumsum(x)]``, a block at a time: each block starts from
    the running sum, so these are the same sequential sums, without ``cs`` itself."""
    out = np.zeros(len(at))
    carry = 0.0
    for s in range(0, len(x), BATCH_FRAMES):
        e = min(s + BATCH_FRAMES, len(x))
        block = x[s:e].copy()
        block[0] += carry
        c = np.cumsum(block)
        carry = float(c[-1])
        hit = (at > s) & (at <= e)
        out[hit] = c[at[hit] - s - 1]
    return out


def _lag_window(
    shift_s: float, n_b: int, n_full: int, dt: float, max_offset_s: float
) -> tuple[int, int] | None:
    """The first and last k in ``[0, n_full)`` whose offset ``shift_s + (k + 1 − n_b)·dt``
    is within ±max_offset_s (offsets grow with k, so they are one run), or None.

    Found from the bounds and checked with the same sum, as the mask over every k would
    be, without arrays the length of the full correlation."""

    def inside(k: int) -> bool:
        return abs(shift_s + float(k + 1 - n_b) * dt) <= max_offset_s

    k0 = min(max(math.ceil((-max_offset_s - shift_s) / dt) + n_b - 1, 0), n_full - 1)
    while k0 > 0 and inside(k0 - 1):
        k0 -= 1
    while k0 < n_full and not inside(k0):
        k0 += 1
    if k0 == n_full:
        return None
    k1 = min(max(math.floor((max_offset_s - shift_s) / dt) + n_b - 1, k0), n_full - 1)
    while k1 + 1 < n_full and inside(k1 + 1):
        k1 += 1
    while not inside(k1):
        k1 -= 1
    return k0, k1


def _estimate(
    poses: PoseTable,
    measured_profile: tuple[float, NDArray[np.float64], int],  # the speed centred
    steps: NDArray[np.float64],
    dt: float,
    max_offset_s: float,
    smooth_s: float,
    moves: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
) -> TimeOffset:
    tb, mb, n_used = measured_profile
    if not np.any(mb):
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

    # the lags of scipy.signal.correlation_lags(n_a, len(mb), "full"): lag[k] = k − n_b + 1
    n_full = n_a + len(mb) - 1
    window = _lag_window(ta - tb, len(mb), n_full, dt, max_offset_s)
    if window is None:
        raise TimeAlignmentError("the frames and poses do not overlap within max_offset_s")
    k0, k1 = window
    correlate = _Correlator(poses, mb, n_a, k0, k1, dt, smooth_s, moves)

    def score(
        move_s: float, alpha: float = 0.0, shape: str = "box", floor: float = 0.0
    ) -> tuple[float, float, float, NDArray[np.float64], tuple[float, str, float]]:
        """(refined peak value, move_s, refined peak index, correlation at k0 … k1,
        (α, shape, floor))."""
        c = correlate(poses, ta, dt, move_s, steps, smooth_s, alpha, shape, floor, moves)
        i = int(np.argmax(c))
        peak, frac = float(c[i]), 0.0
        if 0 < i < len(c) - 1:
            denom = c[i - 1] - 2 * c[i] + c[i + 1]
            if denom < 0:
                frac = float(np.clip(0.5 * (c[i - 1] - c[i + 1]) / denom, -0.5, 0.5))
                peak = float(c[i] - 0.25 * (c[i - 1] - c[i + 1]) * frac)
        return peak, move_s, k0 + i + frac, c, (alpha, shape, floor)

    # The moves: constant speed or a minimum-jerk bell; constant duration (α = 0) or
    # longer the larger the step (α → 1: velocity-limited); and the longest move. A coarse
    # grid over all three, then a bounded 1-D search of the duration at the best shape and
    # α. Each candidate is one matched filter. It matters: the filter locks onto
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
    offset = ta - tb + (kf + 1 - len(mb)) * dt

    period = float(np.median(poses.t_end_s[1:] - poses.t_end_s[:-1]))
    far = np.abs(np.arange(k0, k1 + 1) - kf) * dt > 0.5 * period
    second = float(np.max(c[far])) if far.any() else -1.0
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


# ----------------------------------------------------------------------------- policy

#: An offset smaller than this is not applied even when reliable: it moves a window edge by
#: at most a frame or two of a typical tracker, and the estimator's own bias is ~0.03 s.
MIN_APPLIED_OFFSET_S = 0.1


def describe_offset(offset_s: float) -> str:
    """``offset_s`` (added to the frames' times) as a sentence about the frames' clock."""
    if offset_s < 0:
        return f"the frames look {-offset_s:.3g} s late"
    return f"the frames look {offset_s:.3g} s early"


# ----------------------------------------------------------------------------- motion


def pose_batches(
    counts: NDArray[np.int64], max_frames: int | None = None
) -> list[NDArray[np.int64]]:
    """Consecutive poses (positions into ``counts``, each pose's frames) in batches of at
    most ``max_frames`` frames (:data:`BATCH_FRAMES`); a longer pose is a batch alone.

    Per-pose sums over a batch are the sums over all frames, term for term."""
    limit = BATCH_FRAMES if max_frames is None else max_frames
    out: list[NDArray[np.int64]] = []
    start, total = 0, 0
    for i, c in enumerate(np.asarray(counts, dtype=np.int64).tolist()):
        if i > start and total + c > limit:
            out.append(np.arange(start, i))
            start, total = i, 0
        total += c
    if len(counts) > start:
        out.append(np.arange(start, len(counts)))
    return out


#: Threshold on the sum of squared z-scores of the within-dwell trend of the six pose
#: components (χ² with 6 degrees of freedom: p ≈ 3·10⁻⁶ per pose for white noise).
MOTION_CHI2 = 36.0
#: ... and the fitted drift over the window must be at least this large to matter.
MOTION_MIN_MM = 0.05
MOTION_MIN_DEG = 0.025
MOTION_MIN_FRAMES = 5


@dataclass(frozen=True)
class DwellMotion:
    """Per pose: the linear drift over its dwell window, and whether it counts as motion."""

    drift_mm: NDArray[np.float64]  # |fitted velocity| × window length
    drift_deg: NDArray[np.float64]
    chi2: NDArray[np.float64]
    moving: NDArray[np.bool_]


def _window_trends(
    frames: FrameSet, lo: NDArray[np.int64], counts: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Per window (frames ``lo[j] … lo[j] + counts[j] − 1``): the valid frames' count,
    ``Σ(t − t̄)²``, the fitted slopes of the six components and their residual variances."""
    m = len(lo)
    # The valid frames of each window, window after window (no index of every row).
    rows = [
        a + np.flatnonzero(frames.valid[a : a + c])
        for a, c in zip(lo.tolist(), counts.tolist(), strict=True)
    ]
    k = np.array([len(r) for r in rows], dtype=np.int64)
    idx = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
    owner = np.repeat(np.arange(m), k)
    n = k.astype(float)
    if len(idx) == 0:
        return n, np.zeros(m), np.zeros((m, 6)), np.zeros((m, 6))
    first = np.full(m, -1)
    starts = np.concatenate([[0], np.cumsum(k)[:-1]])
    have = k > 0
    first[have] = idx[starts[have]]
    q0 = np.zeros((m, 4))
    q0[have] = quat.conjugate(quat.normalised(frames.quat_wxyz[first[have]]))
    # (Rotation(q) * Rotation(q_first).inv()).as_rotvec(), on quaternion component rows
    # (contiguous: the same sums as on (k, 4) columns, term for term)
    q = np.ascontiguousarray(quat.normalised(frames.quat_wxyz[idx]).T)
    rel = quat.multiply_rows(q, np.repeat(q0, k, axis=0).T)
    del q
    x = np.empty((6, len(idx)))  # the six components as rows
    x[:3] = frames.position_mm[idx].T
    np.degrees(quat.rotvec_rows(rel), out=x[3:])
    del rel
    t = frames.t_s[idx]

    def s(w: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.bincount(owner, weights=w, minlength=m).astype(float)

    with np.errstate(invalid="ignore", divide="ignore"):
        t_bar = s(t) / n
        dt = t - t_bar[owner]
        sxx = s(dt**2)
        x_bar = np.stack([s(x[j]) for j in range(6)], 1) / n[:, None]
        dx = np.subtract(x, np.repeat(x_bar, k, axis=0).T, out=x)
        sxy = np.stack([s(dt * dx[j]) for j in range(6)], 1)
        syy = np.stack([s(dx[j] ** 2) for j in range(6)], 1)
        slope = sxy / sxx[:, None]
        resid = np.clip(syy - slope**2 * sxx[:, None], 0, None) / (n[:, None] - 2)
    return n, sxx, slope, resid


def dwell_motion(poses: PoseTable, frames: FrameSet) -> DwellMotion:
    """Detect motion inside each dwell window, on the raw tracker frames.

    Per window a straight line is fitted to each of the marker's three positions and to
    the three components of its rotation relative to the window's first valid frame (both
    independent of the unknown extrinsics). The slope's z-scores use the noise pooled over
    all windows (median of the per-window residual SDs, so a few moving windows do not
    hide themselves), and a window is *moving* when their squared sum exceeds
    :data:`MOTION_CHI2` and the drift over the window is at least
    :data:`MOTION_MIN_MM` or :data:`MOTION_MIN_DEG`. A phantom still settling, or frames
    on a late clock that catch the end of a move, show up here.
    """
    m = len(poses)
    lo = np.searchsorted(frames.t_s, poses.t_start_s, side="left")
    hi = np.searchsorted(frames.t_s, poses.t_end_s, side="right")
    counts = np.maximum(hi - lo, 0)
    n = np.zeros(m)
    sxx = np.zeros(m)
    slope = np.zeros((m, 6))
    resid = np.zeros((m, 6))
    # A batch of poses at a time (every sum is per pose: the same terms in the same order)
    for group in pose_batches(counts):
        n[group], sxx[group], slope[group], resid[group] = _window_trends(
            frames, lo[group], counts[group]
        )
    zeros = np.zeros(m)
    if not n.any():
        return DwellMotion(zeros, zeros.copy(), zeros.copy(), np.zeros(m, dtype=bool))
    enough = n >= MOTION_MIN_FRAMES
    if not enough.any():
        return DwellMotion(zeros, zeros.copy(), zeros.copy(), np.zeros(m, dtype=bool))
    sigma = np.sqrt(np.median(resid[enough], axis=0))
    sigma = np.maximum(sigma, 1e-9)
    length = poses.t_end_s - poses.t_start_s
    with np.errstate(invalid="ignore"):
        chi2 = np.sum((slope / sigma) ** 2 * sxx[:, None], axis=1)
        drift_mm = np.linalg.norm(slope[:, :3], axis=1) * length
        drift_deg = np.linalg.norm(slope[:, 3:], axis=1) * length
    chi2 = np.where(enough, chi2, 0.0)
    drift_mm = np.where(enough, drift_mm, 0.0)
    drift_deg = np.where(enough, drift_deg, 0.0)
    moving = (
        enough
        & (chi2 > MOTION_CHI2)
        & ((drift_mm >= MOTION_MIN_MM) | (drift_deg >= MOTION_MIN_DEG))
    )
    return DwellMotion(drift_mm, drift_deg, chi2, moving)
