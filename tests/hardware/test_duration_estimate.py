"""The expected duration shown before a run agrees with a run of the simulated hexapod.

The run is on virtual time (``SimClock``): the durations compared are the session's own
clock, not the test machine's speed.
"""

from __future__ import annotations

import pytest

from app.core.clock import SimClock
from app.core.duration import expected_duration
from app.core.protocols import get_protocol
from app.hardware.phantom import open_phantom
from app.hardware.runner import TrajectoryRunner
from app.hardware.trackers import open_tracker


@pytest.mark.parametrize("name", ["daily-quick", "paper-2016"])
def test_the_estimate_matches_a_simulated_run(name: str) -> None:
    clock = SimClock()
    phantom = open_phantom("sim://?seed=3", clock=clock)
    tracker = open_tracker("sim:polaris-like", phantom=phantom, clock=clock, seed=3)
    try:
        protocol = get_protocol(name)
        result = TrajectoryRunner(phantom, tracker, protocol, clock=clock).run()
    finally:
        tracker.close()
        phantom.close()
    assert result.status == "completed"
    ran_s = result.ended_s - result.started_s
    estimate = expected_duration(protocol)
    # Only the moves are modelled; dwell and settle margins are exact.
    assert ran_s >= estimate.dwell_s + estimate.settle_s
    assert ran_s == pytest.approx(estimate.total_s, rel=0.01)
