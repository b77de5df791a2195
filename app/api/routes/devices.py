"""``/api/v1/devices``: the tracking systems under QA."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Response
from sqlalchemy import select

from app.api.deps import DbSession, Physicist, Viewer
from app.api.errors import ApiError
from app.api.openapi import errors
from app.api.routes._crud import (
    MAX_LIMIT,
    commit_or_409,
    delete_row,
    get_or_404,
    paginate,
    patch_row,
)
from app.api.schemas import (
    DeviceIn,
    DeviceKind,
    DeviceOut,
    DevicePatch,
    Id,
    Offset,
    Page,
    SafeText,
)
from app.storage.audit import audit
from app.storage.models import Device, Phantom, ProfileVersion, ProtocolVersion

router = APIRouter(prefix="/devices", tags=["devices"])


def check_defaults(db: DbSession, values: dict[str, Any]) -> None:
    """The run-form defaults must name a phantom, protocol and profile that exist (422)."""
    pid = values.get("default_phantom_id")
    if pid is not None and db.get(Phantom, pid) is None:
        raise ApiError(422, f"default_phantom_id: phantom {pid} does not exist",
                       "validation_error")  # fmt: skip
    for key, model, what in (("default_protocol_name", ProtocolVersion, "protocol"),
                             ("default_profile_name", ProfileVersion, "profile")):  # fmt: skip
        name = values.get(key)
        if name is not None and db.scalar(select(model.id).where(model.name == name)) is None:
            raise ApiError(422, f"{key}: unknown {what} {name!r}", "validation_error")


@router.get("", response_model=Page[DeviceOut], summary="List devices")
def list_devices(
    db: DbSession,
    _: Viewer,
    room: Annotated[SafeText | None, Query(max_length=100)] = None,
    kind: DeviceKind | None = None,
    active: bool | None = None,
    limit: int = Query(default=100, ge=1, le=MAX_LIMIT),
    offset: Offset = 0,
) -> dict[str, Any]:
    q = select(Device).order_by(Device.name, Device.id)
    if room is not None:
        q = q.where(Device.room == room)
    if kind is not None:
        q = q.where(Device.kind == kind)
    if active is not None:
        q = q.where(Device.active == active)
    return paginate(db, q, limit, offset)


@router.post(
    "",
    response_model=DeviceOut,
    status_code=201,
    responses=errors(409),
    summary="Register a device",
)
def create_device(body: DeviceIn, db: DbSession, user: Physicist) -> Device:
    check_defaults(db, body.model_dump())
    dev = Device(**body.model_dump())
    db.add(dev)
    commit_or_409(db, f"device {body.name!r}")
    audit(db, "device.create", "device", dev.id, user_id=user.id, detail={"name": dev.name})
    db.commit()
    return dev


@router.get("/{device_id}", response_model=DeviceOut, summary="One device")
def get_device(device_id: Id, db: DbSession, _: Viewer) -> Device:
    return get_or_404(db, Device, device_id, "device")


@router.patch(
    "/{device_id}", responses=errors(409), response_model=DeviceOut, summary="Change a device"
)
def update_device(device_id: Id, body: DevicePatch, db: DbSession, user: Physicist) -> Device:
    dev = get_or_404(db, Device, device_id, "device")
    check_defaults(db, body.model_dump(exclude_unset=True))
    patch_row(db, user, dev, body, "device")
    return dev


@router.delete(
    "/{device_id}",
    status_code=204,
    responses=errors(409),
    summary="Delete a device without sessions",
)
def delete_device(device_id: Id, db: DbSession, user: Physicist) -> Response:
    dev = get_or_404(db, Device, device_id, "device")
    return delete_row(db, user, dev, "device")
