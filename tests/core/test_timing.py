"""Recovering a tracker's clock offset from the motion alone (app.core.timing)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.core.data import FrameSet, PoseTable
from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.core.timing import TimeAlignmentError, estimate_time_offset
from app.core.transforms import pose6_to_rt


@pytest.mark.parametrize(
    ("protocol", "preset", "offset_s", "tol_s"),
    [
        ("daily-quick", "polaris-like", 7.3, 0.03),
        ("daily-quick", "polaris-like", -12.77, 0.03),
        ("daily-quick", "hd-surface-like", 21.4, 0.06),
        ("paper-2016", "legacy-surface-like", -3.05, 0.08),
    ],
)
def test_simulated_session_with_an_injected_offset(
    protocol: str, preset: str, offset_s: float, tol_s: float
) -> None:
    s = simulate_session(get_protocol(protocol), preset, seed=4)
    # the tracker's clock runs offset_s behind: adding offset_s brings it back
    frames = s.frames.shifted(-offset_s)
    found = estimate_time_offset(s.poses, frames)
    assert abs(found.offset_s - offset_s) < tol_s, found
    assert found.reliable and found.correlation > 0.8
    assert abs(found.move_s - 2.0) < 0.2  # the simulator's move time, fitted


def _own_session(offset_s: float, move_s: float, rate_hz: float, seed: int):  # type: ignore[no-untyped-def]
    """A trajectory built here, independent of the simulator: known extrinsics, linear moves."""
    rng = np.random.default_rng(seed)
    proto = get_protocol("daily-quick")
    pose6 = proto.intended
    n = len(pose6)
    dwell, settle = 5.0, 1.0
    t_move0 = 3.0 + np.arange(n) * (move_s + settle + dwell)
    t_start = t_move0 + move_s + settle
    t_end = t_start + dwell
    poses = PoseTable(
        pose_id=tuple(p.pose_id for p in proto.poses),
        phase=tuple(p.phase for p in proto.poses),
        intended=pose6,
        t_start_s=t_start,
        t_end_s=t_end,
    )
    t = np.arange(0.0, t_end[-1] + 2.0, 1.0 / rate_hz)
    knots_t = np.column_stack([t_move0, t_move0 + move_s]).reshape(-1)
    knots_p = np.stack([np.vstack([np.zeros(6), pose6[:-1]]), pose6], axis=1).reshape(-1, 6)
    traj = np.column_stack([np.interp(t, knots_t, knots_p[:, k]) for k in range(6)])
    tr, r_hh = pose6_to_rt(traj)
    r_ah = Rotation.random(random_state=rng)
    d_am = rng.uniform(-500, 500, 3)
    d_hn = np.array([10.0, 60.0, -30.0])
    r_am = Rotation.random(random_state=rng)
    pos = d_am + r_ah.apply(tr + r_hh.apply(d_hn) - d_hn) + rng.normal(0, 0.05, (len(t), 3))
    rot = r_ah * r_hh * r_ah.inv() * r_am
    q = rot.as_quat()[:, [3, 0, 1, 2]]
    valid = rng.random(len(t)) > 0.05
    pos[~valid] = np.nan  # lost frames carry nothing
    frames = FrameSet(t_s=t - offset_s, position_mm=pos, quat_wxyz=q, valid=valid)
    return poses, frames


@pytest.mark.parametrize(
    ("offset_s", "move_s", "rate_hz"), [(4.2, 1.2, 20.0), (-17.5, 3.0, 8.0), (0.0, 0.6, 4.0)]
)
def test_own_trajectory_with_known_extrinsics(
    offset_s: float, move_s: float, rate_hz: float
) -> None:
    poses, frames = _own_session(offset_s, move_s, rate_hz, seed=int(rate_hz))
    found = estimate_time_offset(poses, frames)
    assert abs(found.offset_s - offset_s) < 0.05, found
    assert abs(found.move_s - move_s) < 0.15
    assert found.reliable


def test_offset_is_searched_only_within_the_limit() -> None:
    poses, frames = _own_session(12.0, 1.5, 10.0, seed=2)
    assert abs(estimate_time_offset(poses, frames, max_offset_s=20).offset_s - 12.0) < 0.05
    limited = estimate_time_offset(poses, frames, max_offset_s=5)
    assert abs(limited.offset_s) <= 5.0 + 1e-9
    assert not limited.reliable  # the true peak is outside: what is left is weak or ambiguous


def test_data_that_cannot_be_aligned() -> None:
    poses, frames = _own_session(0.0, 1.5, 10.0, seed=3)
    still = replace(
        frames,
        position_mm=np.zeros_like(frames.position_mm),
        quat_wxyz=np.tile([1.0, 0, 0, 0], (len(frames), 1)),
    )
    with pytest.raises(TimeAlignmentError, match="no motion"):
        estimate_time_offset(poses, still)
    with pytest.raises(TimeAlignmentError, match="too few"):
        estimate_time_offset(poses, replace(frames, valid=np.zeros(len(frames), dtype=bool)))
    flat = replace(poses, intended=np.zeros_like(poses.intended))
    with pytest.raises(TimeAlignmentError, match="never move"):
        estimate_time_offset(flat, frames)


def test_the_shortened_transform_gives_the_fully_padded_correlation(monkeypatch) -> None:
    """Only lags within ±max_offset_s are read, so the FFT is shorter than the full
    convolution; padding it to the full length must change nothing but rounding."""
    from scipy.fft import next_fast_len

    from app.core import timing
    from app.core.protocols import get_protocol
    from app.core.simulator import simulate_session

    s = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=5)
    frames = s.frames.shifted(-1.7)
    for max_offset in (3.0, 30.0):
        short = timing.estimate_time_offset(s.poses, frames, max_offset_s=max_offset)
        monkeypatch.setattr(
            timing, "next_fast_len", lambda n, real=True: next_fast_len(4 * n, real=real)
        )
        full = timing.estimate_time_offset(s.poses, frames, max_offset_s=max_offset)
        monkeypatch.undo()
        assert abs(short.offset_s - full.offset_s) < 1e-9
        assert abs(short.correlation - full.correlation) < 1e-12
        assert abs(short.second_correlation - full.second_correlation) < 1e-12
        assert abs(short.offset_s - 1.7) < 0.1


def test_the_profile_of_all_valid_frames_is_the_one_with_an_invalid_frame_left_out() -> None:
    """All frames usable: views of the frame arrays. With one unusable frame: gathered
    copies. The same frames give the same profile, bit for bit, either way."""
    from app.core.timing import measured_speed_profile

    s = simulate_session(get_protocol("paper-2016"), "polaris-like", seed=3)
    f = s.frames
    keep = f.valid
    every = FrameSet(f.t_s[keep], f.position_mm[keep], f.quat_wxyz[keep], f.valid[keep])
    mid = len(every) // 2
    t = np.insert(every.t_s, mid, (every.t_s[mid - 1] + every.t_s[mid]) / 2)
    position = np.insert(every.position_mm, mid, np.nan, axis=0)
    quat = np.insert(every.quat_wxyz, mid, [1.0, 0, 0, 0], axis=0)
    valid = np.insert(every.valid, mid, False)
    holed = FrameSet(t, position, quat, valid)
    a = measured_speed_profile(every, 0.05, 0.2, 1.0)
    b = measured_speed_profile(holed, 0.05, 0.2, 1.0)
    assert a[0] == b[0] and a[2] == b[2] == len(every)
    np.testing.assert_array_equal(a[1], b[1])
