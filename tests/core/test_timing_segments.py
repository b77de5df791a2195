"""The clock-offset estimator correlates over the moves only: the same figures as the
straightforward full-session correlation (``timing_reference``), on data with a known
offset, whichever way it takes."""

from __future__ import annotations

import numpy as np
import pytest

from app.core import timing
from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.core.timing import estimate_time_offset
from tests.core.test_timing import _own_session
from tests.core.timing_reference import estimate_time_offset_reference

FIELDS = ("offset_s", "correlation", "second_correlation", "move_s")


def _agree(found: timing.TimeOffset, ref: timing.TimeOffset) -> None:
    assert found.moves == ref.moves and found.n_frames_used == ref.n_frames_used
    assert found.reliable == ref.reliable
    assert abs(found.offset_s - ref.offset_s) < 1e-9, (found, ref)
    assert abs(found.correlation - ref.correlation) < 1e-12
    assert abs(found.second_correlation - ref.second_correlation) < 1e-12
    assert abs(found.move_s - ref.move_s) < 1e-6


@pytest.mark.parametrize("segments", [True, False])
@pytest.mark.parametrize(
    ("protocol", "preset", "offset_s", "tol_s"),
    [
        ("paper-2016", "polaris-like", 0.0, 0.03),
        ("paper-2016", "polaris-like", 0.6, 0.03),
        ("paper-2016", "polaris-like", -0.3, 0.03),
        ("daily-quick", "hd-surface-like", 21.4, 0.06),
        ("paper-2016", "legacy-surface-like", -3.05, 0.08),
    ],
)
def test_segments_give_the_full_correlation(
    monkeypatch: pytest.MonkeyPatch,
    segments: bool,
    protocol: str,
    preset: str,
    offset_s: float,
    tol_s: float,
) -> None:
    s = simulate_session(get_protocol(protocol), preset, seed=4)
    frames = s.frames.shifted(-offset_s)
    ref = estimate_time_offset_reference(s.poses, frames)
    used: list[bool] = []
    real_init = timing._Correlator.__init__

    def spy(self: timing._Correlator, *args: object, **kw: object) -> None:
        real_init(self, *args, **kw)  # type: ignore[arg-type]
        used.append(self.segments)

    monkeypatch.setattr(timing, "SEGMENTS", segments)
    monkeypatch.setattr(timing._Correlator, "__init__", spy)
    found = estimate_time_offset(s.poses, frames)
    assert used and all(u == segments for u in used)  # the path under test was taken
    _agree(found, ref)
    assert abs(found.offset_s - offset_s) < tol_s and found.reliable


@pytest.mark.parametrize(("offset_s", "move_s", "rate_hz"), [(4.2, 1.2, 20.0), (0.0, 0.6, 4.0)])
@pytest.mark.parametrize("max_offset_s", [5.0, 30.0])
def test_segments_on_an_own_trajectory(
    monkeypatch: pytest.MonkeyPatch,
    offset_s: float,
    move_s: float,
    rate_hz: float,
    max_offset_s: float,
) -> None:
    poses, frames = _own_session(offset_s, move_s, rate_hz, seed=int(rate_hz))
    ref = estimate_time_offset_reference(poses, frames, max_offset_s=max_offset_s)
    monkeypatch.setattr(timing, "SEGMENTS", True)
    _agree(estimate_time_offset(poses, frames, max_offset_s=max_offset_s), ref)


def test_segments_with_recorded_moves(monkeypatch: pytest.MonkeyPatch) -> None:
    """A runner's recorded moves centre the pulses: their segments are the moves."""
    s = simulate_session(get_protocol("paper-2016"), "polaris-like", seed=4)
    # the simulator sends each move as the previous dwell ends; a move takes 2 s
    t_go = np.concatenate([[0.0], s.poses.t_end_s[:-1]])
    t_done = t_go + np.concatenate([[0.0], np.full(len(t_go) - 1, 2.0)])
    assert np.all(t_done[1:] <= s.poses.t_start_s[1:])
    poses = type(s.poses)(
        **{**s.poses.__dict__, "extra": {"t_move_s": t_go, "t_settled_s": t_done}}
    )
    assert poses.move_times() is not None
    frames = s.frames.shifted(-0.6)
    ref = estimate_time_offset_reference(poses, frames)
    monkeypatch.setattr(timing, "SEGMENTS", True)
    found = estimate_time_offset(poses, frames)
    _agree(found, ref)
    assert abs(found.offset_s - 0.6) < 0.05


def test_lag_window_is_the_mask_over_every_lag() -> None:
    """The lags within ±max_offset_s, found from the bounds, are those the mask over all
    n_a + n_b − 1 lags of the full correlation selects (edges to the last rounding)."""
    rng = np.random.default_rng(0)
    for _ in range(3000):
        n_b, n_a = int(rng.integers(1, 300)), int(rng.integers(1, 300))
        n_full = n_a + n_b - 1
        dt = float(rng.choice([0.1, 1 / 60, 0.05, 0.0123]))
        limit = float(rng.choice([rng.uniform(0.01, 30), 3.0, dt * rng.integers(1, 50)]))
        shift = float(rng.choice([rng.uniform(-40, 40), -dt * rng.integers(0, 300), 0.0]))
        offsets = shift + (np.arange(n_full) + 1 - n_b) * dt
        k = np.flatnonzero(np.abs(offsets) <= limit)
        want = None if len(k) == 0 else (int(k[0]), int(k[-1]))
        assert timing._lag_window(shift, n_b, n_full, dt, limit) == want
