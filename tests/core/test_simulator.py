"""The tracker simulator: forward model, presets, seed regression against Table I."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.core.protocols import get_protocol
from app.core.simulator import (
    TRACKER_PRESETS,
    Extrinsics,
    TrackerPreset,
    TrackerSimulator,
    simulate_session,
)
from app.qa import TrackingQA
from tests.paper import TABLE_I_MAX


def perfect(kind: str) -> TrackerPreset:
    return TrackerPreset("perfect", kind, 10.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


@pytest.mark.parametrize("kind", ["ir", "surface"])
def test_noise_free_output_is_the_forward_model(kind):
    rng = np.random.default_rng(1)
    sim = TrackerSimulator(perfect(kind), seed=2)
    ex = sim.extrinsics
    pose = np.column_stack([rng.uniform(-10, 10, (50, 3)), rng.uniform(-5, 5, (50, 3))])
    f = sim.observe(np.arange(50) / 10, pose)
    R_HH = Rotation.from_euler("xyz", pose[:, 3:], degrees=True)
    expected = ex.delta_AH_mm + ex.R_AH.apply(pose[:, :3] + R_HH.apply(ex.delta_HN_mm))
    np.testing.assert_allclose(f.position_mm, expected, atol=1e-9)
    R = Rotation.from_quat(f.quat_wxyz, scalar_first=True)
    assert np.max((R * (ex.R_AH * R_HH * ex.R_HM).inv()).magnitude()) < 1e-9
    assert f.valid.all()
    if kind == "surface":
        np.testing.assert_allclose(ex.delta_AM_mm, 0, atol=1e-9)
        assert ex.R_AM.magnitude() < 1e-9
    else:
        assert np.linalg.norm(ex.delta_AM_mm) > 1000  # the camera is metres away


def test_extrinsics_round_trip_and_seed_reproducibility():
    a = TrackerSimulator("polaris-like", seed=5)
    b = TrackerSimulator("polaris-like", seed=5)
    ex = Extrinsics.from_dict(a.extrinsics.to_dict())
    np.testing.assert_allclose(ex.delta_AM_mm, a.extrinsics.delta_AM_mm)
    pose = np.zeros((20, 6))
    np.testing.assert_array_equal(
        a.observe(np.arange(20.0), pose).position_mm, b.observe(np.arange(20.0), pose).position_mm
    )
    assert not np.allclose(
        a.extrinsics.delta_AM_mm, TrackerSimulator("polaris-like", 6).extrinsics.delta_AM_mm
    )


def test_noise_dropouts_and_tracking_limit():
    pr = TrackerPreset(
        "t", "surface", 4.0, (0.3, 0.1, 0.2), (0.05, 0.05, 0.05), dropout_fraction=0.1,
        track_limit_deg=4.0, track_limit_shrink_deg_per_mm=0.1, yaw_track_limit_deg=8.0,
    )  # fmt: skip
    sim = TrackerSimulator(
        pr, seed=3, extrinsics=Extrinsics.random("surface", np.random.default_rng(0))
    )
    n = 40000
    f = sim.observe(np.arange(n) / 4.0, np.zeros((n, 6)))
    assert abs((~f.valid).mean() - 0.1) < 0.01
    assert np.isnan(f.position_mm[~f.valid]).all()
    disp_H = sim.extrinsics.R_HA.apply(f.position_mm[f.valid] - sim.extrinsics.delta_AM_mm)
    np.testing.assert_allclose(disp_H.std(axis=0), [0.3, 0.1, 0.2], rtol=0.05)
    # The tilt limit shrinks with the distance from the isocentre; yaw has its own.
    poses = np.array(
        [[0, 0, 0, 3.5, 0, 0], [10, 0, 0, 3.5, 0, 0], [0, 0, 0, 0, 3.9, 0], [0, 0, 0, 0, 0, 9]],
        dtype=float,
    )
    assert sim.tracking_mask(poses).tolist() == [True, False, True, False]


def test_simulated_session_timeline():
    proto = get_protocol("daily-quick")
    s = simulate_session(proto, "polaris-like", seed=1)
    p = s.poses
    np.testing.assert_allclose(p.t_end_s - p.t_start_s, proto.dwell_s)
    assert np.all(p.t_start_s[1:] >= p.t_end_s[:-1] + 2.0)  # move + settle between dwells
    np.testing.assert_allclose(np.diff(s.frames.t_s), 1 / 8.0)
    assert s.frames.t_s[0] == 0.0 and s.frames.t_s[-1] <= p.t_end_s[-1]
    err = p.achieved - p.intended
    assert 0.005 < np.std(err[:, :3]) < 0.05  # hundredths of a millimetre
    assert np.std(err[:, 3:]) < 0.02
    assert set(s.truth) >= {"extrinsics", "preset", "seed", "protocol"}


def test_a_million_frames_is_vectorised():
    sim = TrackerSimulator("hd-surface-like", seed=1)
    n = 1_000_000
    pose = np.repeat(np.array([[1.0, 2, 3, 0.5, 0, 1]]), n, axis=0)
    f = sim.observe(np.arange(n) / 4.0, pose)
    assert len(f) == n and 0.97 < f.valid.mean() < 1.0


def test_presets_reproduce_table_i():
    """Seed regression: analysing paper-2016 sessions of each preset (mean over 3 fixed seeds)
    lands within a factor 1.5 of Table I's maximal RMSE on every axis, and the systems keep
    Table I's order: Polaris best, then HD, then the earlier generation (mean over the
    translation axes, and over the rotation axes)."""
    proto = get_protocol("paper-2016")
    summary = {}
    for name, table in TABLE_I_MAX.items():
        mx = np.mean(
            [
                TrackingQA(*_session(proto, name, seed)).analyze().evaluation.max_rmse
                for seed in (1, 2, 3)
            ],
            axis=0,
        )
        ratio = mx / np.array(table)
        assert np.all(ratio < 1.5) and np.all(ratio > 1 / 1.5), (name, ratio.round(2))
        summary[name] = (mx[:3].mean(), mx[3:].mean())
    order = ["polaris-like", "hd-surface-like", "legacy-surface-like"]
    for k in (0, 1):
        vals = [summary[n][k] for n in order]
        assert vals == sorted(vals), (k, vals)
    assert set(TRACKER_PRESETS) == set(order)


def _session(proto, name, seed):
    s = simulate_session(proto, name, seed=seed)
    return s.poses, s.frames


def test_preset_dict_round_trip():
    for preset in TRACKER_PRESETS.values():
        assert TrackerPreset.from_dict(preset.to_dict()) == preset
    with pytest.raises(ValueError, match="tracker kind"):
        TrackerPreset("x", "magnetic", 10.0, (0.1,) * 3, (0.1,) * 3)
