"""Plain-numpy unit-quaternion products for the per-frame hot paths.

scipy's ``Rotation`` stays the reference everywhere; these few functions do the same
sums on ``(n, 4)`` scalar-first arrays without building million-element ``Rotation``
stacks (a product there costs several times a numpy quaternion product). Each is tested
against ``Rotation`` over random rotations (tests/core/test_quaternion.py) to ~1e-12.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Quat = NDArray[np.float64]  # (..., 4) as w, x, y, z


def normalised(q: Quat) -> Quat:
    """``q`` scaled to unit length, as ``Rotation.from_quat`` does."""
    q = np.asarray(q, dtype=float)
    return q / np.sqrt(np.einsum("...i,...i->...", q, q))[..., None]


def multiply(p: Quat, q: Quat) -> Quat:
    """The Hamilton product ``p ⊗ q`` (the rotation ``q`` first, then ``p``), broadcast."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    pw, px, py, pz = (p[..., i] for i in range(4))
    qw, qx, qy, qz = (q[..., i] for i in range(4))
    out = np.empty(np.broadcast_shapes(p.shape, q.shape))
    out[..., 0] = pw * qw - px * qx - py * qy - pz * qz
    out[..., 1] = pw * qx + px * qw + py * qz - pz * qy
    out[..., 2] = pw * qy - px * qz + py * qw + pz * qx
    out[..., 3] = pw * qz + px * qy - py * qx + pz * qw
    return out


def left_matrix(p: Quat) -> NDArray[np.float64]:
    """The 4×4 matrix ``L`` of one quaternion with ``p ⊗ q = L @ q``."""
    w, x, y, z = np.asarray(p, dtype=float)
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def right_matrix(r: Quat) -> NDArray[np.float64]:
    """The 4×4 matrix ``R`` of one quaternion with ``q ⊗ r = R @ q``."""
    w, x, y, z = np.asarray(r, dtype=float)
    return np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])


def sandwich(p: Quat, q: Quat, r: Quat, owner: NDArray[np.int64]) -> Quat:
    """``p ⊗ q[i] ⊗ r[owner[i]]`` for one ``p`` (4,), frames ``q`` (n, 4) and a few ``r``
    (m, 4): one 4×4 matrix per ``r``, applied to its frames as a matrix product (runs of
    equal ``owner`` are slices; the evaluation's frames come sorted by pose)."""
    q = np.asarray(q, dtype=float)
    owner = np.asarray(owner)
    out = np.empty(q.shape)
    if len(q) == 0:
        return out
    lm = left_matrix(p)
    mats = [(lm @ right_matrix(rk)).T for rk in np.asarray(r, dtype=float)]
    if np.all(owner[1:] >= owner[:-1]):
        ks, starts = np.unique(owner, return_index=True)
        ends = np.append(starts[1:], len(owner))
        for k, a, b in zip(ks.tolist(), starts.tolist(), ends.tolist(), strict=True):
            np.matmul(q[a:b], mats[k], out=out[a:b])
    else:
        for k in np.unique(owner).tolist():
            at = owner == k
            out[at] = q[at] @ mats[k]
    return out


def conjugate(q: Quat) -> Quat:
    """The inverse of a unit quaternion."""
    return np.asarray(q, dtype=float) * np.array([1.0, -1.0, -1.0, -1.0])


def rotate(q: Quat, v: NDArray[np.float64]) -> NDArray[np.float64]:
    """``v`` (…, 3) rotated by the unit quaternions ``q`` (…, 4), broadcast."""
    q = np.asarray(q, dtype=float)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def rotate_rows(
    q_rows: tuple[NDArray[np.float64], ...] | NDArray[np.float64], v: NDArray[np.float64]
) -> NDArray[np.float64]:
    """One vector ``v`` (3,) rotated by each of ``n`` unit quaternions given as component
    rows ``(w, x, y, z)``, each (n,) contiguous: a (3, n) array. The sums of
    :func:`rotate` (``v + w t + u × t`` with ``t = 2 u × v``), term for term."""
    w, x, y, z = q_rows
    v0, v1, v2 = (float(c) for c in np.asarray(v, dtype=float))
    t0 = 2.0 * (y * v2 - z * v1)
    t1 = 2.0 * (z * v0 - x * v2)
    t2 = 2.0 * (x * v1 - y * v0)
    out = np.empty((3, len(w)))
    np.add(v0 + w * t0, y * t2 - z * t1, out=out[0])
    np.add(v1 + w * t1, z * t0 - x * t2, out=out[1])
    np.add(v2 + w * t2, x * t1 - y * t0, out=out[2])
    return out


def euler_xyz_deg_rows(q_rows: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`as_euler_xyz_deg` of quaternions given as (4, n) component rows: a (3, n)
    array, the same sums on contiguous rows (the per-frame path's layout)."""
    w, x, y, z = q_rows
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    s = ww + xx + yy + zz
    r21 = 2.0 * (y * z + w * x)
    r22 = s - 2.0 * (xx + yy)
    out = np.empty((3, len(w)))
    np.arctan2(r21, r22, out=out[0])
    r20 = 2.0 * (x * z - w * y)
    np.negative(r20, out=r20)
    np.arctan2(r20, np.hypot(r21, r22, out=r21), out=out[1])
    r10 = 2.0 * (x * y + w * z)
    r00 = np.subtract(s, 2.0 * (yy + zz), out=s)
    np.arctan2(r10, r00, out=out[2])
    return np.degrees(out, out=out)


def multiply_rows(p_rows: NDArray[np.float64], q_rows: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`multiply` on (4, n) component rows (either may be (4, 1)): a (4, n) array."""
    pw, px, py, pz = p_rows
    qw, qx, qy, qz = q_rows
    out = np.empty(np.broadcast_shapes(np.shape(p_rows), np.shape(q_rows)))
    out[0] = pw * qw - px * qx - py * qy - pz * qz
    out[1] = pw * qx + px * qw + py * qz - pz * qy
    out[2] = pw * qy - px * qz + py * qw + pz * qx
    out[3] = pw * qz + px * qy - py * qx + pz * qw
    return out


def rotvec_rows(q_rows: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`as_rotvec` of (4, n) component rows: a (3, n) array, the same sums."""
    q = np.where(q_rows[:1] < 0, -q_rows, q_rows)  # the angle in [0, π]
    scale = _rotvec_scale(q[0], q[1], q[2], q[3])
    return np.multiply(q[1:], scale, out=q[1:])


def _rotvec_scale(
    w: NDArray[np.float64], x: NDArray[np.float64], y: NDArray[np.float64], z: NDArray[np.float64]
) -> NDArray[np.float64]:
    """angle / sin(angle / 2) of quaternions with ``w ≥ 0``, by scipy's series near 0."""
    norm_u = np.sqrt(x * x + y * y + z * z)  # summed term by term (einsum's order differs)
    angle = np.asarray(2.0 * np.arctan2(norm_u, w))
    small = angle <= 1e-3
    with np.errstate(invalid="ignore", divide="ignore"):
        scale: NDArray[np.float64] = np.asarray(angle / np.sin(angle / 2.0))
    if small.any():  # the series only where it is used: the same values, elementwise
        a = angle[small]
        scale[small] = 2.0 + a**2 / 12.0 + 7.0 * a**4 / 2880.0
    return scale


def as_euler_xyz_deg(q: Quat) -> NDArray[np.float64]:
    """Extrinsic ``"xyz"`` Euler angles in degrees (``Rotation.as_euler("xyz", degrees=True)``).

    From the rotation matrix ``Rz(c) Ry(b) Rx(a)``: ``a = atan2(R21, R22)``,
    ``b = atan2(−R20, √(R21² + R22²))``, ``c = atan2(R10, R00)``; near ``b = ±90°`` (gimbal
    lock) ``a`` and ``c`` are split differently than scipy splits them.
    """
    q = np.asarray(q, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    s = w * w + x * x + y * y + z * z  # tolerate a not quite unit q, as the matrix would
    r00 = s - 2.0 * (y * y + z * z)
    r10 = 2.0 * (x * y + w * z)
    r20 = 2.0 * (x * z - w * y)
    r21 = 2.0 * (y * z + w * x)
    r22 = s - 2.0 * (x * x + y * y)
    out = np.empty((*q.shape[:-1], 3))
    out[..., 0] = np.arctan2(r21, r22)
    out[..., 1] = np.arctan2(-r20, np.hypot(r21, r22))
    out[..., 2] = np.arctan2(r10, r00)
    return np.degrees(out, out=out)


def as_rotvec(q: Quat) -> NDArray[np.float64]:
    """Rotation vectors in radians (``Rotation.as_rotvec``), by scipy's own formula."""
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., :1] < 0, -q, q)  # the angle in [0, π]
    u = q[..., 1:]
    scale = _rotvec_scale(q[..., 0], u[..., 0], u[..., 1], u[..., 2])
    return scale[..., None] * u
