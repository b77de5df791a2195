"""Protocol prediction from the Cramér–Rao bound, checked by Monte Carlo with the simulator."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.design import predict_protocol
from app.core.kinematics import PhantomGeometry, check_reachable
from app.core.protocols import get_protocol
from app.core.simulator import TrackerPreset, simulate_session
from tests.monte_carlo import IR, SURFACE, calibration_only, monte_carlo


@pytest.mark.parametrize(
    ("name", "preset"),
    [("paper-2016", SURFACE), ("paper-2016-crb", SURFACE), ("paper-2016-crb", IR)],
)
def test_prediction_matches_monte_carlo(name: str, preset: TrackerPreset) -> None:
    protocol = calibration_only(name)
    pred = predict_protocol(protocol, preset).calibration
    mc = monte_carlo(protocol, preset)
    for key in ("delta_HN_mm", "R_HA_deg"):
        assert mc[key] == pytest.approx(pred[key], rel=0.15), (key, mc[key], pred[key])


def test_the_designed_calibration_beats_the_seed_in_less_time() -> None:
    seed, crb = calibration_only("paper-2016"), calibration_only("paper-2016-crb")
    p_seed = predict_protocol(seed, SURFACE, phantom_error=False)
    p_crb = predict_protocol(crb, SURFACE, phantom_error=False)
    # the seed's figure from the method notes, and the design goal
    assert p_seed.calibration["delta_HN_mm"] == pytest.approx(0.64, abs=0.02)
    assert p_crb.calibration["delta_HN_mm"] <= 0.25
    # with the simulated phantom's own scatter, and by Monte Carlo, still within the goal
    assert predict_protocol(crb, SURFACE).calibration["delta_HN_mm"] <= 0.25
    assert monte_carlo(crb, SURFACE)["delta_HN_mm"] <= 0.25
    # no more time: modelled moves, and the protocols' own nominal accounting
    assert p_crb.time_s["total"] <= p_seed.time_s["total"]
    assert crb.nominal_duration_s() <= seed.nominal_duration_s()
    # within the phantom's reach and the surface presets' tracking limits
    check_reachable(PhantomGeometry(), crb.intended)
    for preset in ("hd-surface-like", "legacy-surface-like"):
        sim = simulate_session(crb, preset, seed=1)
        lo = np.searchsorted(sim.frames.t_s, sim.poses.t_start_s)
        hi = np.searchsorted(sim.frames.t_s, sim.poses.t_end_s)
        assert all(sim.frames.valid[a:b].mean() > 0.9 for a, b in zip(lo, hi, strict=True))


def test_prediction_of_evaluation_poses_and_time() -> None:
    full = get_protocol("paper-2016")
    pred = predict_protocol(full, "polaris-like").to_dict()
    poses = pred["evaluation"]["poses"]
    assert len(poses) == 91 and poses[0]["pose_id"] == "E-iso-none"
    # the calibration's share grows with the rotation (the lever arm) and the distance
    by_id = {p["pose_id"]: p for p in poses}
    iso, far = by_id["E-iso-none"]["u_calibration"], by_id["E-lr+10-yaw5"]["u_calibration"]
    assert far["si_mm"] > iso["si_mm"]
    u = by_id["E-iso-none"]["u_error"]
    assert all(u[k] >= iso[k] for k in u)
    # 112 dwells of 15 s plus moves and settle margins: about 32 minutes
    assert 112 * 16 < pred["time_s"]["total"] < 112 * 19
    adaptive = predict_protocol(get_protocol("paper-2016-adaptive"), "polaris-like")
    assert adaptive.time_s["total"] < pred["time_s"]["total"] / 3 + 60
