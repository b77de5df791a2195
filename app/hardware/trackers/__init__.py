"""Tracker sources: ``sim:<preset>`` and ``igtl://host:port/DeviceName``.

``open_tracker(spec, phantom=None, clock=None, seed=None)`` picks the source by its spec.
"""

from __future__ import annotations

from app.core.clock import Clock
from app.hardware.trackers.base import TrackerError, TrackerSource

__all__ = ["TrackerError", "TrackerSource", "is_simulated_tracker", "open_tracker"]


def is_simulated_tracker(spec: str) -> bool:
    return spec.startswith("sim:")


def open_tracker(
    spec: str,
    phantom: object | None = None,
    clock: Clock | None = None,
    seed: int | None = None,
) -> TrackerSource:
    """Open a tracker source.

    ``sim:polaris-like`` simulates a tracker watching ``phantom`` (its true motion when it
    is the simulated phantom); ``igtl://host:port/Device`` reads OpenIGTLink TRANSFORM
    messages. Frames are stamped on ``clock``.
    """
    if spec.startswith("sim:"):
        from app.hardware.trackers.sim import SimTrackerSource

        preset = spec[len("sim:") :]
        if not preset:
            raise TrackerError("tracker spec 'sim:' needs a preset, e.g. sim:polaris-like")
        return SimTrackerSource(preset, phantom=phantom, clock=clock, seed=seed)
    if spec.startswith("igtl://"):
        from app.hardware.trackers.igtl import IGTLSource

        return IGTLSource.from_url(spec, clock=clock)
    raise TrackerError(
        f"unknown tracker source {spec!r}: expected sim:<preset> or igtl://host:port/Device"
    )
