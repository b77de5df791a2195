"""``/api/v1/devices``: the tracking systems under QA."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request

from app.api.deps import DbSession, Physicist, Viewer
from app.api.openapi import errors
from app.api.routes.items import add_item_routes
from app.api.schemas import (
    DeviceIn,
    DeviceOut,
    DevicePatch,
    Id,
    Limit,
    Offset,
    Page,
    SafeText,
)
from app.api.validation import check_axis_mapping, check_tracker_source
from app.core.vocab import DeviceKind
from app.storage import repository as repo
from app.storage.models import Device


def _tracker_rules(request: Request) -> tuple[tuple[str, ...], str]:
    """The hosts ``ndi://`` trackers may reach and where their ROM files are."""
    settings = request.app.state.settings
    return tuple(settings.tracker_hosts), settings.ndi_rom_dir


router = APIRouter(prefix="/devices", tags=["devices"])


@router.get("", response_model=Page[DeviceOut], summary="List devices")
def list_devices(
    db: DbSession,
    _: Viewer,
    room: Annotated[SafeText | None, Query(max_length=100)] = None,
    kind: DeviceKind | None = None,
    active: bool | None = None,
    limit: Limit = 100,
    offset: Offset = 0,
) -> repo.Page:
    return repo.list_devices(db, room=room, kind=kind, active=active, limit=limit, offset=offset)


@router.post(
    "",
    response_model=DeviceOut,
    status_code=201,
    responses=errors(409),
    summary="Register a device",
)
def create_device(body: DeviceIn, db: DbSession, user: Physicist, request: Request) -> Device:
    """The tracker source and the axis mapping are checked here, with messages in words
    (``invalid_tracker_source``, ``invalid_axis_mapping``)."""
    check_tracker_source(body.tracker_source, *_tracker_rules(request))
    check_axis_mapping(body.axis_mapping, body.kind)
    repo.check_device_defaults(db, body.model_dump())
    dev = repo.create_item(db, Device, body.model_dump(), user_id=user.id)
    db.commit()
    return dev


@router.patch(
    "/{device_id}", responses=errors(409), response_model=DeviceOut, summary="Change a device"
)
def update_device(
    device_id: Id, body: DevicePatch, db: DbSession, user: Physicist, request: Request
) -> Device:
    dev = repo.get(db, Device, device_id)
    changes: dict[str, Any] = body.model_dump(exclude_unset=True)
    repo.check_device_defaults(db, changes)
    if "tracker_source" in changes:
        check_tracker_source(changes["tracker_source"], *_tracker_rules(request))
    if "axis_mapping" in changes or "kind" in changes:
        mapping = changes.get("axis_mapping", dev.axis_mapping)
        check_axis_mapping(mapping, changes.get("kind", dev.kind))
    repo.update_item(db, dev, changes, user_id=user.id)
    db.commit()
    return dev


add_item_routes(router, Device, DeviceOut, noun="device", used_by="sessions were recorded on")
