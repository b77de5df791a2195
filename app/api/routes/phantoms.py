"""``/api/v1/phantoms``: the motion phantoms that sessions run on."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Query, Request, Response
from sqlalchemy import select, update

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
from app.api.schemas import Id, Offset, Page, PhantomIn, PhantomOut, PhantomPatch
from app.storage.audit import audit
from app.storage.models import Device, Phantom

router = APIRouter(prefix="/phantoms", tags=["phantoms"])


@router.get("", response_model=Page[PhantomOut], summary="List phantoms")
def list_phantoms(
    db: DbSession,
    _: Viewer,
    active: bool | None = None,
    limit: int = Query(default=100, ge=1, le=MAX_LIMIT),
    offset: Offset = 0,
) -> dict[str, Any]:
    q = select(Phantom).order_by(Phantom.name, Phantom.id)
    if active is not None:
        q = q.where(Phantom.active == active)
    return paginate(db, q, limit, offset)


def check_port_url(request: Request, url: str, what: str = "port_url") -> None:
    """422 unless the service may open ``url`` (app/hardware/phantom/urls.py says which)."""
    from app.hardware.phantom.urls import PhantomUrlError, check_phantom_url

    try:
        check_phantom_url(url, request.app.state.settings.phantom_hosts)
    except PhantomUrlError as exc:
        raise ApiError(422, f"{what}: {exc}", "invalid_port_url") from None


@router.post(
    "",
    response_model=PhantomOut,
    status_code=201,
    responses=errors(409),
    summary="Register a phantom",
)
def create_phantom(body: PhantomIn, request: Request, db: DbSession, user: Physicist) -> Phantom:
    """``port_url`` is ``sim://``, a local serial device (``/dev/tty*``,
    ``/dev/serial/by-id/*``, ``COMn``), or ``socket://HOST:PORT`` / ``rfc2217://HOST:PORT``
    to a host in ``TRACKQA_PHANTOM_HOSTS``; anything else is refused with 422."""
    check_port_url(request, body.port_url)
    ph = Phantom(**body.model_dump())
    db.add(ph)
    commit_or_409(db, f"phantom {body.name!r}")
    audit(db, "phantom.create", "phantom", ph.id, user_id=user.id, detail={"name": ph.name})
    db.commit()
    return ph


@router.get("/{phantom_id}", response_model=PhantomOut, summary="One phantom")
def get_phantom(phantom_id: Id, db: DbSession, _: Viewer) -> Phantom:
    return get_or_404(db, Phantom, phantom_id, "phantom")


@router.patch(
    "/{phantom_id}", responses=errors(409), response_model=PhantomOut, summary="Change a phantom"
)
def update_phantom(
    phantom_id: Id, body: PhantomPatch, request: Request, db: DbSession, user: Physicist
) -> Phantom:
    ph = get_or_404(db, Phantom, phantom_id, "phantom")
    if body.port_url is not None:
        check_port_url(request, body.port_url)
    patch_row(db, user, ph, body, "phantom")
    return ph


@router.delete(
    "/{phantom_id}",
    status_code=204,
    responses=errors(409),
    summary="Delete a phantom without sessions",
)
def delete_phantom(phantom_id: Id, db: DbSession, user: Physicist) -> Response:
    ph = get_or_404(db, Phantom, phantom_id, "phantom")
    # No foreign key holds a device's default phantom (migration 0007): clear it here.
    db.execute(
        update(Device)
        .where(Device.default_phantom_id == phantom_id)
        .values(default_phantom_id=None)
    )
    return delete_row(db, user, ph, "phantom")
