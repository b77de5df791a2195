"""Tracker sources: ``sim:<preset>``, ``igtl://host:port/DeviceName``, ``ndi://host:port?rom=…``
(or ``ndi:/dev/ttyUSB0?rom=…``) and ``push:``.

``open_tracker(spec, phantom=None, clock=None, seed=None, *, push_hub=None, device_id=None)``
picks the source by its spec.
"""

from __future__ import annotations

import os
from collections.abc import Collection
from pathlib import Path
from typing import TYPE_CHECKING

from app.core.clock import Clock
from app.hardware.trackers.base import TrackerError, TrackerSource

if TYPE_CHECKING:
    from app.hardware.trackers.push import PushHub

__all__ = [
    "TrackerError",
    "TrackerSource",
    "is_simulated_tracker",
    "open_tracker",
    "tracker_hosts_from_environment",
]


#: The hosts a network tracker (``ndi://``) may be on, comma separated, as
#: ``TRACKQA_PHANTOM_HOSTS`` is for phantoms (empty by default: none).
ENV_TRACKER_HOSTS = "TRACKQA_TRACKER_HOSTS"


def tracker_hosts_from_environment() -> tuple[str, ...]:
    from app.hardware.phantom.urls import parse_host_list

    return parse_host_list(os.environ.get(ENV_TRACKER_HOSTS, ""))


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
    allowed_hosts: Collection[str] | None = None,
    rom_dir: Path | None = None,
) -> TrackerSource:
    """Open a tracker source.

    ``sim:polaris-like`` simulates a tracker watching ``phantom`` (its true motion when it
    is the simulated phantom); ``igtl://host:port/Device`` reads OpenIGTLink TRANSFORM
    messages; ``ndi://host:port?rom=tool.rom`` or ``ndi:/dev/ttyUSB0?rom=tool.rom`` talks to
    an NDI Polaris (``allowed_hosts``: the hosts a network tracker may be on, by default
    ``TRACKQA_TRACKER_HOSTS``; ``rom_dir``: where the ROM files are, by default
    ``TRACKQA_NDI_ROM_DIR`` or the working directory); ``push:`` (or ``push:<anything>``)
    reads the frames posted over HTTP for ``device_id`` from ``push_hub``. Frames are
    stamped on ``clock``.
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
    if spec.startswith("ndi:"):
        from app.hardware.trackers.ndi import NDISource, parse_ndi_url

        if allowed_hosts is None:
            allowed_hosts = tracker_hosts_from_environment()
        return NDISource(parse_ndi_url(spec, allowed_hosts), clock=clock, rom_dir=rom_dir)
    if spec.startswith("push:"):
        from app.hardware.trackers.push import PushSource

        if push_hub is None or device_id is None:
            raise TrackerError(
                f"tracker spec {spec!r} records frames pushed to the service; it needs the "
                "service's push hub and the device id (run it as a session of the service)"
            )
        return PushSource(push_hub, device_id, clock=clock)
    raise TrackerError(
        f"unknown tracker source {spec[:80]!r}: expected sim:<preset>, igtl://host:port/Device, "
        "ndi://host:port?rom=tool.rom or push:"
    )
