"""Per-device axis and sign mappings."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.importers.mapping import MappingError, parse_mapping

AXES = ("LAT", "LNG", "VRT")


def test_spec_and_dict_forms_agree() -> None:
    a = parse_mapping("x=-LAT, y=vrt ,z=+LNG", AXES)
    b = parse_mapping({"x": "-LAT", "y": "VRT", "z": "LNG"}, AXES)
    expected = np.array([[-1, 0, 0], [0, 0, 1], [0, 1, 0.0]])
    np.testing.assert_array_equal(a.matrix, expected)
    np.testing.assert_array_equal(b.matrix, expected)
    np.testing.assert_array_equal(a.apply_positions(np.array([[1.0, 2.0, 3.0]])), [[-1, 3, 2]])
    assert a.det == 1.0 and not a.is_reflection and a.warning is None


def test_identity_default() -> None:
    m = parse_mapping(None, AXES)
    assert m.is_identity and m.spec == "x=LAT,y=LNG,z=VRT"


def test_reflection_is_named() -> None:
    m = parse_mapping("x=-LAT,y=LNG,z=VRT", AXES)
    assert m.is_reflection and m.det == -1.0
    assert m.warning is not None and "calibration cannot absorb" in m.warning


@pytest.mark.parametrize(
    ("spec", "problem"),
    [
        ("x=LAT,y=LAT,z=VRT", "LAT is used twice (for x and y)"),
        ("x=LAT,x=LNG,z=VRT", "x is given twice"),
        ("x=LAT,y=LNG", "no source for z"),
        ("x=LAT,y=LNG,w=VRT", "unknown target axis 'w'"),
        ("x=LAT,y=LNG,z=UP", "unknown device axis 'UP' for z"),
        ("x=LAT;y=LNG;z=VRT", "is not of the form"),
        ("x:LAT", "is not of the form"),
        ("", "axis mapping is empty"),
        ("x=--LAT,y=LNG,z=VRT", "unknown device axis"),
    ],
)
def test_invalid_specs_name_the_problem(spec: str, problem: str) -> None:
    with pytest.raises(MappingError) as exc:
        parse_mapping(spec, AXES)
    assert problem in str(exc.value)
    assert "e.g." in str(exc.value)  # always shows a correct example


def test_rotations_follow_positions() -> None:
    """R_out (M p) = M (R p): a mapped frame describes the same motion."""
    rng = np.random.default_rng(0)
    r = Rotation.random(20, random_state=rng)
    p = rng.normal(size=(20, 3))
    for spec in ("x=LNG,y=-LAT,z=VRT", "x=-LAT,y=LNG,z=VRT", "x=VRT,y=LAT,z=-LNG"):
        m = parse_mapping(spec, AXES)
        r_out = m.apply_rotations(r)
        np.testing.assert_allclose(
            r_out.apply(m.apply_positions(p)), m.apply_positions(r.apply(p)), atol=1e-12
        )
        assert np.allclose(np.linalg.det(r_out.as_matrix()), 1.0)
