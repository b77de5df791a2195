"""TrackingQA end to end on simulated sessions, against the simulator's truth."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from app.core.protocols import Protocol, ProtocolPose, get_protocol
from app.core.simulator import TrackerPreset, drop_frames, simulate_session
from app.core.transforms import AXES
from app.qa import AnalysisError, TrackingQA

DAILY = get_protocol("daily-quick")
SIX = set(AXES)


def clean(kind: str = "ir", **kw) -> TrackerPreset:
    base = dict(
        name="clean",
        kind=kind,
        frame_rate_hz=8.0,
        position_noise_mm=(0.02, 0.02, 0.02),
        rotation_noise_deg=(0.002, 0.002, 0.002),
    )
    return TrackerPreset(**(base | kw))


@pytest.fixture(scope="module")
def daily_result():
    s = simulate_session(DAILY, "polaris-like", seed=11)
    return s, TrackingQA(s.poses, s.frames).analyze()


def test_result_document_has_the_documented_shape(daily_result):
    _, res = daily_result
    d = json.loads(json.dumps(res.to_dict(), allow_nan=False))
    assert set(d) == {
        "schema", "software_version", "euler_convention", "reference", "calibration",
        "evaluation", "verdict", "profile", "protocol", "time_offset_s", "warnings", "timing",
    }  # fmt: skip
    assert d["schema"] == "trackqa.result/2" and d["reference"] == "intended"
    assert set(d["timing"]) >= {"time_offset_s", "applied", "reliable"}
    assert d["timing"]["applied"] is False and d["warnings"] == []
    cal = d["calibration"]
    keys = "method R_HA delta_HN_mm delta_AM_mm R_AM delta_BM_mm lever_arm_mm residuals"
    for k in (*keys.split(), "uncertainty", "condition_number", "n_poses"):
        assert k in cal, k
    assert cal["method"] == "joint"
    assert np.array(cal["R_HA"]).shape == (3, 3) and len(cal["delta_HN_mm"]) == 3
    assert set(cal["uncertainty"]) == {"R_HA_deg", "delta_HN_mm", "delta_AM_mm", "R_AM_deg"}
    assert cal["n_poses"] == {"calibration-translation": 9, "calibration-rotation": 6}
    assert len(cal["residuals"]["poses"]) == 15
    ev = d["evaluation"]
    assert len(ev["poses"]) == 10
    p = ev["poses"][0]
    for k in ("error", "sd", "rmse", "intended", "measured", "achieved"):
        assert set(p[k]) == SIX, k
    assert p["position"] == "iso" and p["angular_state"] == "none" and p["group"] == "iso"
    assert p["tracked"] is True and p["judged"] is True and p["status"] in ("ok", "tolerance")
    assert p["n_frames"] <= p["n_total"] and p["n_total"] >= 39
    assert set(ev["max_rmse"]) == SIX
    assert [r["group"] for r in ev["table_i"]] == ["iso", "lr5", "si5", "ap5"]
    assert ev["table_i"][1]["label"] == "(±5,0,0)" and ev["table_i"][1]["n_poses"] == 2
    assert d["verdict"]["profile"] == "srs" and d["verdict"]["n_judged"] == 10
    assert d["profile"] == res.profile.to_dict()
    assert d["protocol"] == {"name": "daily-quick", "version": 1}
    for k in ("availability", "n_expected", "accuracy_ci95", "vector_error_mm", "motion"):
        assert k in p, k
    assert "Verdict (srs v2" in res.report_text() and "(±5,0,0)" in res.report_text()


def test_errors_match_a_known_scale_error():
    """A 5 % LR scale error shows up as ±0.25 mm at lr±5 and nothing at the isocentre."""
    preset = clean(scale_error=(0.05, 0.0, 0.0))
    s = simulate_session(DAILY, preset, seed=12, phantom_error=False)
    res = TrackingQA(s.poses, s.frames).analyze(profile="conventional")
    ev = res.evaluation
    err = dict(zip(ev.pose_id, ev.error, strict=True))
    # The calibration's Kabsch fit is blind to a symmetric scale error, so the full error
    # appears in the evaluation, with its sign: measured − intended.
    assert err["E-lr+5-none"][0] == pytest.approx(0.25, abs=0.03)
    assert err["E-lr-5-none"][0] == pytest.approx(-0.25, abs=0.03)
    assert abs(err["E-iso-none"][0]) < 0.03
    assert abs(err["E-si+5-none"][1]) < 0.03
    rm = dict(zip(ev.pose_id, ev.rmse, strict=True))
    assert rm["E-lr+5-none"][0] == pytest.approx(np.hypot(0.25, 0.02), abs=0.03)
    sd = dict(zip(ev.pose_id, ev.sd, strict=True))
    # Precision = the noise (rotation noise times the lever arm adds < 0.006 mm here).
    assert sd["E-iso-none"][0] == pytest.approx(0.02, rel=0.35)
    # Measured pose = intended + error, in phantom coordinates.
    meas = dict(zip(ev.pose_id, ev.measured, strict=True))
    assert meas["E-lr+5-none"][0] == pytest.approx(5.25, abs=0.03)
    assert meas["E-iso-pitch1"][3] == pytest.approx(1.0, abs=0.01)


def test_rotation_error_is_measured_against_the_intended_rotation():
    preset = clean(rotation_scale_error=(0.1, 0.0, 0.0))  # pitch reported 10 % too big
    s = simulate_session(DAILY, preset, seed=13, phantom_error=False)
    ev = TrackingQA(s.poses, s.frames).analyze(method="sequential").evaluation
    err = dict(zip(ev.pose_id, ev.error, strict=True))
    assert err["E-iso-pitch1"][3] == pytest.approx(0.1, abs=0.01)
    assert abs(err["E-iso-roll1"][4]) < 0.01 and abs(err["E-iso-none"][3]) < 0.01


def _tilt_protocol() -> Protocol:
    cal = [p for p in DAILY.poses if p.phase != "evaluation"]
    ev = [
        ProtocolPose("E-iso-none", "evaluation"),
        ProtocolPose("E-lr+10-pitch5", "evaluation", lr_mm=10, pitch_deg=5),
        ProtocolPose("E-lr+5-pitch1", "evaluation", lr_mm=5, pitch_deg=1),
    ]
    return Protocol(name="tilt", poses=tuple(cal + ev), dwell_s=4.0)


def test_failure_to_track_is_detected_and_reported():
    preset = clean(kind="surface", track_limit_deg=6.0, track_limit_shrink_deg_per_mm=0.2)
    s = simulate_session(_tilt_protocol(), preset, seed=14, phantom_error=False)
    res = TrackingQA(s.poses, s.frames).analyze(profile="conventional")
    d = res.to_dict()
    ev = {p["pose_id"]: p for p in d["evaluation"]["poses"]}
    lost = ev["E-lr+10-pitch5"]
    assert lost["tracked"] is False and lost["n_frames"] == 0 and lost["n_total"] > 0
    assert lost["rmse"] == {a: None for a in AXES} and lost["status"] == "action"
    assert d["evaluation"]["untracked"] == ["E-lr+10-pitch5"]
    assert d["verdict"]["status"] == "action"
    # The srs profile does not judge that pose: reported but not judged.
    srs = TrackingQA(s.poses, s.frames).analyze(profile="srs").to_dict()
    ev = {p["pose_id"]: p for p in srs["evaluation"]["poses"]}
    assert ev["E-lr+10-pitch5"]["judged"] is False and ev["E-lr+10-pitch5"]["status"] is None
    assert srs["verdict"]["status"] == "ok"
    # max_rmse covers tracked poses only.
    mx = max(p["rmse"]["lr_mm"] for p in srs["evaluation"]["poses"] if p["tracked"])
    assert srs["evaluation"]["max_rmse"]["lr_mm"] == mx


def test_min_valid_fraction_is_the_dropout_limit_not_lost_tracking():
    """Semantics changed in result schema 2: availability below the limit is *dropout*
    (tolerance, with a warning); lost tracking is too few frames or a sustained gap."""
    s = simulate_session(DAILY, clean(dropout_fraction=0.3), seed=15, phantom_error=False)
    strict = TrackingQA(s.poses, s.frames).analyze(min_valid_fraction=0.9)
    loose = TrackingQA(s.poses, s.frames).analyze(min_valid_fraction=0.5)
    assert strict.evaluation.tracked.all() and loose.evaluation.tracked.all()
    np.testing.assert_allclose(strict.evaluation.availability, 0.7, atol=0.2)
    assert np.isfinite(strict.evaluation.rmse).all()
    v = strict.verdict
    assert v.status == "tolerance" and {r["kind"] for r in v.reasons} == {"dropout"}
    assert {w["code"] for w in strict.warnings} == {"dropout"}
    assert loose.verdict.status == "ok" and loose.warnings == []


def test_time_offset_is_applied_without_touching_raw_frames():
    s = simulate_session(DAILY, "polaris-like", seed=16)
    late = s.frames.shifted(7.5)
    t_before = late.t_s.copy()
    with pytest.raises(AnalysisError, match="every pose has no frames in its dwell window"):
        TrackingQA(s.poses, dataclasses.replace(late, t_s=late.t_s + 1000)).analyze()
    a = TrackingQA(s.poses, s.frames).analyze().to_dict()
    b = TrackingQA(s.poses, late).analyze(time_offset_s=-7.5).to_dict()
    np.testing.assert_array_equal(late.t_s, t_before)
    assert b["time_offset_s"] == -7.5
    assert a["evaluation"]["max_rmse"] == pytest.approx(b["evaluation"]["max_rmse"], abs=1e-9)


def _without_window(s, pose_id):
    i = s.poses.pose_id.index(pose_id)
    inside = (s.frames.t_s >= s.poses.t_start_s[i]) & (s.frames.t_s <= s.poses.t_end_s[i])
    return drop_frames(s.frames, inside)


def test_pose_without_frames_is_untracked_not_a_failed_session():
    """Semantics changed in result schema 2: an empty window makes its pose untracked."""
    s = simulate_session(DAILY, "polaris-like", seed=17)
    d = TrackingQA(s.poses, _without_window(s, "E-si+5-none")).analyze().to_dict()
    p = {q["pose_id"]: q for q in d["evaluation"]["poses"]}["E-si+5-none"]
    assert p["tracked"] is False and p["n_total"] == 0 and p["availability"] == 0.0
    assert p["lost_reason"] == "no frames in its dwell window"
    assert d["verdict"]["status"] == "action"  # judged by srs
    assert d["evaluation"]["untracked"] == ["E-si+5-none"]
    # Outside the judged workspace it is reported and the session still passes.
    paper = simulate_session(get_protocol("paper-2016"), "polaris-like", seed=17)
    d = TrackingQA(paper.poses, _without_window(paper, "E-lr+10-pitch5")).analyze().to_dict()
    assert d["evaluation"]["untracked"] == ["E-lr+10-pitch5"]
    assert d["verdict"]["status"] == "ok"


def test_reference_achieved():
    s = simulate_session(DAILY, "polaris-like", seed=18)
    res = TrackingQA(s.poses, s.frames).analyze(reference="achieved").to_dict()
    assert res["reference"] == "achieved"
    p = res["evaluation"]["poses"][0]
    assert p["achieved"] == pytest.approx(dict(zip(AXES, s.poses.achieved[15], strict=True)))
    no_ach = dataclasses.replace(s.poses, achieved=None)
    with pytest.raises(AnalysisError, match="needs achieved poses"):
        TrackingQA(no_ach, s.frames).analyze(reference="achieved")


def test_bad_options_are_refused():
    s = simulate_session(DAILY, "polaris-like", seed=19)
    with pytest.raises(AnalysisError, match="unknown method"):
        TrackingQA(s.poses, s.frames).analyze(method="magic")
    with pytest.raises(AnalysisError, match="unknown tolerance profile"):
        TrackingQA(s.poses, s.frames).analyze(profile="lenient")
    with pytest.raises(AnalysisError, match="min_valid_fraction"):
        TrackingQA(s.poses, s.frames).analyze(min_valid_fraction=1.5)


def test_in_memory_frames_are_checked_too():
    """Sources other than the CSV reader (streams, uploads) get the same one-line refusal."""
    s = simulate_session(DAILY, "polaris-like", seed=20)
    pos = s.frames.position_mm.copy()
    k = int(np.flatnonzero(s.frames.valid)[10])
    pos[k, 1] = np.nan
    with pytest.raises(AnalysisError, match=f"frame {k} .* marked valid but holds NaN"):
        TrackingQA(s.poses, dataclasses.replace(s.frames, position_mm=pos)).analyze()
    t = s.frames.t_s.copy()
    t[5] = t[4]
    with pytest.raises(AnalysisError, match="frame 5: frame times must strictly increase"):
        TrackingQA(s.poses, dataclasses.replace(s.frames, t_s=t)).analyze()


def test_a_calibration_pose_without_valid_frames_is_reported_not_hidden():
    s = simulate_session(DAILY, "polaris-like", seed=21)
    i = s.poses.pose_id.index("CT05")
    valid = s.frames.valid.copy()
    valid[(s.frames.t_s >= s.poses.t_start_s[i]) & (s.frames.t_s <= s.poses.t_end_s[i])] = False
    d = TrackingQA(s.poses, dataclasses.replace(s.frames, valid=valid)).analyze().to_dict()
    entry = {e["pose_id"]: e for e in d["calibration"]["residuals"]["poses"]}["CT05"]
    assert entry["used"] is False and entry["n_frames"] == 0 and entry["lr_mm"] is None
    assert d["calibration"]["n_poses"]["calibration-translation"] == 8
