"""Kinematics of a Stewart–Gough motion phantom (seed, Sec. 2.A): pure maths, no I/O.

Frames. H is the phantom control frame: its origin is the control point at home, which may
sit ``control_point_height_mm`` above the platform's top (a virtual isocentre), with X = LR,
Y = SI, Z = AP as in :mod:`app.core.transforms`. The struts are vertical-ish along Z: the
base plane is ``home_height_mm + control_point_height_mm`` below H, the platform plane
``control_point_height_mm`` below it. A pose ``[lr, si, ap, pitch, roll, yaw]`` is the
pose of H' in H, so with ``p_i`` the platform joints and ``b_i`` the base joints (both in H
at home) the strut vectors are ``l_i = T + R p_i − b_i``.

Joints come in three pairs on each ring. Pair k of the base sits at ``120° k`` with its two
joints ``± base_pair_angle_deg / 2`` either side; the platform pairs are rotated by 60° so
that each strut crosses to the neighbouring pair: the classic 6-6 hexapod layout.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from app.core.jsonsafe import check_fields
from app.core.transforms import AXES, rotation_from_angles_deg, rt_to_pose6


class KinematicsError(ValueError):
    """Forward kinematics failed: a singular pose, or strut lengths no platform can have."""


class PhantomLimitError(ValueError):
    """A pose the phantom cannot reach; nothing was sent to the hardware."""

    def __init__(
        self, message: str, *, pose_index: int = -1, pose_id: str = "", strut: int = -1
    ) -> None:
        super().__init__(message)
        self.pose_index = pose_index
        self.pose_id = pose_id
        self.strut = strut


@dataclass(frozen=True)
class PhantomGeometry:
    """Configuration of one hexapod. All lengths in mm, angles in degrees.

    The default resembles a small radiotherapy hexapod: a 130 mm base ring, a 90 mm
    platform ring, struts of 197 mm at home with a 150–256 mm stroke, and a virtual
    isocentre 120 mm above the platform. Its workspace holds every combination of ±20 mm
    on each axis with ±8° about each axis.
    """

    base_radius_mm: float = 130.0
    platform_radius_mm: float = 90.0
    base_pair_angle_deg: float = 20.0
    platform_pair_angle_deg: float = 24.0
    home_height_mm: float = 180.0
    stroke_min_mm: float = 150.0
    stroke_max_mm: float = 256.0
    control_point_height_mm: float = 120.0
    name: str = "trackqa-hexapod-6"

    def __post_init__(self) -> None:
        for f in (
            "base_radius_mm",
            "platform_radius_mm",
            "home_height_mm",
            "stroke_min_mm",
            "stroke_max_mm",
        ):
            v = getattr(self, f)
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"geometry {f} must be a finite number, got {v!r}")
            if v <= 0:
                raise ValueError(f"geometry {f} must be positive, got {v!r}")
        for f in ("base_pair_angle_deg", "platform_pair_angle_deg"):
            v = getattr(self, f)
            if not isinstance(v, int | float) or not (0 <= v < 120):
                raise ValueError(f"geometry {f} must be in [0, 120) degrees, got {v!r}")
        h = self.control_point_height_mm
        if not isinstance(h, int | float) or not math.isfinite(h):
            raise ValueError(f"geometry control_point_height_mm must be finite, got {h!r}")
        if self.stroke_min_mm >= self.stroke_max_mm:
            raise ValueError(
                f"geometry stroke_min_mm {self.stroke_min_mm} must be below "
                f"stroke_max_mm {self.stroke_max_mm}"
            )
        home = self.home_lengths_mm()
        if not (self.stroke_min_mm <= home.min() and home.max() <= self.stroke_max_mm):
            raise ValueError(
                f"geometry home strut length {home[0]:.3f} mm is outside the stroke "
                f"[{self.stroke_min_mm}, {self.stroke_max_mm}] mm"
            )

    # -- joints ------------------------------------------------------------------------
    def base_joints_mm(self) -> NDArray[np.float64]:
        """Base joints ``b_i`` in H at home, (6, 3)."""
        return _ring(
            self.base_radius_mm,
            self.base_pair_angle_deg,
            0.0,
            -(self.home_height_mm + self.control_point_height_mm),
        )

    def platform_joints_mm(self) -> NDArray[np.float64]:
        """Platform joints ``p_i`` in H' (equal to H at home), (6, 3)."""
        ring = _ring(
            self.platform_radius_mm,
            self.platform_pair_angle_deg,
            60.0,
            -self.control_point_height_mm,
        )
        # strut i joins base joint i to the platform joint of the neighbouring pair
        return np.roll(ring, 1, axis=0)

    def home_lengths_mm(self) -> NDArray[np.float64]:
        return np.linalg.norm(self.platform_joints_mm() - self.base_joints_mm(), axis=1)

    # -- serialisation -----------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PhantomGeometry:
        check_fields(data, cls.__dataclass_fields__, "phantom geometry")
        kwargs: dict[str, Any] = {}
        for k, v in data.items():
            if k == "name":
                if not isinstance(v, str):
                    raise ValueError("phantom geometry: name must be a string")
                kwargs[k] = v
            elif isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"phantom geometry: {k} must be a number, got {v!r}")
            else:
                kwargs[k] = float(v)
        return cls(**kwargs)


def _ring(radius: float, pair_deg: float, offset_deg: float, z: float) -> NDArray[np.float64]:
    centres = offset_deg + 120.0 * np.arange(3)
    ang = np.radians(np.stack([centres - pair_deg / 2, centres + pair_deg / 2], axis=1).ravel())
    return np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(6, z)], axis=1)


def _as_poses(poses6: ArrayLike) -> tuple[NDArray[np.float64], bool]:
    p = np.asarray(poses6, dtype=float)
    single = p.ndim == 1
    p = p.reshape(-1, 6) if p.size else p.reshape(0, 6)
    if p.shape[1:] != (6,):
        raise ValueError(f"poses must have shape (6,) or (n, 6), got {np.shape(poses6)}")
    return p, single


def strut_vectors_mm(geometry: PhantomGeometry, poses6: ArrayLike) -> NDArray[np.float64]:
    """``l_i = T + R p_i − b_i`` for every pose and strut, (n, 6, 3)."""
    p, _ = _as_poses(poses6)
    R = rotation_from_angles_deg(p[:, 3:]).as_matrix()  # (n, 3, 3)
    rp = np.einsum("nij,kj->nki", R, geometry.platform_joints_mm())
    return p[:, None, :3] + rp - geometry.base_joints_mm()[None]


def inverse_kinematics(geometry: PhantomGeometry, poses6: ArrayLike) -> NDArray[np.float64]:
    """Strut lengths (n, 6) in mm of poses (n, 6); a single (6,) pose gives (6,)."""
    p, single = _as_poses(poses6)
    lengths = np.linalg.norm(strut_vectors_mm(geometry, p), axis=2)
    return lengths[0] if single else lengths


def forward_kinematics(
    geometry: PhantomGeometry,
    lengths_mm: ArrayLike,
    initial: ArrayLike | None = None,
    *,
    tol_mm: float = 1e-12,
    max_iter: int = 50,
    max_condition: float = 1e8,
) -> NDArray[np.float64]:
    """The pose(s) whose strut lengths are ``lengths_mm``, by Newton iteration.

    Works on the rotation itself rather than the Euler angles: each step solves
    ``J [dT, dω] = −f`` with the leg Jacobian rows ``[u_i, (R p_i) × u_i]`` and applies
    ``R ← exp(dω) R``, so it converges quadratically wherever the Jacobian is well
    conditioned. ``initial`` defaults to home. Raises :class:`KinematicsError` near a
    singularity (Jacobian condition number above ``max_condition``) or without convergence.
    """
    L = np.asarray(lengths_mm, dtype=float)
    single = L.ndim == 1
    L = L.reshape(-1, 6)
    if not np.all(np.isfinite(L)):
        raise KinematicsError("strut lengths must be finite")
    if np.any(L <= 0):
        raise KinematicsError("strut lengths must be positive")
    n = len(L)
    if initial is None:
        x0 = np.zeros((n, 6))
    else:
        x0 = np.broadcast_to(np.asarray(initial, dtype=float).reshape(-1, 6), (n, 6)).copy()
    T = x0[:, :3].copy()
    R = rotation_from_angles_deg(x0[:, 3:]).as_matrix()
    pj, bj = geometry.platform_joints_mm(), geometry.base_joints_mm()
    converged = np.zeros(n, dtype=bool)
    for _ in range(max_iter):
        rp = np.einsum("nij,kj->nki", R, pj)  # (n, 6, 3)
        vec = T[:, None, :] + rp - bj[None]
        cur = np.linalg.norm(vec, axis=2)
        f = cur - L
        converged = np.max(np.abs(f), axis=1) < tol_mm
        if converged.all():
            break
        u = vec / cur[..., None]
        J = np.concatenate([u, np.cross(rp, u)], axis=2)  # (n, 6, 6)
        cond = np.linalg.cond(J[~converged])
        if not np.all(np.isfinite(cond)) or np.any(cond > max_condition):
            raise KinematicsError(
                f"forward kinematics near a singular pose (Jacobian condition {np.max(cond):.3g})"
            )
        step = np.zeros((n, 6))
        step[~converged] = np.linalg.solve(J[~converged], -f[~converged][..., None])[..., 0]
        T = T + step[:, :3]
        R = Rotation.from_rotvec(step[:, 3:]).as_matrix() @ R
        if np.any(np.abs(step[:, :3]) > 1e4):
            raise KinematicsError("forward kinematics diverged: no platform has these lengths")
    if not converged.all():
        worst = float(np.max(np.abs(f)))
        raise KinematicsError(
            f"forward kinematics did not converge (residual {worst:.3g} mm): "
            "no platform pose has these strut lengths"
        )
    pose = rt_to_pose6(T, Rotation.from_matrix(R))
    return pose[0] if single else pose


def check_reachable(
    geometry: PhantomGeometry,
    poses6: ArrayLike,
    pose_ids: tuple[str, ...] | list[str] | None = None,
) -> None:
    """Raise :class:`PhantomLimitError` for the first pose outside the strut stroke.

    The message names the pose (1-based number and id), the strut and by how much it
    exceeds the stroke; the error's ``pose_index`` is 0-based. Non-finite poses are refused.
    """
    p, _ = _as_poses(poses6)
    ids = list(pose_ids) if pose_ids is not None else [""] * len(p)
    if len(ids) != len(p):
        raise ValueError(f"{len(ids)} pose ids for {len(p)} poses")
    bad_rows = np.flatnonzero(~np.all(np.isfinite(p), axis=1))
    if bad_rows.size:
        i = int(bad_rows[0])
        raise PhantomLimitError(
            f"pose {i + 1}{f' ({ids[i]})' if ids[i] else ''}: values must be finite",
            pose_index=i,
            pose_id=ids[i],
        )
    if not len(p):
        return
    L = inverse_kinematics(geometry, p)
    over = L - geometry.stroke_max_mm
    under = geometry.stroke_min_mm - L
    excess = np.maximum(over, under)
    bad = np.argwhere(excess > 0)
    if bad.size:
        i, s = (int(v) for v in bad[0])
        which = "longer than the maximum" if over[i, s] > 0 else "shorter than the minimum"
        vals = ", ".join(f"{k}={v:g}" for k, v in zip(AXES, p[i], strict=True))
        raise PhantomLimitError(
            f"pose {i + 1} ({f'{ids[i]}: ' if ids[i] else ''}{vals}) is out of reach: "
            f"strut {s + 1} would be "
            f"{L[i, s]:.3f} mm, {excess[i, s]:.3f} mm {which} stroke "
            f"[{geometry.stroke_min_mm:g}, {geometry.stroke_max_mm:g}] mm",
            pose_index=i,
            pose_id=ids[i],
            strut=s + 1,
        )
