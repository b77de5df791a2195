"""Predict what a protocol will measure before it runs: the Cramér–Rao bound of its
calibration, that uncertainty propagated to every evaluation pose, and the session time.

The joint calibration is efficient (it sits at the bound in simulation, docs/method.md),
so the bound *is* the prediction. For a tracker preset (its per-axis frame noise along the
phantom's axes, frame rate and dropout) and a protocol (poses and dwells):

* each calibration pose's mean has the covariance ``Σ_frame / n + σ_p² I`` (``n`` the
  expected valid frames of its dwell, ``σ_p`` the phantom's pose-to-pose scatter), and the
  Fisher information of the joint model is ``JᵀJ`` of the whitened residuals;
* the information depends a little on the unknown set-up (where the camera is, where the
  tracked point is), so it is averaged over ``n_setups`` random set-ups of the tracker's
  kind (:meth:`Extrinsics.random`, fixed seed), as covariances;
* the calibration's covariance is propagated to each evaluation pose's six-axis error
  (``J_i C J_iᵀ``, :func:`app.core.evaluation.calibration_error_covariance`) and the pose's
  own frame noise and the phantom scatter are added: ``u² = u_cal² + SD²/n + σ_p²``.

After a session, :func:`calibration_pose_gain` turns the same information round: which
calibration poses, added to the ones measured, would shrink the calibration's share of
the judged poses' uncertainty the most (the advice of a weak-calibration warning).

The session time counts each pose's dwell (an adaptive dwell at the time its target
needs), the settle margin and a move whose duration follows the hexapod's longest strut
stroke (``stroke / strut speed + acceleration time``, the simulated phantom's figures).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from app.core.calibration import (
    DEFAULT_NOISE_DEG,
    DEFAULT_NOISE_MM,
    Calibration,
    CalibrationModel,
    FrameNoise,
    inverse_fisher,
    jacobian,
    whitening,
)
from app.core.data import PHASES, PoseTable
from app.core.evaluation import Z95, Evaluation, calibration_error_covariance
from app.core.kinematics import PhantomGeometry, inverse_kinematics
from app.core.protocols import Protocol
from app.core.simulator import (
    PHANTOM_ERROR_DEG,
    PHANTOM_ERROR_MM,
    Extrinsics,
    TrackerPreset,
    get_preset,
)
from app.core.tolerances import ToleranceProfile, get_profile
from app.core.transforms import AXES, EULER_SEQ

CAL_T, CAL_R, EVAL = PHASES
#: The simulated phantom's strut speed and acceleration time (app.hardware.phantom).
STRUT_SPEED_MM_S = 8.0
ACCEL_TIME_S = 0.3
PARAMETERS: tuple[str, ...] = ("R_HA_deg", "delta_AM_mm", "delta_HN_mm", "R_AM_deg")


@dataclass
class ProtocolPrediction:
    """What :func:`predict_protocol` expects; ``to_dict`` is the CLI's and API's answer."""

    protocol: dict[str, Any]
    tracker: dict[str, Any]
    n_setups: int
    phantom_error: dict[str, float]
    #: RMS norm ``sqrt(trace)`` of each parameter block's 1σ, and its three axes
    calibration: dict[str, float]
    calibration_axes: dict[str, list[float]]
    covariance: NDArray[np.float64]
    poses: list[dict[str, Any]] = field(default_factory=list)
    max_u_error: dict[str, float] = field(default_factory=dict)
    time_s: dict[str, float] = field(default_factory=dict)
    profile: str = "srs"

    def to_dict(self) -> dict[str, Any]:
        return {
            "protocol": self.protocol,
            "tracker": self.tracker,
            "profile": self.profile,
            "n_setups": self.n_setups,
            "phantom_error": self.phantom_error,
            "calibration": self.calibration,
            "calibration_axes": self.calibration_axes,
            "evaluation": {"poses": self.poses, "max_u_error": self.max_u_error},
            "time_s": self.time_s,
        }


def frames_per_pose(
    protocol: Protocol, preset: TrackerPreset, profile: ToleranceProfile
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(expected valid frames, dwell s) per pose. An adaptive dwell lasts as long as its
    target needs for the preset's worst-axis noise, within its minimum and maximum."""
    rate = preset.frame_rate_hz
    keep = 1.0 - preset.dropout_fraction
    dwell = np.array([protocol.dwell_of(p) for p in protocol.poses], dtype=float)
    ad = protocol.adaptive_dwell
    if ad is not None:
        t_mm, t_deg = ad.targets(profile.translation_tolerance_mm, profile.rotation_tolerance_deg)
        need = max(
            (max(preset.position_noise_mm) / t_mm) ** 2,
            (max(preset.rotation_noise_deg) / t_deg) ** 2,
            float(ad.min_frames),
        )
        t = max(ad.min_dwell_s, need / (rate * keep))
        dwell = np.full(len(protocol), min(t, ad.max_dwell_s))
    n = np.maximum(np.floor(dwell * rate) * keep, 1.0)
    return n, dwell


def move_times_s(
    protocol: Protocol,
    geometry: PhantomGeometry | None = None,
    strut_speed_mm_s: float = STRUT_SPEED_MM_S,
    accel_time_s: float = ACCEL_TIME_S,
) -> NDArray[np.float64]:
    """Each move's duration (from home to the first pose, then pose to pose)."""
    g = geometry or PhantomGeometry()
    poses = np.vstack([np.zeros((1, 6)), protocol.intended])
    L = inverse_kinematics(g, poses)
    stroke = np.max(np.abs(np.diff(L, axis=0)), axis=1)
    return stroke / strut_speed_mm_s + accel_time_s


def _frame_covariances(
    preset: TrackerPreset, R_AH: Rotation
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(position mm², rotation rad²) frame covariances in A: the preset's noise is along
    the phantom's axes (app.core.simulator), turned into the tracker's."""
    M = R_AH.as_matrix()
    cp = M @ np.diag(np.asarray(preset.position_noise_mm) ** 2) @ M.T
    cr = M @ np.diag(np.deg2rad(np.asarray(preset.rotation_noise_deg)) ** 2) @ M.T
    return cp, cr


def calibration_covariance(
    reference: NDArray[np.float64],
    n_frames: NDArray[np.float64],
    preset: TrackerPreset,
    extrinsics: Extrinsics,
    pose_scatter_mm: float = PHANTOM_ERROR_MM,
    pose_scatter_deg: float = PHANTOM_ERROR_DEG,
) -> NDArray[np.float64]:
    """Inverse Fisher information (12 × 12, the order of :meth:`Calibration.perturbed`) of
    the joint calibration from calibration poses at ``reference`` with ``n_frames`` each."""
    ref = np.asarray(reference, dtype=float).reshape(-1, 6)
    R_ref = Rotation.from_euler(EULER_SEQ, ref[:, 3:], degrees=True)
    ex = extrinsics
    R_AH, R_HA = ex.R_AH, ex.R_HA
    d_HN, d_AM = ex.delta_HN_mm, ex.delta_AM_mm
    pos = d_AM + R_AH.apply(ref[:, :3] + R_ref.apply(d_HN) - d_HN)
    rot = R_AH * R_ref * R_HA * ex.R_AM
    cp, cr = _frame_covariances(preset, R_AH)
    n = np.asarray(n_frames, dtype=float)
    model = CalibrationModel(
        R_HA0=R_HA,
        R_AM0=ex.R_AM,
        delta=ref[:, :3],
        R_ref=R_ref,
        pos=pos,
        rot=rot,
        Wp=whitening(cp, n, pose_scatter_mm),
        Wr=whitening(cr, n, math.radians(pose_scatter_deg)),
    )
    x = np.concatenate([np.zeros(3), d_AM, d_HN, np.zeros(3)])
    every = np.ones(len(ref), dtype=bool)
    J = jacobian(lambda z: model.residuals(z, every), x, slice(0, 12), 1e-6)
    cov: NDArray[np.float64] = np.linalg.inv(J.T @ J).astype(np.float64)
    return cov


def _block_norms(cov: NDArray[np.float64]) -> tuple[dict[str, float], dict[str, list[float]]]:
    norms, axes = {}, {}
    for k, name in enumerate(PARAMETERS):
        sl = slice(3 * k, 3 * k + 3)
        d = np.sqrt(np.diag(cov)[sl])
        if name.endswith("_deg"):
            d = np.degrees(d)
        norms[name] = float(np.sqrt(np.sum(d**2)))
        axes[name] = [float(v) for v in d]
    return norms, axes


def predict_protocol(
    protocol: Protocol,
    preset: str | TrackerPreset,
    profile: str | ToleranceProfile = "srs",
    *,
    n_setups: int = 8,
    seed: int = 0,
    phantom_error: bool = True,
    geometry: PhantomGeometry | None = None,
) -> ProtocolPrediction:
    """Predict a protocol's calibration and evaluation uncertainty and its session time
    with a tracker preset (see the module docstring)."""
    pr = get_preset(preset)
    prof = get_profile(profile)
    if not 1 <= n_setups <= 64:
        raise ValueError("n_setups must be in [1, 64]")
    n, dwell = frames_per_pose(protocol, pr, prof)
    phases = np.array([p.phase for p in protocol.poses])
    cal = np.isin(phases, (CAL_T, CAL_R))
    ev = phases == EVAL
    ref = protocol.intended
    sp_mm = PHANTOM_ERROR_MM if phantom_error else 0.0
    sp_deg = PHANTOM_ERROR_DEG if phantom_error else 0.0
    rng = np.random.default_rng(seed)
    setups = [Extrinsics.random(pr.kind, rng) for _ in range(n_setups)]

    covs, u_cal = [], []
    for ex in setups:
        C = calibration_covariance(ref[cal], n[cal], pr, ex, sp_mm, sp_deg)
        covs.append(C)
        if ev.any():
            c = Calibration(
                method="joint",
                R_HA=ex.R_HA,
                delta_AM_mm=ex.delta_AM_mm,
                R_AM=ex.R_AM,
                delta_HN_mm=ex.delta_HN_mm,
                condition_number=math.nan,
                n_poses={},
                covariance=C,
            )
            R_e = Rotation.from_euler(EULER_SEQ, ref[ev, 3:], degrees=True)
            pos = ex.delta_AM_mm + ex.R_AH.apply(
                ref[ev, :3] + R_e.apply(ex.delta_HN_mm) - ex.delta_HN_mm
            )
            quat = (ex.R_AH * R_e * ex.R_HA * ex.R_AM).as_quat(scalar_first=True)
            sig = calibration_error_covariance(c, pos, np.atleast_2d(quat), ref[ev])
            assert sig is not None
            u_cal.append(np.diagonal(sig, axis1=1, axis2=2))  # (m, 6), mm² and deg²
    cov = np.mean(covs, axis=0)
    norms, axes = _block_norms(cov)

    poses_out: list[dict[str, Any]] = []
    max_u: dict[str, float] = {}
    if ev.any():
        var_cal = np.mean(u_cal, axis=0)
        # Frame noise of a pose's mean in H: the translation also carries the rotation
        # noise through the lever arm (ω × δ_HN), averaged over the set-ups.
        sp = np.asarray(pr.position_noise_mm) ** 2
        sr = np.deg2rad(np.asarray(pr.rotation_noise_deg)) ** 2
        lever = np.mean(
            [
                np.diag(_cross(ex.delta_HN_mm) @ np.diag(sr) @ _cross(ex.delta_HN_mm).T)
                for ex in setups
            ],
            axis=0,
        )
        frame_var = np.concatenate([sp + lever, np.degrees(np.sqrt(sr)) ** 2])
        scatter = np.array([sp_mm] * 3 + [sp_deg] * 3) ** 2
        u = np.sqrt(var_cal + frame_var[None, :] / n[ev][:, None] + scatter[None, :])
        ids = [p.pose_id for p in protocol.poses if p.phase == EVAL]
        for i, pid in enumerate(ids):
            poses_out.append(
                {
                    "pose_id": pid,
                    "n_frames": float(n[ev][i]),
                    "u_calibration": dict(zip(AXES, map(float, np.sqrt(var_cal[i])), strict=True)),
                    "u_error": dict(zip(AXES, map(float, u[i]), strict=True)),
                }
            )
        max_u = dict(zip(AXES, map(float, u.max(axis=0)), strict=True))

    moves = move_times_s(protocol, geometry)
    margin = protocol.settle_margin_s
    per_pose = dwell + margin + moves
    time_s = {
        "total": float(per_pose.sum()),
        "calibration": float(per_pose[cal].sum()),
        "evaluation": float(per_pose[ev].sum()),
        "dwell": float(dwell.sum()),
        "moves": float(moves.sum()),
    }
    return ProtocolPrediction(
        protocol={
            "name": protocol.name,
            "version": protocol.version,
            "n_calibration": int(cal.sum()),
            "n_evaluation": int(ev.sum()),
            "adaptive_dwell": protocol.adaptive_dwell is not None,
        },
        tracker={
            "preset": pr.name,
            "kind": pr.kind,
            "frame_rate_hz": pr.frame_rate_hz,
            "position_noise_mm": list(pr.position_noise_mm),
            "rotation_noise_deg": list(pr.rotation_noise_deg),
        },
        n_setups=n_setups,
        phantom_error={"sd_mm": sp_mm, "sd_deg": sp_deg},
        calibration=norms,
        calibration_axes=axes,
        covariance=cov,
        poses=poses_out,
        max_u_error=max_u,
        time_s=time_s,
        profile=prof.name,
    )


def _cross(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """The matrix of ``w ↦ w × v`` (a small rotation's effect on a point at ``v``)."""
    x, y, z = v
    return -np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])


def format_prediction(pred: ProtocolPrediction) -> str:
    """The prediction as text for the terminal."""
    d = pred.to_dict()
    tr = d["tracker"]
    lines = [
        f"protocol {d['protocol']['name']} v{d['protocol']['version']}: "
        f"{d['protocol']['n_calibration']} calibration + {d['protocol']['n_evaluation']} "
        f"evaluation poses",
        f"tracker {tr['preset']} ({tr['kind']}, {tr['frame_rate_hz']:g} fps, noise "
        + "/".join(f"{v:g}" for v in tr["position_noise_mm"])
        + " mm, "
        + "/".join(f"{v:g}" for v in tr["rotation_noise_deg"])
        + "°)",
        f"predicted calibration uncertainty (1σ, Cramér–Rao bound, {d['n_setups']} set-ups):",
    ]
    for name in PARAMETERS:
        unit = "°" if name.endswith("_deg") else " mm"
        ax = ", ".join(f"{v:.3g}" for v in d["calibration_axes"][name])
        label = name.rsplit("_", 1)[0]
        lines.append(f"  {label:<9} {d['calibration'][name]:.3g}{unit}  ({ax})")
    if d["evaluation"]["poses"]:
        lines.append(
            f"predicted uncertainty of each evaluation error (1σ; profile {d['profile']}):"
        )
        lines.append("  pose                     " + " ".join(f"{a:>10}" for a in AXES))
        for p in d["evaluation"]["poses"]:
            cells = " ".join(f"{p['u_error'][a]:10.4f}" for a in AXES)
            lines.append(f"  {p['pose_id']:<24} {cells}")
        cells = " ".join(f"{d['evaluation']['max_u_error'][a]:10.4f}" for a in AXES)
        lines.append(f"  {'worst':<24} {cells}")
    t = d["time_s"]
    lines.append(
        f"session time {t['total'] / 60:.1f} min (calibration {t['calibration'] / 60:.1f} min, "
        f"evaluation {t['evaluation'] / 60:.1f} min; dwell {t['dwell'] / 60:.1f} min, "
        f"moves {t['moves'] / 60:.1f} min)"
    )
    return "\n".join(lines)


# ----------------------------------------------------------------------------- advice

#: Candidate additions to a calibration protocol, each a ± pair, for the advice of
#: :func:`calibration_pose_gain`.
CANDIDATE_POSES: tuple[tuple[str, str, tuple[float, ...]], ...] = (
    ("pitch ±5° at the isocentre", CAL_R, (0, 0, 0, 5, 0, 0)),
    ("roll ±5° at the isocentre", CAL_R, (0, 0, 0, 0, 5, 0)),
    ("yaw ±5° at the isocentre", CAL_R, (0, 0, 0, 0, 0, 5)),
    ("LR ±10 mm translations", CAL_T, (10, 0, 0, 0, 0, 0)),
    ("SI ±10 mm translations", CAL_T, (0, 10, 0, 0, 0, 0)),
    ("AP ±10 mm translations", CAL_T, (0, 0, 10, 0, 0, 0)),
)


def _fisher_of_poses(
    cal: Calibration, pose6: NDArray[np.float64], n_frames: int
) -> NDArray[np.float64]:
    """Fisher information (12 × 12) that calibration poses at ``pose6`` would add, with
    ``n_frames`` frames each at the calibration's frame noise and pose scatter."""
    noise = cal.noise or FrameNoise(np.full(3, DEFAULT_NOISE_MM), np.full(3, DEFAULT_NOISE_DEG))
    cov_p, cov_r = noise.covariances()
    pos, rot = cal.predict(pose6)
    n = np.full(len(pose6), max(int(n_frames), 1))
    model = CalibrationModel(
        R_HA0=cal.R_HA,
        R_AM0=cal.R_AM,
        delta=pose6[:, :3],
        R_ref=Rotation.from_euler(EULER_SEQ, pose6[:, 3:], degrees=True),
        pos=pos,
        rot=rot,
        Wp=whitening(cov_p, n, cal.pose_scatter_mm),
        Wr=whitening(cov_r, n, float(np.deg2rad(cal.pose_scatter_deg))),
    )
    x = np.concatenate([np.zeros(3), cal.delta_AM_mm, cal.delta_HN_mm, np.zeros(3)])
    everything = np.ones(len(pose6), dtype=bool)
    J = jacobian(lambda z: model.residuals(z, everything), x, slice(0, 12), 1e-6)
    return J.T @ J


def calibration_pose_gain(
    poses: PoseTable,
    cal: Calibration,
    ev: Evaluation,
    judged: NDArray[np.bool_],
    profile: ToleranceProfile,
) -> list[tuple[str, float]]:
    """Which candidate calibration poses would best cut the calibration's uncertainty at
    the judged evaluation poses: ``[(name, worst ratio after adding it)]``, best first.

    The ratio is the worst, over judged poses and axes, of the calibration's 95 %
    uncertainty over the profile's tolerance. Each candidate ± pair's Fisher information
    is added to the calibration's own (the inverse of its covariance) and propagated to
    the judged poses' errors as in the evaluation.
    """
    if cal.covariance is None or not judged.any():
        return []
    F = np.linalg.pinv(cal.covariance)
    cal_n = [e["n_frames"] for e in cal.residuals.get("poses", []) if e.get("used")]
    n_frames = int(np.median(cal_n)) if cal_n else 10
    ref = ev.reference[judged]
    pos, rot = cal.predict(ref)
    quat = rot.as_quat(scalar_first=True)
    tol = np.array([profile.limits(a)[0] for a in AXES])
    out = []
    for name, _phase, p6 in CANDIDATE_POSES:
        v = np.asarray(p6, dtype=float)
        cand = np.vstack([v, -v])
        C_new = inverse_fisher(F + _fisher_of_poses(cal, cand, n_frames))
        trial = Calibration(**{**cal.__dict__, "covariance": C_new})
        c = calibration_error_covariance(trial, pos, quat, ref)
        if c is None:
            continue
        u = np.sqrt(np.clip(np.diagonal(c, axis1=1, axis2=2), 0, None))
        out.append((name, float(np.max(Z95 * u / tol))))
    return sorted(out, key=lambda t: t[1])
