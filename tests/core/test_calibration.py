"""Calibration against the simulator's hidden truth, and every way it must refuse data."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from app.core.calibration import CalibrationError, FrameNoise, calibrate, cramer_rao_bound
from app.core.data import FrameSet
from app.core.protocols import Protocol, ProtocolPose, get_protocol
from app.core.simulator import Extrinsics, TrackerPreset, simulate_session

DAILY = get_protocol("daily-quick")


def noise_only(kind: str, pos_mm: float, rot_deg: float) -> TrackerPreset:
    """A tracker with white noise and nothing else: the case the bounds are derived for."""
    return TrackerPreset(
        name=f"{kind}-noise",
        kind=kind,
        frame_rate_hz=8.0 if kind == "ir" else 4.0,
        position_noise_mm=(pos_mm,) * 3,
        rotation_noise_deg=(rot_deg,) * 3,
    )


def rotation_error_deg(R_HA: Rotation, truth: Extrinsics) -> float:
    return float(np.rad2deg((R_HA * truth.R_AH).magnitude()))


def noise_bounds(protocol: Protocol, preset: TrackerPreset, truth: Extrinsics) -> tuple:
    """4σ bounds on |R_HA error| (deg) and |δ_HN error| (mm) from white noise alone.

    Kabsch on centred points x_i with per-pose-mean noise σ_m has rotation covariance
    σ_m² (Σ |x_i|² I − x_i x_iᵀ)⁻¹; the stacked lever-arm system A = [R_i − I] has
    covariance σ_b² (AᵀA)⁻¹ with σ_b² = σ_m² (1 + 1/N_t) plus the rotation error's share.
    """
    n_per_pose = protocol.dwell_s * preset.frame_rate_hz
    sigma_m = max(preset.position_noise_mm) / np.sqrt(n_per_pose)
    tr = np.array([p.vector[:3] for p in protocol.phase_poses("calibration-translation")])
    x = tr - tr.mean(axis=0)
    M = sum(np.dot(v, v) * np.eye(3) - np.outer(v, v) for v in x)
    cov_theta = sigma_m**2 * np.linalg.inv(M)
    sd_theta = float(np.sqrt(np.trace(cov_theta)))
    rots = Rotation.from_euler(
        "xyz", [p.vector[3:] for p in protocol.phase_poses("calibration-rotation")], degrees=True
    )
    A = (rots.as_matrix() - np.eye(3)).reshape(-1, 3)
    lever_disp = np.max(np.linalg.norm(rots.apply(truth.delta_HN_mm) - truth.delta_HN_mm, axis=1))
    sigma_b2 = sigma_m**2 * (1 + 1 / len(tr)) + (sd_theta * lever_disp) ** 2
    sd_hn = float(np.sqrt(sigma_b2 * np.trace(np.linalg.inv(A.T @ A))))
    return 4 * np.rad2deg(sd_theta), 4 * sd_hn


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    kind=st.sampled_from(["ir", "surface"]),
    pos_mm=st.floats(0.01, 0.5),
    rot_deg=st.floats(0.005, 0.1),
    seed=st.integers(0, 2**31),
)
def test_both_methods_recover_truth_within_noise_bounds(kind, pos_mm, rot_deg, seed):
    preset = noise_only(kind, pos_mm, rot_deg)
    s = simulate_session(DAILY, preset, seed=seed, phantom_error=False)
    truth = Extrinsics.from_dict(s.truth["extrinsics"])
    bound_deg, bound_mm = noise_bounds(DAILY, preset, truth)
    for method in ("sequential", "joint"):
        cal = calibrate(s.poses, s.frames, method=method)
        assert cal.method == method
        assert rotation_error_deg(cal.R_HA, truth) < bound_deg, method
        assert np.linalg.norm(cal.delta_HN_mm - truth.delta_HN_mm) < bound_mm, method
        # δ_AM is a mean over all translation frames: far tighter than the lever arm.
        assert np.linalg.norm(cal.delta_AM_mm - truth.delta_AM_mm) < bound_mm, method
        R_AM_err = np.rad2deg((cal.R_AM * truth.R_AM.inv()).magnitude())
        assert R_AM_err < 4 * rot_deg + 0.01, method


def test_polaris_R_HA_within_a_few_hundredths_of_a_degree():
    """The real preset (systematic errors included), the seed's protocol, achieved poses."""
    proto = get_protocol("paper-2016")
    for seed in range(4):
        s = simulate_session(proto, "polaris-like", seed=seed)
        truth = Extrinsics.from_dict(s.truth["extrinsics"])
        for method in ("sequential", "joint"):
            cal = calibrate(s.poses, s.frames, method=method, reference=s.poses.achieved)
            assert rotation_error_deg(cal.R_HA, truth) < 0.05, (seed, method)


@pytest.mark.parametrize(
    ("kind", "pos_mm", "rot_deg"), [("ir", 0.05, 0.03), ("surface", 0.3, 0.06)]
)
def test_joint_is_not_worse_than_sequential(kind, pos_mm, rot_deg):
    """Same data for both methods, 12 seeds. A single seed can go either way by chance (both
    are noisy estimates), so the claim tested is about the RMS error over the seeds: joint
    is at most 5 % worse for the lever arm (both are limited by the same position data) and
    no worse for R_HA; at surface noise, where the orientations carry real information
    about R_HA, it is clearly better (the notes' 1.4x gap of the sequential method)."""
    preset = noise_only(kind, pos_mm, rot_deg)
    err = {"sequential": [], "joint": []}
    for seed in range(12):
        s = simulate_session(DAILY, preset, seed=100 + seed, phantom_error=False)
        truth = Extrinsics.from_dict(s.truth["extrinsics"])
        for method in err:
            cal = calibrate(s.poses, s.frames, method=method)
            err[method].append(
                [
                    rotation_error_deg(cal.R_HA, truth),
                    np.linalg.norm(cal.delta_HN_mm - truth.delta_HN_mm),
                ]
            )
    rms = {m: np.sqrt(np.mean(np.square(v), axis=0)) for m, v in err.items()}
    assert rms["joint"][0] <= rms["sequential"][0]
    assert rms["joint"][1] <= 1.05 * rms["sequential"][1]
    if kind == "surface":
        assert rms["joint"][0] < 0.9 * rms["sequential"][0]


def test_joint_uncertainty_is_honest():
    """Reported 1σ should match the scatter of the actual errors over seeds (within 2x)."""
    preset = noise_only("surface", 0.3, 0.06)
    errs, sds = [], []
    for seed in range(16):
        s = simulate_session(DAILY, preset, seed=300 + seed, phantom_error=True)
        truth = Extrinsics.from_dict(s.truth["extrinsics"])
        cal = calibrate(s.poses, s.frames, method="joint", reference=s.poses.intended)
        errs.append(cal.delta_HN_mm - truth.delta_HN_mm)
        sds.append(cal.uncertainty["delta_HN_mm"])
    ratio = np.sqrt(np.mean(np.square(errs))) / np.sqrt(np.mean(np.square(sds)))
    assert 0.5 < ratio < 2.0, ratio


def test_eq3_sign_is_corrected():
    """δ_BM = R_HA mean(δ_AM') − mean(δ_HH'); the seed's printed Eq. 3 is its negative."""
    preset = noise_only("ir", 1e-4, 1e-5)
    s = simulate_session(DAILY, preset, seed=7, phantom_error=False)
    truth = Extrinsics.from_dict(s.truth["extrinsics"])
    cal = calibrate(s.poses, s.frames, method="sequential")
    np.testing.assert_allclose(cal.delta_BM_mm, truth.delta_BM_mm, atol=1e-3)
    # The printed form, with the calibrated R_HA and the frame-weighted trajectory means,
    # is the opposite.
    t_rows = np.flatnonzero(s.poses.mask("calibration-translation"))
    owner = np.full(len(s.frames), -1)
    for i in t_rows:
        owner[(s.frames.t_s >= s.poses.t_start_s[i]) & (s.frames.t_s <= s.poses.t_end_s[i])] = i
    inside = (owner >= 0) & s.frames.valid
    mean_AM = s.frames.position_mm[inside].mean(axis=0)
    mean_HH = s.poses.intended[owner[inside], :3].mean(axis=0)
    printed = -cal.R_HA.apply(mean_AM) + mean_HH
    np.testing.assert_allclose(printed, -truth.delta_BM_mm, atol=1e-3)
    assert np.linalg.norm(truth.delta_BM_mm) > 100  # the camera is metres away: not trivially 0


def _rotation_protocol(axes: list[str]) -> Protocol:
    base = DAILY.phase_poses("calibration-translation")
    rots = [
        ProtocolPose(f"CR{k}{s:+.0f}", "calibration-rotation", **{f"{a}_deg": s})
        for k, a in enumerate(axes)
        for s in (3.0, -3.0)
    ]
    ev = DAILY.phase_poses("evaluation")[:2]
    return Protocol(name="custom", poses=tuple(base) + tuple(rots) + tuple(ev), dwell_s=3.0)


def test_one_rotation_is_singular_and_one_axis_is_refused():
    R = Rotation.from_euler("x", 3, degrees=True).as_matrix()
    assert np.linalg.matrix_rank(R - np.eye(3), tol=1e-9) == 2  # Eq. 4's inverse never exists
    preset = noise_only("ir", 0.05, 0.03)
    s = simulate_session(_rotation_protocol(["pitch"]), preset, seed=1, phantom_error=False)
    with pytest.raises(CalibrationError, match="fewer than two axes"):
        calibrate(s.poses, s.frames)


def test_two_rotation_axes_suffice():
    preset = noise_only("ir", 0.01, 0.005)
    s = simulate_session(_rotation_protocol(["pitch", "yaw"]), preset, seed=2, phantom_error=False)
    truth = Extrinsics.from_dict(s.truth["extrinsics"])
    cal = calibrate(s.poses, s.frames, method="sequential")
    assert np.linalg.norm(cal.delta_HN_mm - truth.delta_HN_mm) < 0.1
    assert cal.condition_number < 10


def _mirror(frames: FrameSet, S: np.ndarray) -> FrameSet:
    """What an importer with a flipped or swapped axis would deliver."""
    R = Rotation.from_quat(frames.quat_wxyz[frames.valid], scalar_first=True).as_matrix()
    q = frames.quat_wxyz.copy()
    q[frames.valid] = Rotation.from_matrix(S @ R @ S).as_quat(scalar_first=True)
    return dataclasses.replace(frames, position_mm=frames.position_mm @ S.T, quat_wxyz=q)


@pytest.mark.parametrize(
    "S", [np.diag([-1.0, 1.0, 1.0]), np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, 1]])]
)
def test_handedness_mismatch_is_named(S):
    s = simulate_session(DAILY, "polaris-like", seed=3)
    bad = _mirror(s.frames, S)
    for method in ("sequential", "joint"):
        with pytest.raises(CalibrationError, match="handedness mismatch"):
            calibrate(s.poses, bad, method=method)
    calibrate(s.poses, s.frames)  # the unmirrored data calibrate fine


def test_nan_only_data_is_refused():
    s = simulate_session(DAILY, "polaris-like", seed=4)
    n = len(s.frames)
    dead = dataclasses.replace(
        s.frames,
        position_mm=np.full((n, 3), np.nan),
        quat_wxyz=np.full((n, 4), np.nan),
        valid=np.zeros(n, dtype=bool),
    )
    with pytest.raises(CalibrationError, match="no valid frame"):
        calibrate(s.poses, dead)


def test_too_few_poses_is_refused():
    poses = DAILY.poses
    proto = Protocol(
        name="tiny",
        poses=tuple(p for p in poses if p.pose_id in {"CT01", "CT02", "CR01", "CR03"})
        + DAILY.phase_poses("evaluation")[:1],
        dwell_s=2.0,
    )
    s = simulate_session(proto, "polaris-like", seed=5)
    with pytest.raises(CalibrationError, match="too few calibration poses: 2 translation"):
        calibrate(s.poses, s.frames)


def test_too_few_valid_poses_is_refused():
    """Enough poses in the file, but the tracker saw only two of the translations."""
    s = simulate_session(DAILY, "polaris-like", seed=6)
    valid = s.frames.valid.copy()
    for i in np.flatnonzero(s.poses.mask("calibration-translation"))[2:]:
        valid[(s.frames.t_s >= s.poses.t_start_s[i]) & (s.frames.t_s <= s.poses.t_end_s[i])] = 0
    frames = dataclasses.replace(s.frames, valid=valid)
    with pytest.raises(CalibrationError, match="with valid frames: 2 translation"):
        calibrate(s.poses, frames)


@pytest.mark.parametrize(
    ("kind", "pos_mm", "rot_deg", "fps", "bound_deg", "bound_mm"),
    [("ir", 0.05, 0.03, 8.0, 0.013, 0.08), ("surface", 0.3, 0.06, 4.0, 0.08, 0.64)],
)
def test_cramer_rao_bound_matches_the_notes(kind, pos_mm, rot_deg, fps, bound_deg, bound_mm):
    """paper-2016, 15 s dwell: the notes quote 0.013° / 0.08 mm (IR), 0.08° / 0.64 mm."""
    proto = get_protocol("paper-2016")
    truth = Extrinsics.random(kind, np.random.default_rng(9))
    b = cramer_rao_bound(
        proto.intended,
        [p.phase for p in proto.poses],
        np.full(len(proto), int(15 * fps)),
        FrameNoise(np.full(3, pos_mm), np.full(3, rot_deg)),
        truth.R_HA,
        truth.delta_AM_mm,
        truth.delta_HN_mm,
        truth.R_AM,
    )
    assert b["R_HA_deg"] == pytest.approx(bound_deg, rel=0.1)
    assert b["delta_HN_mm"] == pytest.approx(bound_mm, rel=0.1)


def test_handedness_mismatch_of_a_surface_tracker_is_named():
    s = simulate_session(DAILY, "hd-surface-like", seed=8)
    with pytest.raises(CalibrationError, match="handedness mismatch in the calibration trans"):
        calibrate(s.poses, _mirror(s.frames, np.diag([1.0, 1.0, -1.0])))


def test_mirrored_orientations_alone_are_named():
    """Positions mapped correctly, but the importer mirrored the rotation axes."""
    s = simulate_session(DAILY, "polaris-like", seed=9)
    S = np.diag([1.0, -1.0, 1.0])
    mirrored = _mirror(s.frames, S)
    only_rot = dataclasses.replace(s.frames, quat_wxyz=mirrored.quat_wxyz)
    with pytest.raises(CalibrationError, match="handedness mismatch in the calibration rot"):
        calibrate(s.poses, only_rot)
