"""The clock-offset estimator correlates over the moves only: the same figures as the
straightforward full-session correlation it replaced, on data with a known offset,
whichever way it takes.

The full-session estimator's figures are frozen in ``tests/data/timing_reference.json``
(its header says how they were produced): for each case of :data:`CASES`, the
``TimeOffset.to_dict()`` it returned on the inputs :func:`_inputs` builds. They are
compared with the tolerances the two estimators were held to side by side.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.core import timing
from app.core.data import FrameSet, PoseTable
from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.core.timing import estimate_time_offset
from tests.core.test_timing import _own_session

REFERENCE = Path(__file__).resolve().parents[1] / "data" / "timing_reference.json"


def _simulated(protocol: str, preset: str, offset_s: float, tol_s: float) -> dict[str, Any]:
    """A simulator session whose tracker clock runs ``offset_s`` behind; the estimate must
    come within ``tol_s`` of it."""
    return {
        "kind": "simulated",
        "protocol": protocol,
        "preset": preset,
        "offset_s": offset_s,
        "tol_s": tol_s,
    }


def _own(offset_s: float, move_s: float, rate_hz: float, max_offset_s: float) -> dict[str, Any]:
    """:func:`tests.core.test_timing._own_session`, searched within ``max_offset_s``."""
    return {
        "kind": "own",
        "offset_s": offset_s,
        "move_s": move_s,
        "rate_hz": rate_hz,
        "max_offset_s": max_offset_s,
    }


#: What each case feeds the estimator (``recorded``: a simulated session whose pose table
#: carries a runner's recorded moves).
CASES: dict[str, dict[str, Any]] = {
    "paper-polaris+0.0": _simulated("paper-2016", "polaris-like", 0.0, 0.03),
    "paper-polaris+0.6": _simulated("paper-2016", "polaris-like", 0.6, 0.03),
    "paper-polaris-0.3": _simulated("paper-2016", "polaris-like", -0.3, 0.03),
    "daily-hd+21.4": _simulated("daily-quick", "hd-surface-like", 21.4, 0.06),
    "paper-legacy-3.05": _simulated("paper-2016", "legacy-surface-like", -3.05, 0.08),
    "own-20Hz-max5": _own(4.2, 1.2, 20.0, 5.0),
    "own-20Hz-max30": _own(4.2, 1.2, 20.0, 30.0),
    "own-4Hz-max5": _own(0.0, 0.6, 4.0, 5.0),
    "own-4Hz-max30": _own(0.0, 0.6, 4.0, 30.0),
    "recorded-moves+0.6": {"kind": "recorded", "offset_s": 0.6},
}
SIMULATED = [k for k, c in CASES.items() if c["kind"] == "simulated"]
OWN = [k for k, c in CASES.items() if c["kind"] == "own"]


def _inputs(case: dict[str, Any]) -> tuple[PoseTable, FrameSet, dict[str, float]]:
    """(poses, frames, keyword arguments) of one case."""
    if case["kind"] == "own":
        rate = case["rate_hz"]
        poses, frames = _own_session(case["offset_s"], case["move_s"], rate, seed=int(rate))
        return poses, frames, {"max_offset_s": case["max_offset_s"]}
    if case["kind"] == "simulated":
        s = simulate_session(get_protocol(case["protocol"]), case["preset"], seed=4)
        return s.poses, s.frames.shifted(-case["offset_s"]), {}
    s = simulate_session(get_protocol("paper-2016"), "polaris-like", seed=4)
    # the simulator sends each move as the previous dwell ends; a move takes 2 s
    t_go = np.concatenate([[0.0], s.poses.t_end_s[:-1]])
    t_done = t_go + np.concatenate([[0.0], np.full(len(t_go) - 1, 2.0)])
    assert np.all(t_done[1:] <= s.poses.t_start_s[1:])
    poses = type(s.poses)(
        **{**s.poses.__dict__, "extra": {"t_move_s": t_go, "t_settled_s": t_done}}
    )
    assert poses.move_times() is not None
    return poses, s.frames.shifted(-case["offset_s"]), {}


def _reference() -> dict[str, Any]:
    return dict(json.loads(REFERENCE.read_text())["cases"])


def _agree(found: timing.TimeOffset, name: str) -> None:
    """``found`` gives the frozen figures of case ``name``."""
    entry = _reference()[name]
    assert entry["case"] == CASES[name], "the case changed: its frozen figures no longer apply"
    ref = entry["expected"]
    assert found.moves == ref["moves"] and found.n_frames_used == ref["n_frames_used"]
    assert found.reliable == ref["reliable"]
    assert abs(found.grid_dt_s - ref["grid_dt_s"]) < 1e-12
    assert found.max_offset_s == ref["max_offset_s"]
    assert abs(found.offset_s - ref["offset_s"]) < 1e-9, (found, ref)
    assert abs(found.correlation - ref["correlation"]) < 1e-12, (found, ref)
    assert abs(found.second_correlation - ref["second_correlation"]) < 1e-12, (found, ref)
    assert abs(found.move_s - ref["move_s"]) < 1e-6, (found, ref)


def test_every_case_has_its_frozen_figures() -> None:
    assert set(_reference()) == set(CASES)


@pytest.mark.parametrize("segments", [True, False])
@pytest.mark.parametrize("name", SIMULATED)
def test_segments_give_the_full_correlation(
    monkeypatch: pytest.MonkeyPatch, segments: bool, name: str
) -> None:
    poses, frames, kw = _inputs(CASES[name])
    used: list[bool] = []
    real_init = timing._Correlator.__init__

    def spy(self: timing._Correlator, *args: object, **kw: object) -> None:
        real_init(self, *args, **kw)  # type: ignore[arg-type]
        used.append(self.segments)

    monkeypatch.setattr(timing, "SEGMENTS", segments)
    monkeypatch.setattr(timing._Correlator, "__init__", spy)
    found = estimate_time_offset(poses, frames, **kw)
    assert used and all(u == segments for u in used)  # the path under test was taken
    _agree(found, name)
    assert abs(found.offset_s - CASES[name]["offset_s"]) < CASES[name]["tol_s"]
    assert found.reliable


@pytest.mark.parametrize("name", OWN)
def test_segments_on_an_own_trajectory(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    poses, frames, kw = _inputs(CASES[name])
    monkeypatch.setattr(timing, "SEGMENTS", True)
    _agree(estimate_time_offset(poses, frames, **kw), name)


def test_segments_with_recorded_moves(monkeypatch: pytest.MonkeyPatch) -> None:
    """A runner's recorded moves centre the pulses: their segments are the moves."""
    poses, frames, kw = _inputs(CASES["recorded-moves+0.6"])
    monkeypatch.setattr(timing, "SEGMENTS", True)
    found = estimate_time_offset(poses, frames, **kw)
    _agree(found, "recorded-moves+0.6")
    assert found.moves == "recorded" and abs(found.offset_s - 0.6) < 0.05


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
