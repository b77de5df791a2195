"""What the verdict measures: accuracy and precision apart, 3D limits, honest uncertainty,
the calibration's own covariance, the room frame. Monte Carlo figures use fixed seeds and
the project's simulator; their runtimes are reported by ``pytest --durations``."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.core.calibration import CalibrationError, CalibrationModel, calibrate, whitening
from app.core.protocols import Protocol, ProtocolPose, get_protocol
from app.core.simulator import TrackerPreset, simulate_session
from app.core.tolerances import SRS, fmt_vs
from app.qa import AnalysisError, TrackingQA

PAPER = get_protocol("paper-2016")
CAL_POSES = tuple(q for q in PAPER.poses if q.phase != "evaluation")
#: The srs verdict depends only on the poses srs judges (within 5 mm and 1°); simulating
#: just those and the calibration halves the Monte Carlo's cost without changing it.
SRS_POSES = tuple(
    q for q, v in zip(PAPER.poses, PAPER.intended, strict=True)
    if q.phase == "evaluation" and SRS.in_workspace(v)
)  # fmt: skip
SRS_SUBSET = Protocol(name="paper-2016", poses=CAL_POSES + SRS_POSES, dwell_s=PAPER.dwell_s)
CAL_ONLY = Protocol(name="paper-2016-calibration", poses=CAL_POSES, dwell_s=PAPER.dwell_s)


def surface(noise_mm: float, fps: float = 4.0) -> TrackerPreset:
    """Zero bias: white noise only (rotation noise of the HD preset)."""
    return TrackerPreset(
        name=f"noise-{noise_mm}",
        kind="surface",
        frame_rate_hz=fps,
        position_noise_mm=(noise_mm,) * 3,
        rotation_noise_deg=(0.035, 0.065, 0.055),
    )


IR = TrackerPreset(
    name="ir-noise",
    kind="ir",
    frame_rate_hz=8.0,
    position_noise_mm=(0.04, 0.05, 0.03),
    rotation_noise_deg=(0.025, 0.02, 0.025),
)


# ----------------------------------------------------------------------------- Monte Carlo


@pytest.mark.slow
def test_noise_alone_is_not_a_tolerance():
    """Zero bias, 0.45 mm frame noise at 4 fps, paper-2016: srs ``ok`` in ≥ 95 of 100
    (it was tolerance in 10 of 10 when RMSE mixed noise into accuracy). Offset given as 0:
    this measures the verdict, the clock estimate has its own tests."""
    statuses = []
    for seed in range(100):
        s = simulate_session(SRS_SUBSET, surface(0.45), seed=seed)
        statuses.append(TrackingQA(s.poses, s.frames).analyze(time_offset_s=0.0).verdict.status)
    n_ok = statuses.count("ok")
    print(f"noise 0.45 mm @ 4 fps: srs ok in {n_ok}/100")
    assert n_ok >= 95


@pytest.mark.slow
@pytest.mark.parametrize("noise_mm, fps", [(0.5, 4.0), (0.05, 4.0)])
def test_a_planted_bias_gives_the_right_level(noise_mm, fps):
    """0.8 mm → tolerance and 1.2 mm → action in ≥ 99 of 100, in a random 3D direction on
    a random judged pose. Both are planted in the same session on two different poses and
    judged per pose: the calibration does not see evaluation poses, so each pose's status
    is the verdict a session with only that bias would get, provided every other judged
    pose is ok (checked too)."""
    ids = [q.pose_id for q in SRS_POSES]
    good_tol = good_act = others_ok = 0
    for seed in range(100):
        rng = np.random.default_rng(1000 + seed)
        a, b = rng.choice(ids, 2, replace=False)
        da, db = rng.normal(size=3), rng.normal(size=3)
        bias = {a: [*(0.8 * da / np.linalg.norm(da)), 0, 0, 0]}
        bias[b] = [*(1.2 * db / np.linalg.norm(db)), 0, 0, 0]
        s = simulate_session(SRS_SUBSET, surface(noise_mm, fps), seed=seed, pose_bias=bias)
        res = TrackingQA(s.poses, s.frames).analyze(time_offset_s=0.0)
        st = dict(zip(res.evaluation.pose_id, res.verdict.pose_status, strict=True))
        good_tol += st[a] == "tolerance"
        good_act += st[b] == "action"
        others_ok += all(st[p] == "ok" for p in ids if p not in (a, b))
    print(f"bias @ {noise_mm} mm: 0.8→tolerance {good_tol}, 1.2→action {good_act}, rest ok "
          f"{others_ok} (of 100)")  # fmt: skip
    assert good_tol >= 99 and good_act >= 99 and others_ok >= 99


def _coverage(preset: TrackerPreset, phantom_error: bool) -> tuple[float, list[float]]:
    z = []
    for seed in range(100):
        s = simulate_session(CAL_ONLY, preset, seed=seed, phantom_error=phantom_error)
        c = calibrate(s.poses, s.frames)
        ex = s.truth["extrinsics"]
        R_HA = Rotation.from_matrix(np.array(ex["R_HA"]))
        R_AM = Rotation.from_matrix(np.array(ex["R_AM"]))
        err = np.concatenate(
            [
                (R_HA * c.R_HA.inv()).as_rotvec(),
                np.array(ex["delta_AM_mm"]) - c.delta_AM_mm,
                np.array(ex["delta_HN_mm"]) - c.delta_HN_mm,
                (R_AM * c.R_AM.inv()).as_rotvec(),
            ]
        )
        z.append(err / np.sqrt(np.diag(c.covariance)))
    inside = np.abs(np.array(z)) <= 2.0
    return float(inside.mean()), [float(inside[:, k : k + 3].mean()) for k in (0, 3, 6, 9)]


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["ir", "surface"])
@pytest.mark.parametrize("phantom_error", [False, True])
def test_calibration_uncertainty_is_honest(kind, phantom_error):
    """±2σ of all 12 calibration parameters covers the truth 93-97 % of the time over 100
    seeds (nominal 95.4 %), at IR and surface noise, with and without phantom error: the
    pose-to-pose scatter is a variance component estimated from the data, not a floor."""
    preset = IR if kind == "ir" else surface(0.35)
    cov, blocks = _coverage(preset, phantom_error)
    print(f"coverage {kind} phantom_error={phantom_error}: {cov:.3f} {np.round(blocks, 3)}")
    assert 0.93 <= cov <= 0.97


# ----------------------------------------------------------------------------- unit checks


def test_variance_component_is_estimated_small_or_large():
    clean = simulate_session(CAL_ONLY, IR, seed=2, phantom_error=False)
    c = calibrate(clean.poses, clean.frames)
    assert c.pose_scatter_mm < 0.005 and c.pose_scatter_deg < 0.002
    s = simulate_session(CAL_ONLY, IR, seed=2, phantom_error=True)  # 0.015 mm, 0.005°
    c = calibrate(s.poses, s.frames)
    assert 0.008 < c.pose_scatter_mm < 0.025 and 0.002 < c.pose_scatter_deg < 0.009
    assert c.chi2_per_dof == pytest.approx(1.0, abs=0.05)
    fixed = calibrate(s.poses, s.frames, pose_floor_mm=0.02, pose_floor_deg=0.01)
    assert fixed.pose_scatter_mm == 0.02 and fixed.pose_scatter_deg == pytest.approx(0.01)


def test_matrix_residuals_match_the_rotation_model():
    s = simulate_session(CAL_ONLY, IR, seed=5)
    c = calibrate(s.poses, s.frames)
    rng = np.random.default_rng(0)
    m = len(CAL_POSES)
    R_ref = Rotation.from_euler("xyz", s.poses.intended[:, 3:], degrees=True)
    model = CalibrationModel(
        R_HA0=c.R_HA,
        R_AM0=c.R_AM,
        delta=s.poses.intended[:, :3],
        R_ref=R_ref,
        pos=rng.normal(size=(m, 3)),
        rot=Rotation.random(m, random_state=1),
        Wp=whitening(np.eye(3), np.ones(m, dtype=np.int64), 0.0),
        Wr=whitening(np.eye(3), np.ones(m, dtype=np.int64), 0.0),
    )
    x = np.concatenate([rng.normal(0, 0.01, 3), c.delta_AM_mm, c.delta_HN_mm, [0.01, -0.02, 0]])
    e_p, e_r = model.raw(x)
    r = model.residuals(x, np.ones(m, dtype=bool)).reshape(2, m, 3)
    np.testing.assert_allclose(r[0], e_p, atol=1e-9)
    np.testing.assert_allclose(r[1], e_r, atol=1e-9)


def test_accuracy_and_precision_are_judged_apart():
    """A noisy but unbiased tracker is ok; the same noise with a 0.6 mm bias along LR and
    AP (0.36, 0, −0.48 → 0.6 mm in 3D) is tolerance through the 3D limit alone."""
    s = simulate_session(SRS_SUBSET, surface(0.3), seed=3)
    res = TrackingQA(s.poses, s.frames).analyze(time_offset_s=0.0)
    assert res.verdict.status == "ok"
    ev = res.evaluation
    assert (ev.rmse[:, :3] > np.abs(ev.error[:, :3])).all()  # RMSE still reported
    bias = {"E-iso-none": [0.36, 0, -0.48, 0, 0, 0]}
    b = simulate_session(SRS_SUBSET, surface(0.05, 8.0), seed=3, pose_bias=bias)
    res = TrackingQA(b.poses, b.frames).analyze(time_offset_s=0.0)
    reasons = [r for r in res.verdict.reasons if r["level"] != "ok"]
    assert res.verdict.status == "tolerance"
    assert [r["axis"] for r in reasons] == ["vector_mm"]
    assert reasons[0]["value"] == pytest.approx(0.6, abs=0.03)
    p = {q["pose_id"]: q for q in res.to_dict()["evaluation"]["poses"]}["E-iso-none"]
    lo, hi = p["vector_error_ci95_mm"]
    assert lo < 0.6 < hi and p["accuracy_ci95"]["lr_mm"][0] < 0.36 < p["accuracy_ci95"]["lr_mm"][1]


def test_precision_limit_catches_a_noisy_tracker():
    s = simulate_session(SRS_SUBSET, surface(0.9), seed=4)
    res = TrackingQA(s.poses, s.frames).analyze(time_offset_s=0.0)
    kinds = {r["kind"] for r in res.verdict.reasons if r["level"] != "ok"}
    assert "precision" in kinds and res.verdict.status in ("tolerance", "action")


def test_a_straddling_interval_is_borderline():
    ok, reason = SRS.judge_accuracy(
        "p",
        {
            "error": np.array([0.48, 0, 0, 0, 0, 0]),
            "u_error": np.array([0.05, 0.01, 0.01, 0.001, 0.001, 0.001]),
            "sd": np.full(6, 0.1),
            "vector_mm": 0.48,
            "u_vector_mm": 0.05,
            "angle_deg": 0.0,
            "u_angle_deg": 0.001,
            "availability": 1.0,
        },
    )
    assert ok == "ok" and reason and all(r["borderline"] for r in reason)
    assert "borderline: 95% CI 0.38–0.58 mm straddles 0.5 mm" in reason[0]["message"]


def test_messages_show_the_deciding_digit():
    assert fmt_vs(0.5023, 0.5) == "0.502"
    assert fmt_vs(0.61, 0.5) == "0.61"
    assert fmt_vs(0.50004, 0.5) == "0.50004"
    status, reasons = SRS.judge_accuracy(
        "p",
        {
            "error": np.array([0, 0.5023, 0, 0, 0, 0]),
            "u_error": np.full(6, np.nan),
            "sd": np.full(6, 0.1),
            "vector_mm": 0.5023,
            "u_vector_mm": float("nan"),
            "angle_deg": 0.0,
            "u_angle_deg": float("nan"),
            "availability": 1.0,
        },
    )
    assert status == "tolerance"
    assert reasons[0]["message"] == "p: SI mean error 0.502 mm > 0.5 mm tolerance"
    assert "np.float64" not in repr([r["message"] for r in reasons])


def test_rotation_errors_are_in_the_room_frame():
    """A 0.3° tilt about the room's LR axis at 45° of yaw is pitch 0.3° (tolerance), not
    pitch 0.21° and roll −0.21° in the moved frame (both ok)."""
    poses = (*CAL_POSES, ProtocolPose("E-yaw45", "evaluation", yaw_deg=45.0))
    proto = Protocol(name="room", poses=poses, dwell_s=5.0)
    tilt = Rotation.from_euler("x", 0.3, degrees=True) * Rotation.from_euler("z", 45, degrees=True)
    seen = tilt.as_euler("xyz", degrees=True) - np.array([0, 0, 45.0])
    s = simulate_session(
        proto, IR, seed=6, phantom_error=False, pose_bias={"E-yaw45": [0, 0, 0, *seen]}
    )
    prof = SRS.to_dict() | {"workspace_rotation_deg": None, "name": "srs-all"}
    res = TrackingQA(s.poses, s.frames).analyze(profile=prof, time_offset_s=0.0)
    e = res.evaluation.error[0]
    assert e[3] == pytest.approx(0.3, abs=0.01) and abs(e[4]) < 0.01 and abs(e[5]) < 0.01
    assert res.verdict.status == "tolerance"


def _weak(pitch_deg: float, roll_deg: float) -> Protocol:
    rot = (
        ProtocolPose("CR01", "calibration-rotation", pitch_deg=pitch_deg),
        ProtocolPose("CR02", "calibration-rotation", pitch_deg=-pitch_deg),
        ProtocolPose("CR03", "calibration-rotation", roll_deg=roll_deg),
        ProtocolPose("CR04", "calibration-rotation", roll_deg=-roll_deg),
    )
    cal_t = tuple(q for q in CAL_POSES if q.phase == "calibration-translation")
    return Protocol(name="weak", poses=cal_t + rot + SRS_POSES, dwell_s=PAPER.dwell_s)


def test_a_nearly_degenerate_calibration_is_refused_and_the_fix_named():
    """Pitch ±3° with roll ±0.05°: the lever arm is barely determined along LR. Its
    covariance, propagated to the judged poses, exceeds half the tolerance: refused, with
    the poses that would fix it. Roll ±3° instead passes."""
    s = simulate_session(_weak(3.0, 0.05), "polaris-like", seed=2)
    with pytest.raises(AnalysisError, match="weak calibration") as ei:
        TrackingQA(s.poses, s.frames).analyze(time_offset_s=0.0)
    msg = ei.value.message
    assert "tolerance (the limit is 0.5 ×)" in msg and "E-iso-" in msg
    assert "roll ±5° at the isocentre" in msg or "yaw ±5° at the isocentre" in msg
    good = simulate_session(_weak(3.0, 3.0), "polaris-like", seed=2)
    res = TrackingQA(good.poses, good.frames).analyze(time_offset_s=0.0)
    assert res.verdict.status == "ok"
    assert (res.evaluation.u_calibration[:, :3] < 0.05).all()


def test_sequential_refuses_rotating_translation_poses():
    """A pose file whose calibration translations also pitch 1° (the protocol type refuses
    that, a file need not): the sequential method refuses it, the joint fit models it."""
    ct = [q.pose_id for q in CAL_POSES if q.phase == "calibration-translation"]
    s = simulate_session(
        CAL_ONLY, IR, seed=7, phantom_error=False, pose_bias={p: [0, 0, 0, 1.0, 0, 0] for p in ct}
    )
    intended = s.poses.intended.copy()
    intended[: len(ct), 3] = 1.0
    poses = dataclasses.replace(s.poses, intended=intended, achieved=intended)
    with pytest.raises(CalibrationError, match="sequential method needs calibration-translation"):
        calibrate(poses, s.frames, method="sequential")
    c = calibrate(poses, s.frames, method="joint")
    truth = Rotation.from_matrix(np.array(s.truth["extrinsics"]["R_HA"]))
    assert np.rad2deg((truth * c.R_HA.inv()).magnitude()) < 0.05
