"""Adaptive dwell on the real runner: driver + phantom simulator over a socket + sim tracker."""

from __future__ import annotations

from collections import Counter

import pytest

from app.core.clock import SimClock
from app.core.dwell import AdaptiveDwell
from app.core.protocols import Protocol, get_protocol
from app.core.tolerances import CONVENTIONAL
from app.hardware.phantom import open_phantom
from app.hardware.runner import TrajectoryRunner
from app.hardware.trackers import open_tracker
from app.qa import TrackingQA

ADAPTIVE = get_protocol("paper-2016-adaptive")
EVAL_IDS = (
    "E-iso-none", "E-iso-pitch1", "E-si+5-none", "E-lr+10-pitch5", "E-lr-10-roll5",
)  # fmt: skip
SMALL = Protocol(
    name="adaptive-small",
    poses=tuple(p for p in ADAPTIVE.poses if p.phase != "evaluation" or p.pose_id in EVAL_IDS),
    adaptive_dwell=AdaptiveDwell(),
)


def run(protocol: Protocol, preset: str, seed: int = 5, **kw):
    clock = SimClock()
    phantom = open_phantom(f"sim://?seed={seed}", clock=clock)
    try:
        tracker = open_tracker(f"sim:{preset}", phantom=phantom, clock=clock, seed=seed)
        res = TrajectoryRunner(phantom, tracker, protocol, clock=clock, **kw).run()
    finally:
        phantom.close()
    assert res.status == "completed", res.reason
    return res


def test_ir_dwells_end_at_the_target() -> None:
    res = run(SMALL, "polaris-like")
    ends = res.poses.extra["dwell_end"]
    assert set(ends) == {"target"}
    dwell = res.poses.t_end_s - res.poses.t_start_s
    policy = SMALL.adaptive_dwell
    assert policy is not None
    assert dwell.min() >= policy.min_dwell_s and dwell.max() < policy.max_dwell_s / 3
    doc = TrackingQA(res.poses, res.frames).analyze(profile="srs").to_dict()
    assert {p["dwell_end"] for p in doc["evaluation"]["poses"]} == {"target"}
    assert doc["verdict"]["status"] == "ok" and not doc["timing"]["applied"]


def test_surface_dwells_end_at_the_maximum_or_lost_tracking() -> None:
    res = run(SMALL, "hd-surface-like")
    ends = dict(zip(res.poses.pose_id, res.poses.extra["dwell_end"], strict=True))
    lost = {k for k, v in ends.items() if v == "lost_tracking"}
    assert lost == {"E-lr+10-pitch5", "E-lr-10-roll5"}  # beyond the HD preset's tilt limit
    assert Counter(ends.values())["max_dwell"] == len(SMALL) - 2
    doc = TrackingQA(res.poses, res.frames).analyze(profile="srs").to_dict()
    assert set(doc["evaluation"]["untracked"]) == lost
    by_id = {p["pose_id"]: p for p in doc["evaluation"]["poses"]}
    assert by_id["E-lr+10-pitch5"]["dwell_end"] == "lost_tracking"
    assert by_id["E-iso-none"]["dwell_end"] == "max_dwell"


def test_the_targets_come_from_the_profile_given() -> None:
    # the conventional profile's tolerances are twice srs', and so are its targets; looser
    # targets end the dwells sooner
    targets = AdaptiveDwell().targets(
        CONVENTIONAL.translation_tolerance_mm, CONVENTIONAL.rotation_tolerance_deg
    )
    assert targets == (0.025, 0.0125)
    res = run(SMALL, "polaris-like", dwell_targets=(0.05, 0.05))
    fast = res.poses.t_end_s - res.poses.t_start_s
    slow = run(SMALL, "polaris-like").poses
    assert fast.mean() < (slow.t_end_s - slow.t_start_s).mean()


def test_a_fixed_protocol_records_fixed_dwells() -> None:
    fixed = Protocol(name="fixed-small", poses=SMALL.poses, dwell_s=3.0)
    res = run(fixed, "polaris-like")
    assert set(res.poses.extra["dwell_end"]) == {"fixed"}
    dwell = res.poses.t_end_s - res.poses.t_start_s
    assert dwell == pytest.approx(3.0, abs=1e-6)
    doc = TrackingQA(res.poses, res.frames).analyze(profile="srs").to_dict()
    assert {p["dwell_end"] for p in doc["evaluation"]["poses"]} == {"fixed"}
