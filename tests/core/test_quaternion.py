"""The numpy quaternion fast path against scipy's ``Rotation``, its reference.

Random rotations (hypothesis) for each product, then the whole per-frame error of the
evaluation on real PLUS recordings, and a whole analysis with the reference path swapped
in: the documents must agree to 1e-9.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from app.core import evaluation
from app.core import quaternion as quat
from app.core.calibration import calibrate
from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.importers import import_frames
from app.qa import TrackingQA

PLUS_DIR = Path(__file__).resolve().parents[1] / "data" / "plus"
TOL = 1e-12

# 4-vectors away from zero, normalised by the functions under test as Rotation does
raw_quats = arrays(
    np.float64,
    st.tuples(st.integers(1, 40), st.just(4)),
    elements=st.floats(-1.0, 1.0, allow_nan=False, width=64),
).filter(lambda q: bool((np.linalg.norm(q, axis=1) > 1e-3).all()))


def _rot(q: np.ndarray) -> Rotation:
    return Rotation.from_quat(q, scalar_first=True)


def _same_rotation(a: np.ndarray, b: np.ndarray) -> None:
    """Unit quaternions equal up to sign (q and −q are one rotation)."""
    sign = np.sign(np.einsum("ij,ij->i", a, b))[:, None]
    np.testing.assert_allclose(a, sign * b, atol=TOL, rtol=0)


@settings(max_examples=200, deadline=None)
@given(raw_quats, raw_quats)
def test_multiply_is_rotation_product(p: np.ndarray, q: np.ndarray) -> None:
    n = min(len(p), len(q))
    p, q = quat.normalised(p[:n]), quat.normalised(q[:n])
    want = (_rot(p) * _rot(q)).as_quat(scalar_first=True)
    _same_rotation(quat.multiply(p, q), want)
    _same_rotation(
        quat.multiply(p, quat.conjugate(q)), (_rot(p) * _rot(q).inv()).as_quat(scalar_first=True)
    )


@settings(max_examples=200, deadline=None)
@given(raw_quats, st.floats(-2000, 2000), st.floats(-2000, 2000), st.floats(-2000, 2000))
def test_rotate_is_apply(q: np.ndarray, x: float, y: float, z: float) -> None:
    q = quat.normalised(q)
    v = np.array([x, y, z])
    # relative to the vector's size: 1e-12 of a metre-sized lever arm in mm
    scale = max(1.0, float(np.linalg.norm(v)))
    np.testing.assert_allclose(quat.rotate(q, v), _rot(q).apply(v), atol=TOL * scale, rtol=0)


@settings(max_examples=300, deadline=None)
@given(raw_quats)
def test_euler_angles_are_as_euler(q: np.ndarray) -> None:
    q = quat.normalised(q)
    with warnings.catch_warnings():  # scipy warns at gimbal lock, left out below
        warnings.simplefilter("ignore", UserWarning)
        want = _rot(q).as_euler("xyz", degrees=True)
    # away from gimbal lock (|b| = 90°), where a and c are not determined separately
    keep = np.abs(want[:, 1]) < 89.9
    got = quat.as_euler_xyz_deg(q)
    diff = (got - want + 180.0) % 360.0 - 180.0  # ±180° are one angle
    np.testing.assert_allclose(diff[keep], 0.0, atol=1e-10)
    np.testing.assert_allclose(got[keep][:, 1], want[keep][:, 1], atol=1e-10)


def test_euler_angles_of_small_rotations_agree_to_1e12_deg() -> None:
    """The evaluation's angles are errors of a fraction of a degree."""
    rng = np.random.default_rng(7)
    angles = rng.normal(0, 0.5, (20_000, 3))
    q = Rotation.from_euler("xyz", angles, degrees=True).as_quat(scalar_first=True)
    np.testing.assert_allclose(quat.as_euler_xyz_deg(q), angles, atol=TOL, rtol=0)


@settings(max_examples=300, deadline=None)
@given(raw_quats)
def test_rotvec_is_as_rotvec(q: np.ndarray) -> None:
    q = quat.normalised(q)
    # at exactly 180° (w = 0) the vector and its negative are one rotation
    keep = np.abs(q[:, 0]) > 1e-9
    got, want = quat.as_rotvec(q)[keep], _rot(q).as_rotvec()[keep]
    np.testing.assert_allclose(got, want, atol=1e-11, rtol=0)


def test_rotvec_of_tiny_rotations() -> None:
    rng = np.random.default_rng(3)
    rv = rng.normal(0, 1e-5, (5000, 3))
    q = Rotation.from_rotvec(rv).as_quat(scalar_first=True)
    np.testing.assert_allclose(quat.as_rotvec(q), rv, atol=1e-15, rtol=0)


PLUS_RECORDINGS = [
    ("SyntheticTrackerBuffer20.igs.mha", None),
    ("Prostate10_tracker.igs.mha", None),
    ("SlidingProbeTrackingData.igs.mha", "ProbeToTracker"),
    ("SlidingProbeTrackingData.igs.mha", "NeedleToTracker"),
    ("SlidingProbeTrackingData.igs.mha", "ReferenceToTracker"),
]


@pytest.mark.parametrize(("name", "transform"), PLUS_RECORDINGS)
def test_frame_errors_fast_path_equals_rotation_path_on_plus_recordings(
    name: str, transform: str | None
) -> None:
    """Real tracker rotations from PLUS recordings, through a real calibration."""
    frames = import_frames("plus", PLUS_DIR / name, transform=transform).frames
    ok = frames.valid
    assert ok.sum() >= 5, name
    s = simulate_session(get_protocol("paper-2016"), "polaris-like", seed=11)
    cal = calibrate(s.poses, s.frames)
    rng = np.random.default_rng(5)
    reference = np.column_stack([rng.normal(0, 5, (7, 3)), rng.normal(0, 2, (7, 3))])
    owner = rng.integers(0, 7, int(ok.sum()))
    args = (cal, frames.position_mm[ok], frames.quat_wxyz[ok], reference, owner)
    fast = evaluation.frame_errors(*args)
    ref = evaluation.frame_errors_reference(*args)
    np.testing.assert_allclose(fast[0], ref[0], atol=1e-9, rtol=0)
    diff = (fast[1] - ref[1] + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(diff, 0.0, atol=1e-9)


def _numbers(doc: object, path: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.update(_numbers(v, f"{path}.{k}"))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out.update(_numbers(v, f"{path}[{i}]"))
    elif isinstance(doc, float | int) and not isinstance(doc, bool):
        out[path] = float(doc)
    return out


def test_whole_analysis_with_the_reference_path_agrees_to_1e9(monkeypatch) -> None:
    s = simulate_session(get_protocol("paper-2016"), "hd-surface-like", seed=4)
    fast = TrackingQA(s.poses, s.frames).analyze().to_dict()
    monkeypatch.setattr(evaluation, "frame_errors", evaluation.frame_errors_reference)
    ref = TrackingQA(s.poses, s.frames).analyze().to_dict()
    a, b = _numbers(fast), _numbers(ref)
    assert a.keys() == b.keys()
    worst = max(abs(a[k] - b[k]) for k in a)
    assert worst <= 1e-9, worst
    assert fast["verdict"] == ref["verdict"]


@settings(max_examples=100, deadline=None)
@given(raw_quats, raw_quats, st.booleans())
def test_sandwich_is_two_rotation_products(q: np.ndarray, r: np.ndarray, ordered: bool) -> None:
    """p ⊗ q[i] ⊗ r[owner[i]] by one 4×4 matrix per r, sorted owners or not."""
    q, r = quat.normalised(q), quat.normalised(r)
    p = quat.normalised(np.array([0.3, -0.5, 0.7, 0.1]))
    owner = np.random.default_rng(len(q)).integers(0, len(r), len(q))
    if ordered:
        owner.sort()
    want = (_rot(p[None]) * _rot(q) * _rot(r[owner])).as_quat(scalar_first=True)
    _same_rotation(quat.sandwich(p, q, r, owner), want)


@settings(max_examples=200, deadline=None)
@given(raw_quats, st.floats(-2000, 2000), st.floats(-2000, 2000), st.floats(-2000, 2000))
def test_rotate_rows_is_apply_and_rotate_bit_for_bit(
    q: np.ndarray, x: float, y: float, z: float
) -> None:
    """The evaluation's component-row layout: same rotation as scipy, same bits as rotate."""
    q = quat.normalised(q)
    v = np.array([x, y, z])
    got = quat.rotate_rows(np.ascontiguousarray(q.T), v).T
    scale = max(1.0, float(np.linalg.norm(v)))
    np.testing.assert_allclose(got, _rot(q).apply(v), atol=TOL * scale, rtol=0)
    np.testing.assert_array_equal(got, quat.rotate(q, v))


@settings(max_examples=200, deadline=None)
@given(raw_quats)
def test_euler_rows_are_as_euler_and_the_column_form_bit_for_bit(q: np.ndarray) -> None:
    q = quat.normalised(q)
    got = quat.euler_xyz_deg_rows(np.ascontiguousarray(q.T)).T
    np.testing.assert_array_equal(got, quat.as_euler_xyz_deg(q))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        want = _rot(q).as_euler("xyz", degrees=True)
    keep = np.abs(want[:, 1]) < 89.9
    diff = (got - want + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(diff[keep], 0.0, atol=1e-10)


@settings(max_examples=200, deadline=None)
@given(raw_quats, raw_quats)
def test_row_product_and_rotvec_are_rotation_and_the_column_forms_bit_for_bit(
    p: np.ndarray, q: np.ndarray
) -> None:
    """The dwell-motion path: (q ⊗ p*) as rotation vectors, on component rows."""
    n = min(len(p), len(q))
    p, q = quat.normalised(p[:n]), quat.normalised(q[:n])
    rel = quat.multiply_rows(np.ascontiguousarray(q.T), quat.conjugate(p).T)
    np.testing.assert_array_equal(rel.T, quat.multiply(q, quat.conjugate(p)))
    got = quat.rotvec_rows(rel.copy()).T
    np.testing.assert_array_equal(got, quat.as_rotvec(rel.T))
    keep = np.abs(rel[0]) > 1e-9  # at 180° v and −v are one rotation
    want = (_rot(q) * _rot(p).inv()).as_rotvec()
    np.testing.assert_allclose(got[keep], want[keep], atol=1e-11, rtol=0)


def test_rotvec_of_a_mix_of_tiny_and_large_rotations_and_of_one() -> None:
    """The series near 0 is taken only where the angle is small: each element as
    Rotation gives it, in any mix, and for a single quaternion (a 0-d angle)."""
    rng = np.random.default_rng(11)
    rv = rng.normal(0, 1e-5, (600, 3))
    rv[::3] = rng.normal(0, 1.0, (200, 3))  # every third one large
    rv[5] = 0.0  # the identity: the general formula is 0/0 there
    q = Rotation.from_rotvec(rv).as_quat(scalar_first=True)
    ref = _rot(q).as_rotvec()
    assert np.abs(quat.as_rotvec(q) - ref).max() < TOL
    assert np.abs(quat.rotvec_rows(np.ascontiguousarray(q.T)).T - ref).max() < TOL
    assert np.all(quat.as_rotvec(q[5]) == 0.0) and quat.as_rotvec(q[5]).shape == (3,)
    assert np.abs(quat.as_rotvec(q[0]) - ref[0]).max() < TOL


@given(
    arrays(
        np.float64,
        st.tuples(st.integers(0, 30), st.integers(1, 5)),
        elements=st.sampled_from([0.0, 1.5, -2.0, np.nan, np.inf, -np.inf]),
    )
)
def test_finite_rows_flags_the_rows_isfinite_all_flags(a: np.ndarray) -> None:
    from app.core.data import finite_rows

    np.testing.assert_array_equal(finite_rows(a), np.isfinite(a).all(axis=1))
