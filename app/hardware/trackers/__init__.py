"""Tracker sources: ``sim:<preset>``, ``igtl://host:port/DeviceName`` and ``push:``.

``open_tracker(spec, phantom=None, clock=None, seed=None, *, push_hub=None, device_id=None)``
picks the source by its spec.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from app.core.clock import Clock
from app.hardware.trackers.base import TrackerError, TrackerSource

if TYPE_CHECKING:
    from app.hardware.trackers.push import PushHub

__all__ = ["TrackerError", "TrackerSource", "is_simulated_tracker", "open_tracker"]


def is_simulated_tracker(spec: str) -> bool:
    return spec.startswith("sim:")


def open_tracker(
    spec: str,
    phantom: object | None = None,
    clock: Clock | None = None,
    seed: int | None = None,
    *,
    push_hub: PushHub | None = None,
    device_id: int | None = None,
) -> TrackerSource:
    """Open a tracker source.

    ``sim:polaris-like`` simulates a tracker watching ``phantom`` (its true motion when it
    is the simulated phantom); ``igtl://host:port/Device`` reads OpenIGTLink TRANSFORM
    messages; ``push:`` (or ``push:<anything>``) reads the frames posted over HTTP for
    ``device_id`` from ``push_hub``. Frames are stamped on ``clock``.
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
    if spec.startswith("push:"):
        from app.hardware.trackers.push import PushSource

        if push_hub is None or device_id is None:
            raise TrackerError(
                f"tracker spec {spec!r} records frames pushed to the service; it needs the "
                "service's push hub and the device id (run it as a session of the service)"
            )
        return PushSource(push_hub, device_id, clock=clock)
    raise TrackerError(
        f"unknown tracker source {spec!r}: expected sim:<preset>, igtl://host:port/Device or push:"
    )
