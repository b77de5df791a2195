"""Hexapod kinematics: IK against first principles, IK∘FK round trips, reachability."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from app.core.kinematics import (
    KinematicsError,
    PhantomGeometry,
    PhantomLimitError,
    check_reachable,
    forward_kinematics,
    inverse_kinematics,
    strut_vectors_mm,
)
from app.core.protocols import BUILTIN_PROTOCOLS

G = PhantomGeometry()
mm = st.floats(-20.0, 20.0, allow_nan=False)
deg = st.floats(-8.0, 8.0, allow_nan=False)


def test_pure_lift_matches_pythagoras() -> None:
    # Lifting by dz changes only the vertical leg of each strut's right triangle.
    b, p = G.base_joints_mm(), G.platform_joints_mm()
    horiz = np.linalg.norm((p - b)[:, :2], axis=1)
    vert = G.home_height_mm
    for dz in (-12.0, 0.0, 7.5):
        L = inverse_kinematics(G, [0, 0, dz, 0, 0, 0])
        np.testing.assert_allclose(L, np.hypot(horiz, vert + dz), rtol=0, atol=1e-12)


def test_home_struts_are_equal_and_in_stroke() -> None:
    home = G.home_lengths_mm()
    np.testing.assert_allclose(home, home[0], atol=1e-12)
    assert G.stroke_min_mm < home[0] < G.stroke_max_mm


def test_yaw_follows_the_hexapods_symmetry() -> None:
    # Yaw about H (on the axis): by the 3-fold symmetry the even and the odd struts stay
    # equal among themselves, and by the mirror symmetry of each pair, +5° of yaw on the
    # even struts is -5° on the odd ones.
    plus = inverse_kinematics(G, [0, 0, 0, 0, 0, 5.0])
    minus = inverse_kinematics(G, [0, 0, 0, 0, 0, -5.0])
    np.testing.assert_allclose(plus[::2], plus[0], atol=1e-9)
    np.testing.assert_allclose(plus[1::2], plus[1], atol=1e-9)
    np.testing.assert_allclose(plus[::2], minus[1::2], atol=1e-9)
    assert abs(plus[0] - plus[1]) > 1.0


@settings(max_examples=300, deadline=None)
@given(st.tuples(mm, mm, mm, deg, deg, deg))
def test_ik_fk_round_trip_is_exact(pose: tuple[float, ...]) -> None:
    pose6 = np.array(pose)
    L = inverse_kinematics(G, pose6)
    back = forward_kinematics(G, L)
    np.testing.assert_allclose(back[:3], pose6[:3], rtol=0, atol=1e-9)  # mm
    np.testing.assert_allclose(back[3:], pose6[3:], rtol=0, atol=1e-9)  # deg
    np.testing.assert_allclose(inverse_kinematics(G, back), L, rtol=0, atol=1e-9)


def test_ik_fk_vectorised_over_the_workspace_corners() -> None:
    corners = np.array(list(itertools.product((-20.0, 20.0), repeat=3)))
    angles = np.array(list(itertools.product((-8.0, 0.0, 8.0), repeat=3)))
    poses = np.array([[*t, *a] for t in corners for a in angles])
    L = inverse_kinematics(G, poses)
    assert L.shape == (len(poses), 6)
    check_reachable(G, poses)  # the default geometry holds the whole ±20 mm × ±8° box
    np.testing.assert_allclose(forward_kinematics(G, L), poses, rtol=0, atol=1e-9)


def test_builtin_protocols_are_reachable() -> None:
    for proto in BUILTIN_PROTOCOLS.values():
        check_reachable(G, proto.intended, [p.pose_id for p in proto.poses])


def test_reachability_names_pose_strut_and_excess() -> None:
    poses = np.zeros((3, 6))
    poses[2] = [0, 0, 70.0, 0, 0, 0]  # a 70 mm lift: all struts too long
    L = inverse_kinematics(G, poses[2])
    with pytest.raises(PhantomLimitError) as err:
        check_reachable(G, poses, ["a", "b", "lift"])
    msg = str(err.value)
    assert err.value.pose_index == 2 and err.value.pose_id == "lift" and err.value.strut == 1
    assert "pose 3 (lift" in msg and "strut 1" in msg
    assert f"{L[0] - G.stroke_max_mm:.3f} mm longer than the maximum" in msg


def test_reachability_refuses_too_short_and_nan() -> None:
    with pytest.raises(PhantomLimitError, match="shorter than the minimum"):
        check_reachable(G, [0, 0, -60.0, 0, 0, 0])
    with pytest.raises(PhantomLimitError, match="finite"):
        check_reachable(G, [0, np.nan, 0, 0, 0, 0])


def test_fk_refuses_impossible_lengths() -> None:
    with pytest.raises(KinematicsError):
        forward_kinematics(G, [10.0, 10.0, 10.0, 500.0, 500.0, 500.0])
    with pytest.raises(KinematicsError, match="finite"):
        forward_kinematics(G, [np.nan] * 6)


def test_fk_detects_a_singular_geometry() -> None:
    # Equal rings, with each platform joint straight above its base joint: six vertical
    # struts cannot hold the platform sideways, so the leg Jacobian is rank deficient.
    g = PhantomGeometry(
        base_pair_angle_deg=20.0, platform_pair_angle_deg=100.0, platform_radius_mm=130.0
    )
    np.testing.assert_allclose(g.home_lengths_mm(), g.home_height_mm, atol=1e-9)
    with pytest.raises(KinematicsError, match="singular"):
        forward_kinematics(g, g.home_lengths_mm() + 0.5)


def test_geometry_dict_round_trip_and_validation() -> None:
    g = PhantomGeometry(home_height_mm=190.0, control_point_height_mm=80.0)
    assert PhantomGeometry.from_dict(g.to_dict()) == g
    with pytest.raises(ValueError, match="unknown field 'radius'"):
        PhantomGeometry.from_dict({"radius": 3})
    with pytest.raises(ValueError, match="home_height_mm must be a number"):
        PhantomGeometry.from_dict({"home_height_mm": "tall"})
    with pytest.raises(ValueError, match=r"stroke_min_mm .* must be below"):
        PhantomGeometry(stroke_min_mm=260.0, stroke_max_mm=250.0)
    with pytest.raises(ValueError, match="outside the stroke"):
        PhantomGeometry(stroke_min_mm=100.0, stroke_max_mm=150.0)


@pytest.mark.parametrize("height_mm", [0.0, 60.0, 200.0])
@settings(max_examples=60, deadline=None)
@given(pose=st.tuples(mm, mm, mm, deg, deg, deg))
def test_round_trip_for_other_control_points(height_mm: float, pose: tuple[float, ...]) -> None:
    # Moving H up the axis changes every strut for a rotation, never the round trip.
    g = PhantomGeometry(control_point_height_mm=height_mm, stroke_min_mm=1, stroke_max_mm=1000)
    pose6 = np.array(pose)
    L = inverse_kinematics(g, pose6)
    np.testing.assert_allclose(forward_kinematics(g, L), pose6, rtol=0, atol=1e-9)
    # and from a poor starting guess too
    np.testing.assert_allclose(
        forward_kinematics(g, L, initial=-pose6 / 2), pose6, rtol=0, atol=1e-9
    )


def test_rotation_is_about_the_control_point() -> None:
    # A 5° pitch about H moves the platform joints on circles around H: the joints'
    # distance to H is unchanged, and H itself (pose translation 0) stays put.
    pitch = np.array([0, 0, 0, 5.0, 0, 0])
    vec = strut_vectors_mm(G, pitch)[0]  # l_i = R p_i − b_i
    moved_joints = vec + G.base_joints_mm()
    np.testing.assert_allclose(
        np.linalg.norm(moved_joints, axis=1),
        np.linalg.norm(G.platform_joints_mm(), axis=1),
        atol=1e-12,
    )
    expected = Rotation.from_euler("x", 5.0, degrees=True).apply(G.platform_joints_mm())
    np.testing.assert_allclose(moved_joints, expected, atol=1e-12)
