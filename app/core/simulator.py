"""A 6DOF tracker simulator with a hidden truth, for testing the calibration and the analysis.

It implements the forward model of the method notes (section 1)::

    δ_AM'_i = δ_AH + R_AH (δ_HH'_i + R_HH'_i δ_HN)
    R_AM'_i = R_AH R_HH'_i R_HM

An IR marker tracker sits metres away at an arbitrary orientation. A surface tracker
reports motion relative to its reference surface, so ``δ_AM = 0`` and ``R_AM = I``; its
axes are close to, but not exactly, the phantom's.

On top of the ideal model a preset adds per-axis white noise, dropouts, optional
systematic errors (a scale error of the reported displacement and of the reported
rotation, and a translation error that grows with the rotation angle, which is how surface
systems degrade), and failure to track beyond a tilt that shrinks with the distance from
the isocentre (seed, Sec. 4). Noise and systematic errors are specified in the phantom's
axes (LR, SI, AP; pitch, roll, yaw) so that a preset reads like the table it imitates.

Everything is vectorised: a million frames take a second or two.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from app.core.data import FrameSet, PoseTable
from app.core.protocols import Protocol
from app.core.vocab import DeviceKind

TRACKER_KINDS: tuple[DeviceKind, ...] = tuple(DeviceKind)
MOVES: tuple[str, ...] = ("linear", "realistic")
WHILE_MOVING: tuple[str, ...] = ("track", "garbage", "invalid")


def _vec3(value: ArrayLike, what: str) -> NDArray[np.float64]:
    v = np.broadcast_to(np.asarray(value, dtype=float), (3,)).copy()
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{what} must be finite")
    return v


@dataclass(frozen=True)
class TrackerPreset:
    """What a simulated tracker gets wrong, and how often it reports.

    Noise is the per-frame standard deviation along the phantom's axes. ``scale_error`` is
    the fractional error of the reported translation of the platform from the isocentre;
    ``rotation_scale_error`` the fractional error of the reported rotation per axis;
    ``rotation_coupling_mm_per_deg_cm`` a translation error per degree of rotation and per
    centimetre from the isocentre (surface systems degrade off-centre when rotated).
    Tracking is lost when the tilt (pitch and roll combined) exceeds
    ``track_limit_deg − track_limit_shrink_deg_per_mm · |δ_HH'|``, or when yaw exceeds
    ``yaw_track_limit_deg``; ``None`` means never.
    """

    name: str
    kind: str
    frame_rate_hz: float
    position_noise_mm: tuple[float, float, float]
    rotation_noise_deg: tuple[float, float, float]
    dropout_fraction: float = 0.0
    scale_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_scale_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_coupling_mm_per_deg_cm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    track_limit_deg: float | None = None
    track_limit_shrink_deg_per_mm: float = 0.0
    yaw_track_limit_deg: float | None = None
    description: str = ""

    def __post_init__(self) -> None:
        if self.kind not in TRACKER_KINDS:
            raise ValueError(f"tracker kind must be one of {TRACKER_KINDS}, got {self.kind!r}")
        if not (0 < self.frame_rate_hz <= 1000):
            raise ValueError("frame_rate_hz must be in (0, 1000]")
        if not (0 <= self.dropout_fraction < 1):
            raise ValueError("dropout_fraction must be in [0, 1)")
        for name in ("position_noise_mm", "rotation_noise_deg"):
            v = _vec3(getattr(self, name), name)
            if np.any(v < 0):
                raise ValueError(f"{name} must not be negative")

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrackerPreset:
        kw = dict(data)
        for k in (
            "position_noise_mm",
            "rotation_noise_deg",
            "scale_error",
            "rotation_scale_error",
            "rotation_coupling_mm_per_deg_cm",
        ):
            if k in kw:
                kw[k] = tuple(float(x) for x in kw[k])
        return cls(**kw)


# Tuned so that analysing ``paper-2016`` with these presets lands near the seed's Table I
# (checked by tests/core/test_presets.py). Polaris: 8 fps, no tracking loss in the
# workspace. HD surface: 4 fps, tilt limit about 3° at the distal positions. The earlier
# generation: noisier, larger systematic errors, tracking lost sooner and at large yaw.
TRACKER_PRESETS: dict[str, TrackerPreset] = {
    p.name: p
    for p in (
        TrackerPreset(
            name="polaris-like",
            kind="ir",
            frame_rate_hz=8.0,
            position_noise_mm=(0.04, 0.05, 0.03),
            rotation_noise_deg=(0.025, 0.02, 0.025),
            dropout_fraction=0.002,
            scale_error=(0.008, 0.016, 0.001),
            rotation_scale_error=(0.006, 0.007, 0.015),
            rotation_coupling_mm_per_deg_cm=(0.01, 0.01, 0.0),
            description="IR marker tracker like NDI Polaris: 8 fps, sub-0.1 mm noise.",
        ),
        TrackerPreset(
            name="hd-surface-like",
            kind="surface",
            frame_rate_hz=4.0,
            position_noise_mm=(0.3, 0.38, 0.35),
            rotation_noise_deg=(0.035, 0.065, 0.055),
            dropout_fraction=0.01,
            scale_error=(0.015, 0.02, 0.02),
            rotation_scale_error=(0.006, 0.012, 0.006),
            rotation_coupling_mm_per_deg_cm=(0.03, 0.04, 0.04),
            track_limit_deg=6.5,
            track_limit_shrink_deg_per_mm=0.2,
            description="HD optical surface imaging: 4 fps, tilt limit shrinking off-isocentre.",
        ),
        TrackerPreset(
            name="legacy-surface-like",
            kind="surface",
            frame_rate_hz=4.0,
            position_noise_mm=(0.32, 0.22, 0.32),
            rotation_noise_deg=(0.21, 0.13, 0.04),
            dropout_fraction=0.03,
            scale_error=(0.03, 0.035, 0.01),
            rotation_scale_error=(0.012, 0.022, 0.028),
            rotation_coupling_mm_per_deg_cm=(0.06, 0.06, 0.03),
            track_limit_deg=5.5,
            track_limit_shrink_deg_per_mm=0.15,
            yaw_track_limit_deg=8.0,
            description="Earlier-generation surface imaging: noisier, smaller tracking volume.",
        ),
    )
}


def get_preset(preset: str | TrackerPreset) -> TrackerPreset:
    if isinstance(preset, TrackerPreset):
        return preset
    try:
        return TRACKER_PRESETS[preset]
    except KeyError:
        raise ValueError(
            f"unknown tracker preset {preset!r}; built in: {', '.join(TRACKER_PRESETS)}"
        ) from None


@dataclass(frozen=True)
class Extrinsics:
    """The hidden geometry: where the camera is, and where M sits on the platform."""

    R_AH: Rotation
    delta_AH_mm: NDArray[np.float64]  # noqa: N815
    delta_HN_mm: NDArray[np.float64]  # noqa: N815
    R_HM: Rotation

    @property
    def R_HA(self) -> Rotation:
        return self.R_AH.inv()

    @property
    def delta_AM_mm(self) -> NDArray[np.float64]:
        """Position of M at the phantom's home pose, in A: ``δ_AH + R_AH δ_HN``."""
        return self.delta_AH_mm + self.R_AH.apply(self.delta_HN_mm)

    @property
    def R_AM(self) -> Rotation:
        return self.R_AH * self.R_HM

    @property
    def delta_BM_mm(self) -> NDArray[np.float64]:
        return self.R_HA.apply(self.delta_AM_mm)

    def to_dict(self) -> dict[str, Any]:
        return {
            "R_AH": self.R_AH.as_matrix().tolist(),
            "R_HA": self.R_HA.as_matrix().tolist(),
            "delta_AH_mm": self.delta_AH_mm.tolist(),
            "delta_HN_mm": self.delta_HN_mm.tolist(),
            "R_HM": self.R_HM.as_matrix().tolist(),
            "delta_AM_mm": self.delta_AM_mm.tolist(),
            "R_AM": self.R_AM.as_matrix().tolist(),
            "delta_BM_mm": self.delta_BM_mm.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Extrinsics:
        return cls(
            R_AH=Rotation.from_matrix(np.asarray(data["R_AH"], dtype=float)),
            delta_AH_mm=np.asarray(data["delta_AH_mm"], dtype=float),
            delta_HN_mm=np.asarray(data["delta_HN_mm"], dtype=float),
            R_HM=Rotation.from_matrix(np.asarray(data["R_HM"], dtype=float)),
        )

    @classmethod
    def random(cls, kind: str, rng: np.random.Generator) -> Extrinsics:
        """A plausible random set-up for a tracker of ``kind``.

        IR: camera 1.5–3 m away in any direction, at any orientation; a marker array
        30–150 mm from H at any orientation. Surface: the reference frame is M itself
        (δ_AM = 0, R_AM = I), its axes within 3° of the phantom's; the virtual point
        20–100 mm from H.
        """

        def direction() -> NDArray[np.float64]:
            v = rng.normal(size=3)
            return v / np.linalg.norm(v)

        if kind == DeviceKind.IR:
            R_AH = Rotation.random(random_state=rng)
            delta_HN = direction() * rng.uniform(30.0, 150.0)
            delta_AM = direction() * rng.uniform(1500.0, 3000.0)
            R_HM = Rotation.random(random_state=rng)
            return cls(R_AH, delta_AM - R_AH.apply(delta_HN), delta_HN, R_HM)
        if kind == DeviceKind.SURFACE:
            R_AH = Rotation.from_rotvec(direction() * np.deg2rad(rng.uniform(0.0, 3.0)))
            delta_HN = direction() * rng.uniform(20.0, 100.0)
            return cls(R_AH, -R_AH.apply(delta_HN), delta_HN, R_AH.inv())
        raise ValueError(f"tracker kind must be one of {TRACKER_KINDS}, got {kind!r}")


class TrackerSimulator:
    """A simulated tracker looking at the phantom through hidden extrinsics."""

    def __init__(
        self,
        preset: str | TrackerPreset,
        seed: int | None = None,
        extrinsics: Extrinsics | None = None,
    ) -> None:
        self.preset = get_preset(preset)
        self._rng = np.random.default_rng(seed)
        self.extrinsics = (
            extrinsics
            if extrinsics is not None
            else Extrinsics.random(
                self.preset.kind, np.random.default_rng(self._rng.integers(2**63))
            )
        )

    @property
    def frame_rate_hz(self) -> float:
        return self.preset.frame_rate_hz

    def tracking_mask(self, pose6_HH: ArrayLike) -> NDArray[np.bool_]:
        """True where the tracker can see the phantom at these poses (no noise involved)."""
        p = np.asarray(pose6_HH, dtype=float).reshape(-1, 6)
        ok = np.ones(len(p), dtype=bool)
        pr = self.preset
        if pr.track_limit_deg is not None:
            dist_mm = np.linalg.norm(p[:, :3], axis=1)
            limit = pr.track_limit_deg - pr.track_limit_shrink_deg_per_mm * dist_mm
            tilt = np.hypot(p[:, 3], p[:, 4])
            ok &= tilt <= limit
        if pr.yaw_track_limit_deg is not None:
            ok &= np.abs(p[:, 5]) <= pr.yaw_track_limit_deg
        return ok

    def observe(self, t_s: ArrayLike, pose6_HH: ArrayLike) -> FrameSet:
        """What the tracker reports at times ``t_s`` when H' is at ``pose6_HH[i]``.

        ``pose6_HH`` is the achieved pose of the phantom, ``[lr, si, ap, pitch, roll, yaw]``
        of H' in H. The frames carry noise, dropouts and failure to track; invalid frames
        hold NaN.
        """
        t = np.asarray(t_s, dtype=float).reshape(-1)
        p = np.asarray(pose6_HH, dtype=float).reshape(-1, 6)
        if len(t) != len(p):
            raise ValueError(f"{len(t)} times but {len(p)} poses")
        n = len(t)
        pr, ex, rng = self.preset, self.extrinsics, self._rng

        # Phantom poses repeat for a whole dwell: do the rotation maths once per run of
        # identical poses, then per frame only the noise.
        change = np.ones(n, dtype=bool)
        change[1:] = np.any(p[1:] != p[:-1], axis=1)
        run = np.cumsum(change) - 1
        pu = p[change]

        # Systematic errors, applied to the phantom motion as the tracker perceives it.
        R_HH = Rotation.from_euler("xyz", pu[:, 3:], degrees=True)
        rotvec_HH = R_HH.as_rotvec()
        angle_deg = np.rad2deg(np.linalg.norm(rotvec_HH, axis=1))
        # The orientation estimate has its own scale error; the position of M does not
        # inherit it (a marker array's centroid and its orientation are separate fits).
        R_seen = Rotation.from_rotvec(rotvec_HH * (1.0 + np.asarray(pr.rotation_scale_error)))
        # Displacement of M from its home position, in H axes (exact, then distorted).
        # The scale error acts on the platform's translation from the isocentre, the
        # coupling grows with both the rotation and the distance from the isocentre; so
        # both leave the calibration's rotation poses (at the isocentre) alone, and the
        # errors grow towards the edge of the workspace as in the seed's Table I.
        dist_cm = np.linalg.norm(pu[:, :3], axis=1) / 10.0
        disp_H = pu[:, :3] * (1.0 + np.asarray(pr.scale_error))
        disp_H += R_HH.apply(ex.delta_HN_mm) - ex.delta_HN_mm
        disp_H += (angle_deg * dist_cm)[:, None] * np.asarray(pr.rotation_coupling_mm_per_deg_cm)
        R_run = ex.R_AH * R_seen * ex.R_HM

        # Per-axis white noise along H's axes, expressed in A.
        disp_H = disp_H[run] + rng.normal(size=(n, 3)) * np.asarray(pr.position_noise_mm)
        position_mm = ex.delta_AM_mm + ex.R_AH.apply(disp_H)
        noise_H = np.deg2rad(rng.normal(size=(n, 3)) * np.asarray(pr.rotation_noise_deg))
        R_AM = Rotation.from_rotvec(ex.R_AH.apply(noise_H)) * R_run[run]
        quat = R_AM.as_quat(canonical=True, scalar_first=True)

        valid = self.tracking_mask(p)
        if pr.dropout_fraction > 0:
            valid &= rng.random(n) >= pr.dropout_fraction
        position_mm[~valid] = np.nan
        quat[~valid] = np.nan
        return FrameSet(
            t_s=t.copy(),
            position_mm=position_mm,
            quat_wxyz=quat,
            valid=valid,
        )


@dataclass(frozen=True)
class SimulatedSession:
    poses: PoseTable
    frames: FrameSet
    truth: dict[str, Any] = field(default_factory=dict)


#: Phantom positioning error (1 σ per axis) of the simulated session: a few hundredths of a
#: millimetre and a hundredth of a degree, well inside Belcher 2014's RMSE figures.
PHANTOM_ERROR_MM = 0.015
PHANTOM_ERROR_DEG = 0.005


def simulate_session(
    protocol: Protocol,
    preset: str | TrackerPreset,
    seed: int | None = None,
    extrinsics: Extrinsics | None = None,
    phantom_error: bool = True,
    start_s: float = 0.0,
    move_s: float = 2.0,
    *,
    move: str = "linear",
    clock_offset_s: float = 0.0,
    while_moving: str = "track",
    pose_bias: dict[str, ArrayLike] | None = None,
) -> SimulatedSession:
    """A whole session: the phantom visits every pose and the tracker records throughout.

    Timeline per pose: ``move_s`` moving from the previous pose, the protocol's settle
    margin, then the dwell window. Frames are emitted at the tracker's rate over the whole
    session, including while the phantom moves; only the dwell windows are analysed.

    ``move`` is ``"linear"`` (constant speed in the six pose components, taking ``move_s``)
    or ``"realistic"``: a minimum-jerk profile whose duration grows with the size of the
    step (a quarter of ``move_s`` for a tiny step, all of it for the largest), as a
    velocity-limited platform moves. ``clock_offset_s`` makes the tracker's clock run that
    much late (frames stamped ``t + clock_offset_s``) while the pose table stays on the
    phantom's clock. ``while_moving`` is what the tracker reports while the phantom moves:
    ``"track"`` the true motion, ``"garbage"`` random positions and orientations flagged
    valid (a surface system losing its reference), ``"invalid"`` nothing. ``pose_bias``
    maps a pose id to a six-vector ``[lr, si, ap, pitch, roll, yaw]`` the tracker adds to
    that pose while the phantom holds it: a planted error of known size.
    """
    if move not in MOVES:
        raise ValueError(f"move must be one of {MOVES}, got {move!r}")
    if while_moving not in WHILE_MOVING:
        raise ValueError(f"while_moving must be one of {WHILE_MOVING}, got {while_moving!r}")
    pr = get_preset(preset)
    rng = np.random.default_rng(seed)
    sim = TrackerSimulator(pr, seed=int(rng.integers(2**63)), extrinsics=extrinsics)
    intended = protocol.intended
    n = len(intended)
    if phantom_error:
        sd = np.array([PHANTOM_ERROR_MM] * 3 + [PHANTOM_ERROR_DEG] * 3)
        achieved = intended + rng.normal(size=(n, 6)) * sd
    else:
        achieved = intended.copy()

    dwell = np.array([protocol.dwell_of(q) for q in protocol.poses], dtype=float)
    step = move_s + protocol.settle_margin_s + dwell
    t_move0 = start_s + np.concatenate([[0.0], np.cumsum(step)[:-1]])
    t_arrive = t_move0 + move_s
    t_start = t_arrive + protocol.settle_margin_s
    t_end = t_start + dwell

    # What the tracker should see while the phantom holds pose k: the achieved pose plus
    # any planted bias. The phantom moves from the previous held pose to the next.
    seen = achieved.copy()
    ids = [q.pose_id for q in protocol.poses]
    for pid, b in (pose_bias or {}).items():
        j = ids.index(pid)
        seen[j] = seen[j] + np.broadcast_to(np.asarray(b, dtype=float), (6,))
    previous = np.vstack([np.zeros((1, 6)), seen[:-1]])
    if move == "realistic":
        size = np.linalg.norm(seen[:, :3] - previous[:, :3], axis=1) + np.linalg.norm(
            seen[:, 3:] - previous[:, 3:], axis=1
        )
        dur = move_s * np.clip(size / max(float(size.max()), 1e-12), 0.25, 1.0)
    else:
        dur = np.full(n, float(move_s))
    period_s = 1.0 / pr.frame_rate_hz
    n_frames = int(np.floor((t_end[-1] - start_s) / period_s)) + 1
    t = start_s + np.arange(n_frames) * period_s
    # The segment each frame falls in and how far through its move the phantom is.
    k = np.clip(np.searchsorted(t_move0, t, side="right") - 1, 0, n - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        tau = np.where(dur[k] > 0, (t - t_move0[k]) / dur[k], 1.0)
    tau = np.clip(tau, 0.0, 1.0)
    s_tau = tau if move == "linear" else tau**3 * (10 - 15 * tau + 6 * tau**2)
    traj = previous[k] + s_tau[:, None] * (seen[k] - previous[k])
    frames = sim.observe(t, traj)
    moving = (tau > 0) & (tau < 1)
    if while_moving != "track" and moving.any():
        pos, quat, valid = frames.position_mm.copy(), frames.quat_wxyz.copy(), frames.valid.copy()
        if while_moving == "invalid":
            pos[moving], quat[moving], valid[moving] = np.nan, np.nan, False
        else:
            g = np.random.default_rng(rng.integers(2**63))
            m = int(moving.sum())
            pos[moving] = np.nanmean(pos, axis=0) + g.normal(scale=100.0, size=(m, 3))
            quat[moving] = Rotation.random(m, random_state=g).as_quat(
                canonical=True, scalar_first=True
            )
            valid[moving] = True
        frames = replace(frames, position_mm=pos, quat_wxyz=quat, valid=valid)
    frames = replace(
        frames,
        t_s=frames.t_s + float(clock_offset_s),
        device_frame=np.arange(n_frames, dtype=float),
    )

    poses = PoseTable(
        pose_id=tuple(q.pose_id for q in protocol.poses),
        phase=tuple(q.phase for q in protocol.poses),
        intended=intended,
        t_start_s=t_start,
        t_end_s=t_end,
        achieved=achieved,
        extra={"protocol": {"name": protocol.name, "version": protocol.version}},
    )
    truth = {
        "extrinsics": sim.extrinsics.to_dict(),
        "preset": pr.to_dict(),
        "seed": seed,
        "protocol": {"name": protocol.name, "version": protocol.version},
        "clock_offset_s": float(clock_offset_s),
        "move": move,
        "while_moving": while_moving,
        "pose_bias": {
            k: list(map(float, np.broadcast_to(v, (6,)))) for k, v in (pose_bias or {}).items()
        },
        "phantom_error": {
            "enabled": bool(phantom_error),
            "sd_mm": PHANTOM_ERROR_MM if phantom_error else 0.0,
            "sd_deg": PHANTOM_ERROR_DEG if phantom_error else 0.0,
        },
    }
    return SimulatedSession(poses=poses, frames=frames, truth=truth)


def drop_frames(frames: FrameSet, drop: NDArray[np.bool_]) -> FrameSet:
    """The frame set without the rows where ``drop`` is true: rows missing from a file (a
    logger that skipped them), not frames the tracker marked invalid."""
    keep = ~np.asarray(drop, dtype=bool)

    def opt(a: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
        return None if a is None else a[keep]

    return FrameSet(
        t_s=frames.t_s[keep],
        position_mm=frames.position_mm[keep],
        quat_wxyz=frames.quat_wxyz[keep],
        valid=frames.valid[keep],
        host_time_s=opt(frames.host_time_s),
        device_frame=opt(frames.device_frame),
        frame_status=opt(frames.frame_status),
    )
