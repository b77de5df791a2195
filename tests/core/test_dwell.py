"""Adaptive dwell: the decision stops for the right reason on simulated tracker frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.dwell import (
    AdaptiveDwell,
    DwellError,
    dwell_decision,
    dwell_state,
)
from app.core.protocols import Protocol, ProtocolError, get_protocol
from app.core.simulator import TrackerSimulator, get_preset
from app.core.tolerances import SRS


def frames_at(preset: str, pose6: list[float], seconds: float, seed: int):
    """A tracker's frames of the phantom held still at ``pose6`` from t = 0."""
    sim = TrackerSimulator(preset, seed=seed)
    t = np.arange(0.0, seconds, 1.0 / sim.frame_rate_hz)
    return sim.observe(t, np.broadcast_to(np.asarray(pose6, float), (len(t), 6)))


def run_decision(frames, policy: AdaptiveDwell, targets, check_s: float = 0.25):
    """Ask the decision every ``check_s`` as a runner does; (reason, time, state)."""
    now = 0.0
    while True:
        now = round(now + check_s, 9)
        state = dwell_state(
            frames.t_s, frames.position_mm, frames.quat_wxyz, frames.valid, 0.0, now
        )
        reason = dwell_decision(state, policy, *targets)
        if reason is not None:
            return reason, now, state
        assert now < 1000


POLICY = AdaptiveDwell()
TARGETS = POLICY.targets(SRS.translation_tolerance_mm, SRS.rotation_tolerance_deg)


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_ir_noise_reaches_the_target(seed: int) -> None:
    frames = frames_at("polaris-like", [0, 0, 0, 0, 0, 0], 20.0, seed)
    reason, t_end, state = run_decision(frames, POLICY, TARGETS)
    assert reason == "target"
    pr = get_preset("polaris-like")
    # frames needed for the worst axis' known noise to reach the target
    worst = max(max(pr.position_noise_mm) / TARGETS[0], max(pr.rotation_noise_deg) / TARGETS[1])
    t_needed = worst**2 / pr.frame_rate_hz
    assert POLICY.min_dwell_s <= t_end <= 1.6 * t_needed + 0.5, (t_end, t_needed)
    assert t_end < POLICY.max_dwell_s / 3
    # the standard error it stopped at is the truth's, within sampling noise
    n = state.n_valid
    assert max(pr.position_noise_mm) / math.sqrt(n) <= 1.3 * TARGETS[0]
    assert max(pr.rotation_noise_deg) / math.sqrt(n) <= 1.3 * TARGETS[1]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_surface_noise_runs_to_the_maximum_dwell(seed: int) -> None:
    # 0.38 mm per frame at 4 fps needs ~900 frames for 0.0125 mm: far beyond 15 s
    frames = frames_at("hd-surface-like", [0, 0, 0, 0, 0, 0], 30.0, seed)
    reason, t_end, state = run_decision(frames, POLICY, TARGETS)
    assert reason == "max_dwell" and t_end == POLICY.max_dwell_s
    assert state.se_mm > TARGETS[0]


def test_a_pose_beyond_the_tracking_limit_ends_as_lost_tracking() -> None:
    # 8 degrees of pitch at +10 mm: far beyond the HD preset's tilt limit
    frames = frames_at("hd-surface-like", [10, 0, 0, 8, 0, 0], 20.0, 7)
    assert not frames.valid.any()
    reason, t_end, state = run_decision(frames, POLICY, TARGETS)
    assert reason == "lost_tracking" and t_end == POLICY.min_dwell_s == POLICY.lost_after_s
    assert state.n_valid == 0


def test_tracking_lost_mid_dwell() -> None:
    frames = frames_at("hd-surface-like", [0, 0, 0, 0, 0, 0], 20.0, 8)
    valid = frames.valid & (frames.t_s < 3.0)  # the surface is lost after 3 s
    frames = type(frames)(frames.t_s, frames.position_mm, frames.quat_wxyz, valid)
    reason, t_end, _ = run_decision(frames, POLICY, TARGETS)
    assert reason == "lost_tracking"
    last_valid = frames.t_s[valid].max()
    assert t_end == pytest.approx(last_valid + POLICY.lost_after_s, abs=0.25 + 1e-9)


def test_minimum_frames_and_time_hold_even_for_a_perfect_tracker() -> None:
    frames = frames_at("polaris-like", [0, 0, 0, 0, 0, 0], 20.0, 9)
    noiseless = type(frames)(
        frames.t_s,
        np.broadcast_to(frames.position_mm[0], frames.position_mm.shape).copy(),
        np.broadcast_to(frames.quat_wxyz[0], frames.quat_wxyz.shape).copy(),
        np.ones(len(frames), dtype=bool),
    )
    policy = AdaptiveDwell(min_frames=30, min_dwell_s=2.0)
    reason, t_end, state = run_decision(noiseless, policy, TARGETS)
    assert reason == "target" and state.se_mm < 1e-9
    assert state.n_valid >= 30 and t_end >= 30 / 8  # 8 fps: frames, not time, decided
    policy = AdaptiveDwell(min_frames=5, min_dwell_s=4.0)
    reason, t_end, _ = run_decision(noiseless, policy, TARGETS)
    assert reason == "target" and t_end == 4.0


def test_correlated_frames_count_less() -> None:
    rng = np.random.default_rng(3)
    n = 200
    white = rng.normal(size=(n, 3)) * 0.05
    ar = np.zeros((n, 3))
    for i in range(1, n):  # AR(1) with rho 0.8, same marginal SD
        ar[i] = 0.8 * ar[i - 1] + math.sqrt(1 - 0.64) * white[i]
    t = np.arange(n) / 8.0
    quat = np.tile([1.0, 0, 0, 0], (n, 1))
    ok = np.ones(n, dtype=bool)
    s_white = dwell_state(t, white, quat, ok, 0.0, t[-1])
    s_ar = dwell_state(t, ar, quat, ok, 0.0, t[-1])
    assert s_white.n_eff > 0.8 * n
    assert s_ar.n_eff < 0.25 * n  # (1 - 0.8) / (1 + 0.8) = 0.11


def test_policy_validation_and_protocol_round_trip() -> None:
    with pytest.raises(DwellError, match="min_frames"):
        AdaptiveDwell(min_frames=1)
    with pytest.raises(DwellError, match="min_dwell_s"):
        AdaptiveDwell(min_dwell_s=20.0, max_dwell_s=10.0)
    with pytest.raises(DwellError, match="target_fraction"):
        AdaptiveDwell(target_fraction=math.nan)
    p = get_protocol("paper-2016-adaptive")
    assert p.adaptive_dwell == AdaptiveDwell()
    again = Protocol.from_dict(p.to_dict())
    assert again.adaptive_dwell == p.adaptive_dwell and again.poses == p.poses
    assert "adaptive_dwell" not in get_protocol("paper-2016").to_dict()
    bad = p.to_dict() | {"adaptive_dwell": {"max_dwell_s": "long"}}
    with pytest.raises(ProtocolError, match="max_dwell_s"):
        Protocol.from_dict(bad)
    with pytest.raises(ProtocolError, match="unknown field 'x'"):
        Protocol.from_dict(p.to_dict() | {"adaptive_dwell": {"x": 1}})
    with pytest.raises(ProtocolError, match="must be an object"):
        Protocol.from_dict(p.to_dict() | {"adaptive_dwell": [1]})
    assert AdaptiveDwell(target_se_mm=0.02).targets(0.5, 0.25) == (0.02, 0.025 * 0.25)
