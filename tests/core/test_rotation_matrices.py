"""The importers' matrix checks and matrix-to-quaternion fast path against scipy.

``quat_wxyz_from_matrices`` must give what ``Rotation.from_matrix`` gives, including for
matrices that are only nearly orthonormal (as printed by recorders) and near the branch
changes of Shepperd's method (180° turns, ties between diagonal entries).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.core.transforms import check_rotation_matrices, quat_wxyz_from_matrices


def _scipy_wxyz(mats: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(mats).as_quat()[:, [3, 0, 1, 2]]


@pytest.mark.parametrize("noise", [0.0, 1e-9, 1e-6, 1e-3, 3e-3])
def test_quaternions_match_scipy_on_noisy_matrices(noise: float) -> None:
    rng = np.random.default_rng(7)
    mats = Rotation.random(5000, random_state=3).as_matrix()
    mats = mats + noise * rng.standard_normal(mats.shape)
    q = quat_wxyz_from_matrices(mats)
    ref = _scipy_wxyz(mats)
    # the same numbers, sign included (scipy's convention is kept)
    np.testing.assert_allclose(q, ref, atol=1e-12, rtol=0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)


def test_branch_edges_match_scipy() -> None:
    angles = np.array([np.pi, np.pi - 1e-9, np.pi / 2, 1e-12, 0.0])
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 1, 1], [1, -1, 1]], float)
    axes /= np.linalg.norm(axes, axis=1)[:, None]
    rotvecs = (angles[:, None, None] * axes[None]).reshape(-1, 3)
    mats = Rotation.from_rotvec(rotvecs).as_matrix()
    q = quat_wxyz_from_matrices(mats)
    ref = _scipy_wxyz(mats)
    # q and -q are the same rotation; at exact ties the sign may differ from scipy's
    same = np.minimum(np.abs(q - ref).max(axis=1), np.abs(q + ref).max(axis=1))
    assert same.max() < 1e-12
    back = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(back, mats, atol=1e-12)


def test_check_rotation_matrices_sorts_rotations_reflections_and_junk() -> None:
    rot = Rotation.random(4, random_state=1).as_matrix()
    reflection = rot[1] @ np.diag([1.0, 1.0, -1.0])
    skewed = rot[2] + 0.05 * np.eye(3)
    nan = rot[3].copy()
    nan[0, 0] = np.nan
    slightly_off = rot[0] + 5e-3 * np.array([[1, 0, 0], [0, 0, 0], [0, 0, 0]])
    mats = np.stack([rot[0], reflection, skewed, nan, slightly_off, np.zeros((3, 3))])
    ok, refl = check_rotation_matrices(mats)
    assert ok.tolist() == [True, False, False, False, True, False]
    assert refl.tolist() == [False, True, False, False, False, False]
    dev = np.abs(slightly_off @ slightly_off.T - np.eye(3)).max()
    assert 5e-3 < dev < 1e-2  # within the tolerance, so accepted above


def test_chunks_join_seamlessly(monkeypatch: pytest.MonkeyPatch) -> None:
    from app.core import transforms

    mats = Rotation.random(1000, random_state=5).as_matrix() + 1e-6
    whole = quat_wxyz_from_matrices(mats)
    monkeypatch.setattr(transforms, "QUAT_CHUNK", 7)
    np.testing.assert_allclose(quat_wxyz_from_matrices(mats), whole, atol=1e-15, rtol=0)
    np.testing.assert_allclose(whole, _scipy_wxyz(mats), atol=1e-12, rtol=0)
    assert quat_wxyz_from_matrices(np.zeros((0, 3, 3))).shape == (0, 4)


def test_matrix_checks_in_blocks_are_the_whole_array_checks(monkeypatch) -> None:
    """Blocks of 7 over 1000 matrices of every kind give what the plain definitions give:
    orthonormal (Gram matrix within the tolerance) and the sign of ``np.linalg.det``."""
    from app.core import transforms

    rng = np.random.default_rng(3)
    mats = Rotation.random(1000, random_state=6).as_matrix()
    mats[::5] = mats[::5] @ np.diag([1.0, -1.0, 1.0])  # reflections
    mats[1::9, 0, 2] += 0.01  # off by more than the tolerance
    mats[2::13, 1, 1] = rng.choice([np.nan, np.inf, -np.inf], size=len(mats[2::13]))
    mats[3::17] = 0.0
    gram = mats @ np.swapaxes(mats, 1, 2)
    with np.errstate(invalid="ignore"):
        dev = np.abs(gram - np.eye(3)).max(axis=(1, 2))
        ortho = np.isfinite(mats).all(axis=(1, 2)) & (dev <= transforms.ORTHONORMAL_TOL)
        det = np.linalg.det(np.where(np.isfinite(mats), mats, 0.0))
    monkeypatch.setattr(transforms, "QUAT_CHUNK", 7)
    ok, refl = check_rotation_matrices(mats)
    np.testing.assert_array_equal(ok, ortho & (det > 0))
    np.testing.assert_array_equal(refl, ortho & (det < 0))
    assert 0 < refl.sum() < ok.sum() < len(mats) - 100
    empty = check_rotation_matrices(np.zeros((0, 3, 3)))
    assert empty[0].shape == empty[1].shape == (0,)
