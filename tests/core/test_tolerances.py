"""Tolerance profiles as data, and the verdict logic."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.tolerances import (
    BUILTIN_PROFILES,
    CONVENTIONAL,
    SRS,
    SRS_V1,
    ToleranceError,
    ToleranceProfile,
    judge,
)


def test_builtin_profiles_match_the_notes():
    assert (SRS.translation_tolerance_mm, SRS.translation_action_mm) == (0.5, 1.0)
    assert (SRS.rotation_tolerance_deg, SRS.rotation_action_deg) == (0.25, 0.5)
    assert (SRS.workspace_translation_mm, SRS.workspace_rotation_deg) == (5.0, 1.0)
    assert (CONVENTIONAL.translation_tolerance_mm, CONVENTIONAL.translation_action_mm) == (1, 2)
    assert (CONVENTIONAL.rotation_tolerance_deg, CONVENTIONAL.rotation_action_deg) == (0.5, 1)
    assert CONVENTIONAL.workspace_translation_mm is None
    assert set(BUILTIN_PROFILES) == {"srs", "conventional"}


def test_round_trip_and_validation():
    for p in BUILTIN_PROFILES.values():
        assert ToleranceProfile.from_dict(p.to_dict()) == p
    d = SRS.to_dict() | {"name": "mine", "translation_action_mm": 0.4}
    with pytest.raises(ToleranceError, match=r"translation_action_mm .* below"):
        ToleranceProfile.from_dict(d)
    with pytest.raises(ToleranceError, match="unknown field 'colour'"):
        ToleranceProfile.from_dict(SRS.to_dict() | {"colour": "red"})
    with pytest.raises(ToleranceError, match="missing field 'rotation_action_deg'"):
        ToleranceProfile.from_dict(
            {k: v for k, v in SRS.to_dict().items() if k != "rotation_action_deg"}
        )
    with pytest.raises(ToleranceError, match="must be positive"):
        ToleranceProfile.from_dict(SRS.to_dict() | {"rotation_tolerance_deg": -1})
    with pytest.raises(ToleranceError, match="finite number"):
        ToleranceProfile.from_dict(SRS.to_dict() | {"rotation_tolerance_deg": "0.2"})
    with pytest.raises(ToleranceError, match="metric"):
        ToleranceProfile.from_dict(SRS.to_dict() | {"metric": "max"})


def _row(t=(0, 0, 0), r=(0, 0, 0)):
    return [*t, *r]


def test_verdict_levels_axes_and_workspace():
    ids = ["ok", "tol", "act", "rot-tol", "lost", "outside", "outside-lost"]
    intended = np.array(
        [
            _row(),
            _row((5, 0, 0)),
            _row((0, -5, 0)),
            _row(r=(0, 1, 0)),
            _row((0, 0, 5)),
            _row((10, 0, 0)),
            _row(r=(5, 0, 0)),
        ],
        dtype=float,
    )
    rmse = np.full((7, 6), 0.1)
    rmse[1, 1] = 0.61  # SI between tolerance and action
    rmse[2, 0] = 1.2  # LR beyond action
    rmse[3, 4] = 0.3  # roll beyond tolerance
    rmse[5, :] = 5.0  # awful, but outside the workspace
    tracked = np.array([True, True, True, True, False, True, False])
    v = judge(SRS_V1, ids, intended, tracked, rmse, rmse * 0, np.array([1, 1, 1, 1, 0.3, 1, 0]))
    assert v.status == "action"
    assert v.pose_status == ["ok", "tolerance", "action", "tolerance", "action", None, None]
    assert v.judged == [True, True, True, True, True, False, False]
    d = v.to_dict()
    assert (d["n_judged"], d["n_not_judged"]) == (5, 2)
    by = {(r["pose_id"], r["axis"]): r for r in d["reasons"]}
    assert set(by) == {("tol", "si_mm"), ("act", "lr_mm"), ("rot-tol", "roll_deg"), ("lost", None)}
    assert by[("tol", "si_mm")]["level"] == "tolerance" and by[("tol", "si_mm")]["limit"] == 0.5
    assert by[("tol", "si_mm")]["message"] == "tol: SI RMSE 0.61 mm > 0.5 mm tolerance"
    assert by[("act", "lr_mm")]["level"] == "action" and by[("act", "lr_mm")]["limit"] == 1.0
    assert "lost tracking" in by[("lost", None)]["message"]


def test_status_is_the_worst_judged_pose():
    intended = np.zeros((2, 6))
    rmse = np.full((2, 6), 0.1)
    assert judge(SRS_V1, ["a", "b"], intended, [True, True], rmse, rmse).status == "ok"
    rmse[1, 5] = 0.26
    v = judge(SRS_V1, ["a", "b"], intended, [True, True], rmse, rmse)
    assert v.status == "tolerance" and v.reasons[0]["axis"] == "yaw_deg"
    # Exactly at the limit is still inside.
    rmse[1, 5] = 0.25
    assert judge(SRS_V1, ["a", "b"], intended, [True, True], rmse, rmse).status == "ok"


def test_metric_abs_error_uses_the_mean_error():
    prof = ToleranceProfile.from_dict(
        CONVENTIONAL.to_dict() | {"name": "abs", "metric": "abs_error"}
    )
    rmse = np.full((1, 6), 3.0)
    err = np.zeros((1, 6))
    err[0, 2] = -1.5
    v = judge(prof, ["p"], np.zeros((1, 6)), [True], rmse, err)
    assert v.status == "tolerance" and v.reasons[0]["axis"] == "ap_mm"
    assert v.reasons[0]["value"] == 1.5


def test_nothing_judged_is_not_a_pass():
    v = judge(
        SRS_V1, ["far"], np.array([_row((10, 0, 0))]), [True], np.zeros((1, 6)), np.zeros((1, 6))
    )
    assert v.status == "action" and "nothing could be judged" in v.reasons[0]["message"]
