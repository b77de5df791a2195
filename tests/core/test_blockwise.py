"""Whole-session passes done a block (or a pose) at a time give the whole-array figures.

Each is checked against the whole-array computation it replaced, written out here: the
same numbers bit for bit where the order of the sums is kept, and within rounding where
a sum is taken in pieces.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.ndimage import uniform_filter1d
from scipy.spatial.transform import Rotation

from app.core import quaternion as quat
from app.core.calibration import pose_means, window_indices
from app.core.data import CHECK_ROWS, FrameSet, finite_rows, first_non_increasing
from app.core.protocols import get_protocol
from app.core.simulator import TRACKER_PRESETS, simulate_session
from app.core.timing import _grid_dt, _prefix_sums_at, measured_speed_profile


@pytest.fixture(scope="module")
def session():
    # 60 frames/s over paper-2016: ~120k grid samples, several of the profile's stretches
    preset = replace(TRACKER_PRESETS["polaris-like"], frame_rate_hz=60.0)
    s = simulate_session(get_protocol("paper-2016"), preset, seed=11)
    assert len(s.frames) > 3 * (1 << 14)
    return s


def _holed(frames: FrameSet, every: int) -> FrameSet:
    valid = frames.valid.copy()
    valid[::every] = False
    return replace(frames, valid=valid)


def _speed_whole_grid(frames: FrameSet, dt_s: float, smooth_s: float, w: float):
    """The measured speed profile as it was computed on the whole grid at once."""
    ok = frames.valid & finite_rows(frames.position_mm) & finite_rows(frames.quat_wxyz)
    t = frames.t_s[ok]
    q = frames.quat_wxyz[ok]
    n_grid = int(np.floor((t[-1] - t[0]) / dt_s)) + 1
    grid = t[0] + np.arange(n_grid) * dt_s
    width = max(1, round(smooth_s / dt_s))
    qn = np.ascontiguousarray(quat.normalised(q).T)
    q0 = quat.conjugate(quat.normalised(q[:1]))[0][:, None]
    rel = np.degrees(quat.rotvec_rows(quat.multiply_rows(q0, qn)))
    rows_deg = [np.interp(grid, t, rel[k]) for k in range(3)]
    rows_mm = [np.interp(grid, t, frames.position_mm[ok, k]) for k in range(3)]

    def squares(rows):
        total = 0.0
        for r in rows:
            d = np.gradient(uniform_filter1d(r, size=width, mode="nearest"), dt_s)
            total = total + d * d
        return total

    return float(grid[0]), np.sqrt(squares(rows_mm)) + np.sqrt(squares(rows_deg)) * w, len(t)


@pytest.mark.parametrize("every", [0, 7])
def test_the_speed_profile_in_stretches_is_the_whole_grid_one(session, every) -> None:
    frames = session.frames if not every else _holed(session.frames, every)
    dt = _grid_dt(frames.t_s)
    got = measured_speed_profile(frames, dt, 0.5, 1.0)
    want = _speed_whole_grid(frames, dt, 0.5, 1.0)
    assert got[0] == want[0] and got[2] == want[2]
    assert got[1].shape == want[1].shape
    # only the smoothing's running sum restarts at each stretch
    np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-12 * np.abs(want[1]).max())
    assert np.abs(got[1] - want[1]).max() > 0 or every  # the sums did restart somewhere


@pytest.mark.parametrize("n", [1, 2, 5, CHECK_ROWS, CHECK_ROWS + 1, 3 * CHECK_ROWS + 17])
def test_prefix_sums_at_are_cumsum_bit_for_bit(n: int) -> None:
    rng = np.random.default_rng(n)
    x = rng.normal(size=n) * 1e3
    cs = np.concatenate([[0.0], np.cumsum(x)])
    at = rng.integers(0, n + 1, size=300)
    at[:2] = [0, n]
    np.testing.assert_array_equal(_prefix_sums_at(x, at), cs[at])


def _first_non_increasing_whole(t: np.ndarray) -> int | None:
    bad = ~(np.diff(t) > 0)
    return int(np.flatnonzero(bad)[0]) + 1 if bad.any() else None


@pytest.mark.parametrize("at", [None, 1, CHECK_ROWS - 1, CHECK_ROWS, CHECK_ROWS + 1, 200_000])
@pytest.mark.parametrize("kind", ["equal", "back", "nan"])
def test_first_non_increasing_finds_the_first_bad_step(at, kind) -> None:
    t = np.arange(250_000, dtype=float) * 0.01
    if at is not None:
        t[at] = {"equal": t[at - 1], "back": t[at - 1] - 1.0, "nan": np.nan}[kind]
        t[at + 3000] = t[at + 2999]  # a later one is not reported
    assert first_non_increasing(t) == _first_non_increasing_whole(t) == at
    assert first_non_increasing(t[:1]) is None and first_non_increasing(t[:0]) is None


def _pose_means_whole(poses, frames, select):
    """The per-pose means and pooled covariances from every frame gathered at once, with
    scipy ``Rotation`` for the rotation deviations (the reference for the fast path)."""
    lo, hi = window_indices(poses, frames)
    idx = np.concatenate([np.arange(lo[j], hi[j]) for j in select])
    owner = np.concatenate([np.full(max(hi[j] - lo[j], 0), r) for r, j in enumerate(select)])
    ok = frames.valid[idx]
    idx, owner = idx[ok], owner[ok]
    m = len(select)
    n_valid = np.bincount(owner, minlength=m)
    pos = frames.position_mm[idx]
    sums = np.stack([np.bincount(owner, weights=pos[:, k], minlength=m) for k in range(3)], 1)
    mean = sums / n_valid[:, None]
    quats = frames.quat_wxyz[idx]
    bounds = np.concatenate([[0], np.cumsum(n_valid)])
    rot = Rotation.concatenate(
        [
            Rotation.from_quat(quats[bounds[j] : bounds[j + 1]], scalar_first=True).mean()
            for j in range(m)
        ]
    )
    dof = len(idx) - m
    dev_p = pos - mean[owner]
    dev_r = (Rotation.from_quat(quats, scalar_first=True) * rot[owner].inv()).as_rotvec()
    return mean, rot, n_valid, dev_p.T @ dev_p / dof, dev_r.T @ dev_r / dof


@pytest.mark.parametrize("every", [0, 5])
def test_pose_means_one_pose_at_a_time_are_the_gathered_ones(session, every) -> None:
    frames = session.frames if not every else _holed(session.frames, every)
    poses = session.poses
    select = np.arange(len(poses))
    got = pose_means(poses, frames, select, poses.intended)
    mean, rot, n_valid, cov_p, cov_r = _pose_means_whole(poses, frames, select)
    np.testing.assert_array_equal(got.position_mm, mean)
    np.testing.assert_array_equal(got.rotation.as_quat(), rot.as_quat())
    np.testing.assert_array_equal(got.n_valid, n_valid)
    assert got.noise.estimated
    np.testing.assert_allclose(got.noise.position_cov_mm2, cov_p, rtol=1e-12)
    np.testing.assert_allclose(got.noise.rotation_cov_rad2, cov_r, rtol=1e-12)
    np.testing.assert_allclose(got.noise.position_mm, np.sqrt(np.diag(cov_p)), rtol=1e-12)
