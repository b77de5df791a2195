"""Checks of what an admin types in, answered in words a physicist reads, not field names.

* a device's tracker source: ``sim:<preset>``, ``igtl://host:port/DeviceName``,
  ``ndi://host:port?rom=…`` (a listed host) or ``push:``, checked without opening anything;
* a device's axis mapping, against the axes its kind reports in (surface imaging: LAT,
  LNG, VRT; an IR tracker or a generic CSV: X, Y, Z);
* a protocol's poses, against the strut stroke of a phantom (app/core/kinematics.py).
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Any

import numpy as np

from app.api.errors import ApiError
from app.core.kinematics import PhantomGeometry, PhantomLimitError, check_reachable
from app.core.protocols import Protocol, ProtocolError
from app.core.simulator import TRACKER_PRESETS
from app.hardware.trackers.base import TrackerError
from app.importers import alignrt, generic
from app.importers.mapping import MappingError, parse_mapping

_SOURCE_HELP = (
    "use sim:polaris-like (a simulated tracker), igtl://host:18944/ToolToTracker "
    "(an OpenIGTLink server such as PLUS), ndi://host:8765?rom=tool.rom or "
    "ndi:/dev/ttyUSB0?rom=tool.rom (an NDI Polaris) or push: (frames sent to the service "
    "over HTTP)"
)


def check_tracker_source(
    spec: str | None, allowed_hosts: Collection[str] = (), rom_dir: str | None = None
) -> None:
    """422 ``invalid_tracker_source`` unless ``spec`` names a tracker source trackqa opens.

    An ``ndi://`` tracker's host must be in ``allowed_hosts`` (``TRACKQA_TRACKER_HOSTS``)
    and its ROM files in ``rom_dir`` (when given), as the service will open them."""
    if spec is None:
        return
    if spec.startswith("ndi:"):
        from pathlib import Path

        from app.hardware.trackers.ndi import parse_ndi_url, read_rom

        try:
            parsed = parse_ndi_url(spec, allowed_hosts)  # parses only; opens nothing
            if rom_dir is not None:
                for name in parsed.roms:
                    read_rom(Path(rom_dir), name)
        except TrackerError as exc:
            raise ApiError(422, f"Tracker source: {exc}", "invalid_tracker_source") from None
        return
    if spec.startswith("sim:"):
        preset = spec[len("sim:") :]
        if preset in TRACKER_PRESETS:
            return
        known = ", ".join(f"sim:{p}" for p in TRACKER_PRESETS)
        raise ApiError(
            422,
            f"Tracker source: there is no simulated tracker called {preset!r}; "
            f"the simulated trackers are {known}.",
            "invalid_tracker_source",
        )
    if spec.startswith("igtl://"):
        from app.hardware.trackers.igtl import IGTLSource

        try:
            IGTLSource.from_url(spec)  # parses only; nothing connects before start()
        except TrackerError as exc:
            raise ApiError(422, f"Tracker source: {exc}", "invalid_tracker_source") from None
        return
    if spec.startswith("push:"):
        return
    raise ApiError(
        422,
        f"Tracker source: trackqa cannot read from {spec[:80]!r}; {_SOURCE_HELP}.",
        "invalid_tracker_source",
    )


def _mapping_spec(value: dict[str, Any]) -> str | dict[str, str]:
    spec = value.get("spec")
    if "spec" in value:
        if not isinstance(spec, str) or len(value) != 1:
            raise ApiError(
                422,
                "Axis mapping: write it as text such as x=-LAT,y=LNG,z=VRT.",
                "invalid_axis_mapping",
            )
        return spec
    if not all(isinstance(v, str) for v in value.values()):
        raise ApiError(
            422,
            "Axis mapping: each of x, y and z maps to a device axis name, such as -LAT.",
            "invalid_axis_mapping",
        )
    return {str(k): str(v) for k, v in value.items()}


def check_axis_mapping(value: dict[str, Any] | None, kind: str) -> None:
    """422 ``invalid_axis_mapping`` unless the mapping is a signed permutation of the axes
    that a device of ``kind`` reports in (surface: LAT/LNG/VRT, IR: X/Y/Z; either set is
    accepted, since a device may be imported in another format)."""
    if value is None:
        return
    spec = _mapping_spec(value)
    first, second = (
        (alignrt.DEVICE_AXES, generic.DEVICE_AXES)
        if kind == "surface"
        else (generic.DEVICE_AXES, alignrt.DEVICE_AXES)
    )
    try:
        parse_mapping(spec, first)
        return
    except MappingError as exc:
        problem = str(exc)
    try:
        parse_mapping(spec, second)
        return
    except MappingError:
        pass
    raise ApiError(422, f"Axis mapping: {problem[:300]}", "invalid_axis_mapping")


def check_protocol_reach(
    definition: dict[str, Any], geometry: dict[str, Any] | None, phantom_name: str
) -> None:
    """422 ``out_of_reach`` naming the first pose the phantom's struts cannot reach."""
    try:
        protocol = Protocol.from_dict({**definition, "version": 1})
        geom = PhantomGeometry.from_dict(geometry) if geometry else PhantomGeometry()
    except (ProtocolError, ValueError, TypeError) as exc:
        raise ApiError(422, f"invalid protocol: {exc}", "validation_error") from None
    poses = np.array([p.vector for p in protocol.poses], dtype=float)
    try:
        check_reachable(geom, poses, [p.pose_id for p in protocol.poses])
    except PhantomLimitError as exc:
        raise ApiError(
            422, f"phantom {phantom_name!r} cannot reach this protocol: {exc}", "out_of_reach"
        ) from None
