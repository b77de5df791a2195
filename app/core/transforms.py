"""Rigid transforms and the phantom's axis conventions (method notes, section 1).

Axes: LR = X, SI = Y, AP = Z (mm); pitch about LR, roll about SI, yaw about AP (degrees).
An intended rotation is ``Rotation.from_euler(EULER_SEQ, [pitch, roll, yaw], degrees=True)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from app.core.vocab import AXES, ROTATION_AXES, TRANSLATION_AXES

#: scipy's lower-case sequence: extrinsic rotations about the fixed X, Y, Z axes of H.
EULER_SEQ = "xyz"
EULER_CONVENTION = (
    "scipy Rotation.from_euler('xyz', [pitch_deg, roll_deg, yaw_deg], degrees=True): "
    "extrinsic rotations about phantom LR (X), SI (Y), AP (Z), applied about H's origin"
)

__all__ = ["AXES", "ROTATION_AXES", "TRANSLATION_AXES"]  # re-exported: spelt in app.core.vocab


def rotation_from_angles_deg(angles_deg: ArrayLike) -> Rotation:
    """Rotation(s) from ``[pitch, roll, yaw]`` in degrees; accepts shape (3,) or (n, 3)."""
    return Rotation.from_euler(EULER_SEQ, np.asarray(angles_deg, dtype=float), degrees=True)


def angles_deg_from_rotation(rotation: Rotation) -> NDArray[np.float64]:
    """``[pitch, roll, yaw]`` in degrees of a rotation (or stack of rotations)."""
    return rotation.as_euler(EULER_SEQ, degrees=True)


def pose6_to_rt(pose6: ArrayLike) -> tuple[NDArray[np.float64], Rotation]:
    """Split ``[lr, si, ap, pitch, roll, yaw]``, shape (6,) or (n, 6), into t and R."""
    p = np.asarray(pose6, dtype=float)
    return p[..., :3].copy(), rotation_from_angles_deg(p[..., 3:])


def rt_to_pose6(translation_mm: ArrayLike, rotation: Rotation) -> NDArray[np.float64]:
    """Join a translation and rotation into ``[lr, si, ap, pitch, roll, yaw]``."""
    t = np.asarray(translation_mm, dtype=float)
    return np.concatenate([t, angles_deg_from_rotation(rotation)], axis=-1)


def pose6_dict(values: ArrayLike) -> dict[str, float]:
    """The six named values of one pose vector, for JSON documents."""
    v = np.asarray(values, dtype=float).reshape(6)
    return {k: float(x) for k, x in zip(AXES, v, strict=True)}


#: Largest |R Rᵀ − I| entry accepted as a rotation: recorders print 6 significant digits.
ORTHONORMAL_TOL = 1e-2


def check_rotation_matrices(
    mats: ArrayLike, tol: float = ORTHONORMAL_TOL
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Which of the (n, 3, 3) matrices are proper rotations, and which are reflections.

    Returns ``(ok, reflection)``: ``ok`` is finite, orthonormal within ``tol`` and det > 0;
    ``reflection`` is orthonormal with det < 0 (a handedness change no rotation can fix).
    """
    m = np.asarray(mats, dtype=float).reshape(-1, 3, 3)
    finite = np.isfinite(m).all(axis=(1, 2))
    safe = np.where(finite[:, None, None], m, 0.0)
    dev = np.abs(safe @ np.swapaxes(safe, 1, 2) - np.eye(3)).max(axis=(1, 2))
    ortho = finite & (dev <= tol)
    det = np.linalg.det(safe)
    return ortho & (det > 0), ortho & (det < 0)
