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
    The Gram matrix and the determinant are written out per entry: on a million matrices
    that is several times faster than a stacked ``@`` and ``np.linalg.det``.
    """
    m = np.asarray(mats, dtype=float).reshape(-1, 3, 3)
    ok = np.empty(len(m), dtype=bool)
    reflection = np.empty(len(m), dtype=bool)
    for s in range(0, len(m), QUAT_CHUNK):  # a block at a time: its temporaries in cache
        part = slice(s, s + QUAT_CHUNK)
        ok[part], reflection[part] = _check_block(m[part], tol)
    return ok, reflection


def _check_block(m: NDArray[np.float64], tol: float) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    a = [[m[:, i, j] for j in range(3)] for i in range(3)]
    finite = np.isfinite(a[0][0])
    for i in range(3):
        for j in range(3):
            if i or j:
                finite &= np.isfinite(a[i][j])
    if not finite.all():
        a = [[np.where(finite, x, 0.0) for x in row] for row in a]
    dev = np.zeros(len(m))
    for i in range(3):
        for j in range(i, 3):
            g = a[i][0] * a[j][0] + a[i][1] * a[j][1] + a[i][2] * a[j][2]
            np.maximum(dev, np.abs(g - 1.0) if i == j else np.abs(g), out=dev)
    ortho = finite & (dev <= tol)
    # row 0 · (row 1 × row 2), by cofactors
    det = (
        a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
        - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
    )
    return ortho & (det > 0), ortho & (det < 0)


#: Matrices converted at a time: the dozens of temporaries stay in the CPU's cache and the
#: memory used is bounded whatever the recording's length.
QUAT_CHUNK = 1 << 15


def quat_wxyz_from_matrices(mats: ArrayLike, max_iterations: int = 6) -> NDArray[np.float64]:
    """Scalar-first unit quaternions of (n, 3, 3) near-rotation matrices (det > 0).

    The same rotation as ``Rotation.from_matrix`` (tested against it): scipy first
    replaces a matrix that is not orthonormal to 1e-12 by its polar factor ``U Vᵀ`` (an
    SVD per matrix), then converts. Here Shepperd's conversion of the matrix itself starts
    a power iteration on Davenport's K matrix, whose top eigenvector is the quaternion of
    that same nearest rotation (eigenvalues 3, -1, -1, -1 for an exact rotation, so each
    step, shifted by +1, shrinks the error by about the matrix's deviation; it stops once a
    step changes nothing). Only numpy elementwise sums: a fraction of the SVD's time.
    """
    m = np.asarray(mats, dtype=float).reshape(-1, 3, 3)
    out = np.empty((len(m), 4))
    for s in range(0, len(m), QUAT_CHUNK):
        out[s : s + QUAT_CHUNK] = _quat_chunk(m[s : s + QUAT_CHUNK], max_iterations)
    return out


def _quat_chunk(mats: NDArray[np.float64], max_iterations: int) -> NDArray[np.float64]:
    m = mats.reshape(-1, 9)
    # contiguous entries: every sum below then streams through memory once
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = np.ascontiguousarray(m.T)
    trace = m00 + m11 + m22
    # Davenport's K (for q = w, x, y, z) plus the identity: diagonal d, off-diagonal o.
    d = (trace + 1, m00 - m11 - m22 + 1, m11 - m00 - m22 + 1, m22 - m00 - m11 + 1)
    o01, o02, o03 = m21 - m12, m02 - m20, m10 - m01
    o12, o13, o23 = m01 + m10, m02 + m20, m12 + m21
    # Shepperd's start: the column of K + I with the largest diagonal entry.
    choice = np.argmax(np.stack(d, axis=1), axis=1)
    cols = (
        (d[0], o01, o02, o03),
        (o01, d[1], o12, o13),
        (o02, o12, d[2], o23),
        (o03, o13, o23, d[3]),
    )
    w, x, y, z = (np.choose(choice, [c[i] for c in cols]) for i in range(4))
    norm = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    for _ in range(max_iterations):
        w1, x1, y1, z1 = (
            d[0] * w + o01 * x + o02 * y + o03 * z,
            o01 * w + d[1] * x + o12 * y + o13 * z,
            o02 * w + o12 * x + d[2] * y + o23 * z,
            o03 * w + o13 * x + o23 * y + d[3] * z,
        )
        norm = np.sqrt(w1 * w1 + x1 * x1 + y1 * y1 + z1 * z1)
        w1, x1, y1, z1 = w1 / norm, x1 / norm, y1 / norm, z1 / norm
        step = max(
            float(np.abs(a - b).max(initial=0.0))
            for a, b in zip((w, x, y, z), (w1, x1, y1, z1), strict=True)
        )
        w, x, y, z = w1, x1, y1, z1
        if step <= 1e-15:  # converged to rounding (one or two steps for recorded data)
            break
    q = np.stack([w, x, y, z], axis=1)
    # scipy's sign: its largest component of x, y, z, w (first on ties) is positive.
    big = np.argmax(np.abs(q[:, [1, 2, 3, 0]]), axis=1)
    flip = np.take_along_axis(q[:, [1, 2, 3, 0]], big[:, None], axis=1)[:, 0] < 0
    q[flip] *= -1.0
    return q
