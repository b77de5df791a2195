"""Clock offsets, motion in a dwell, availability and lost tracking, on simulated sessions
with a known truth (realistic moves, late clocks, missing rows)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from app.core.protocols import get_protocol
from app.core.simulator import TrackerPreset, drop_frames, simulate_session
from app.core.timing import describe_offset, dwell_motion
from app.qa import AnalysisError, TrackingQA

DAILY = get_protocol("daily-quick")
PAPER = get_protocol("paper-2016")


def clean(**kw) -> TrackerPreset:
    base = dict(
        name="clean",
        kind="ir",
        frame_rate_hz=8.0,
        position_noise_mm=(0.03, 0.03, 0.03),
        rotation_noise_deg=(0.01, 0.01, 0.01),
    )
    return TrackerPreset(**(base | kw))


@pytest.mark.parametrize(
    "protocol, preset, move",
    [
        (DAILY, "polaris-like", "linear"),
        (DAILY, "hd-surface-like", "realistic"),
        (PAPER, "hd-surface-like", "realistic"),
    ],
)
def test_clock_offset_is_found_applied_and_the_verdict_is_the_synchronised_one(
    protocol, preset, move
):
    seed = 31
    sync = simulate_session(protocol, preset, seed=seed, move=move)
    ref = TrackingQA(sync.poses, sync.frames).analyze()
    assert ref.timing["applied"] is False  # a synchronised file is left alone
    assert abs(ref.timing["estimated_offset_s"]) < 0.05
    for late_s in (0.2, 0.7, 2.0, -1.3):
        s = simulate_session(protocol, preset, seed=seed, move=move, clock_offset_s=late_s)
        res = TrackingQA(s.poses, s.frames).analyze()
        t = res.timing
        assert t["reliable"] is True and t["applied"] is True, late_s
        assert t["time_offset_s"] == pytest.approx(-late_s, abs=0.05), late_s
        assert res.verdict.status == ref.verdict.status, late_s
        codes = [w["code"] for w in res.warnings]
        assert "clock_offset_applied" in codes
        msg = next(w["message"] for w in res.warnings if w["code"] == "clock_offset_applied")
        assert describe_offset(t["time_offset_s"]).split(" s ")[0][:-2] in msg
    # The raw frames are never touched.
    assert s.frames.t_s[0] == pytest.approx(-1.3)


def test_describe_offset_names_the_clock():
    assert describe_offset(-1.0) == "the frames look 1 s late"
    assert describe_offset(0.25) == "the frames look 0.25 s early"


def test_an_unreliable_offset_is_never_applied():
    """A tracker reporting garbage while the phantom moves, with constant-duration moves:
    the correlation has two near-equal peaks, so the estimate (about +18 s here) is
    unreliable, and applying it would wreck a synchronised session."""
    s = simulate_session(PAPER, "polaris-like", seed=5, while_moving="garbage")
    res = TrackingQA(s.poses, s.frames).analyze()
    t = res.timing
    assert t["reliable"] is False and t["applied"] is False and t["time_offset_s"] == 0.0
    assert abs(t["estimated_offset_s"]) > 5  # the false peak it did not apply
    assert t["second_correlation"] > 0.95 * t["correlation"]
    w = [w for w in res.warnings if w["code"] == "clock_offset_unreliable"]
    assert len(w) == 1 and "not applied" in w[0]["message"]
    assert res.verdict.status == "ok"
    assert res.to_dict()["time_offset_s"] == 0.0


def test_motion_in_a_dwell_is_flagged():
    """Frames 1.6 s late with moves of 2 s and a 1 s settle margin: the first 0.6 s of each
    window still sees the move. Given offset 0 (so nothing corrects it), every pose whose
    step was large enough is flagged, and none is when the clocks agree."""
    s = simulate_session(DAILY, clean(), seed=3, clock_offset_s=1.6, phantom_error=False)
    m = dwell_motion(s.poses, s.frames)
    assert m.moving.sum() >= 0.8 * len(s.poses)
    res = TrackingQA(s.poses, s.frames).analyze(time_offset_s=0.0)
    flagged = {w["pose_id"] for w in res.warnings if w["code"] == "dwell_motion"}
    assert len(flagged) == int(m.moving.sum())
    assert all(p["motion"] for p in res.to_dict()["evaluation"]["poses"] if p["pose_id"] in flagged)
    sync = simulate_session(DAILY, clean(), seed=3, phantom_error=False)
    assert not dwell_motion(sync.poses, sync.frames).moving.any()
    # With the default (estimated) offset the same file is corrected and clean.
    auto = TrackingQA(s.poses, s.frames).analyze()
    assert not [w for w in auto.warnings if w["code"] == "dwell_motion"]


def test_a_failed_calibration_names_the_clock_not_handedness():
    """Frames 20 s late, offset forced to 0: the calibration cannot fit, and the message
    says the windows show motion and the clocks disagree."""
    s = simulate_session(DAILY, clean(), seed=4, clock_offset_s=20.0, move="realistic")
    with pytest.raises(AnalysisError) as ei:
        TrackingQA(s.poses, s.frames).analyze(time_offset_s=0.0)
    assert "not on the same clock" in ei.value.message
    # Estimated, the offset is found and the session passes.
    res = TrackingQA(s.poses, s.frames).analyze()
    assert res.timing["applied"] and res.timing["time_offset_s"] == pytest.approx(-20, abs=0.05)


# ----------------------------------------------------------------------------- availability


def _rows_in(s, pose_id):
    i = s.poses.pose_id.index(pose_id)
    return (s.frames.t_s >= s.poses.t_start_s[i]) & (s.frames.t_s <= s.poses.t_end_s[i])


def test_missing_rows_lower_availability_and_are_reported_as_dropout():
    """114 of the 120 rows of one window deleted from the file: still measurable, but the
    availability (valid / frame rate × dwell) is 0.05, not the 1.00 of the rows present."""
    s = simulate_session(PAPER, clean(), seed=8)
    inside = np.flatnonzero(_rows_in(s, "E-si+5-none"))
    drop = np.zeros(len(s.frames), dtype=bool)
    drop[inside[6:]] = True
    n_kept = 6
    res = TrackingQA(s.poses, drop_frames(s.frames, drop)).analyze()
    p = {q["pose_id"]: q for q in res.to_dict()["evaluation"]["poses"]}["E-si+5-none"]
    assert p["n_frames"] == n_kept and p["valid_fraction"] == 1.0
    assert p["n_expected"] == 120 and p["availability"] == pytest.approx(n_kept / 120)
    assert p["tracked"] is False and "no valid frame for" in p["lost_reason"]
    # the kept rows are at the start: the rest of the window is a sustained gap → lost
    assert res.verdict.status == "action"
    # Spread over the window instead, the same 6 frames are dropout, not lost tracking.
    drop = np.zeros(len(s.frames), dtype=bool)
    keep = inside[:: len(inside) // 6][:6]
    drop[np.setdiff1d(inside, keep)] = True
    res = TrackingQA(s.poses, drop_frames(s.frames, drop)).analyze()
    p = {q["pose_id"]: q for q in res.to_dict()["evaluation"]["poses"]}["E-si+5-none"]
    assert p["tracked"] is True and p["availability"] == pytest.approx(6 / 120)
    assert res.verdict.status == "tolerance"
    assert [r["kind"] for r in res.verdict.reasons] == ["dropout"]
    assert (
        "dropout: availability 0.05 (6 of 120 expected frames) < 0.5"
        in (res.verdict.reasons[0]["message"])
    )
    assert [w["pose_id"] for w in res.warnings if w["code"] == "dropout"] == ["E-si+5-none"]


def test_an_empty_window_outside_the_workspace_does_not_fail_the_session():
    s = simulate_session(PAPER, clean(), seed=9)
    res = TrackingQA(s.poses, drop_frames(s.frames, _rows_in(s, "E-ap-10-yaw5"))).analyze()
    assert res.evaluation.untracked == ["E-ap-10-yaw5"] and res.verdict.status == "ok"
    assert {w["code"] for w in res.warnings} == {"lost_tracking"}


def test_random_dropout_gives_no_chance_false_alarms():
    """1 fps × 15 s with 10 % dropout used to read 'lost tracking' with probability ~0.8;
    8 fps with 25 % dropout lost 82 of 91 poses. Now neither is lost nor dropout."""
    slow = clean(frame_rate_hz=1.0, dropout_fraction=0.10)
    for seed in range(5):
        s = simulate_session(PAPER, slow, seed=seed)
        ev = TrackingQA(s.poses, s.frames).analyze(time_offset_s=0.0).evaluation
        assert ev.tracked.all() and (ev.availability >= 0.5).all()
    s = simulate_session(PAPER, clean(dropout_fraction=0.25), seed=1)
    res = TrackingQA(s.poses, s.frames).analyze()
    assert res.evaluation.tracked.all()
    np.testing.assert_allclose(res.evaluation.availability.mean(), 0.75, atol=0.02)
    assert res.verdict.status == "ok" and res.warnings == []


def test_a_sustained_gap_is_lost_tracking():
    s = simulate_session(DAILY, clean(), seed=10)
    inside = np.flatnonzero(_rows_in(s, "E-iso-none"))
    valid = s.frames.valid.copy()
    valid[inside[: int(0.6 * len(inside))]] = False  # 60 % of the dwell without a frame
    res = TrackingQA(s.poses, dataclasses.replace(s.frames, valid=valid)).analyze()
    p = {q["pose_id"]: q for q in res.to_dict()["evaluation"]["poses"]}["E-iso-none"]
    assert p["tracked"] is False and p["max_gap_s"] == pytest.approx(0.6 * 5, abs=0.3)
    assert res.verdict.status == "action"
    assert "lost tracking (no valid frame for" in res.verdict.reasons[0]["message"]
