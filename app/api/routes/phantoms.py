"""``/api/v1/phantoms``: the motion phantoms that sessions run on."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from app.api.deps import DbSession, Physicist, Viewer
from app.api.errors import ApiError
from app.api.openapi import errors
from app.api.routes.items import add_item_routes
from app.api.schemas import Id, Limit, Offset, Page, PhantomIn, PhantomOut, PhantomPatch
from app.storage import repository as repo
from app.storage.models import Phantom

router = APIRouter(prefix="/phantoms", tags=["phantoms"])


@router.get("", response_model=Page[PhantomOut], summary="List phantoms")
def list_phantoms(
    db: DbSession,
    _: Viewer,
    active: bool | None = None,
    limit: Limit = 100,
    offset: Offset = 0,
) -> repo.Page:
    return repo.list_phantoms(db, active=active, limit=limit, offset=offset)


def check_port_url(request: Request, url: str, what: str = "port_url") -> None:
    """422 unless the service may open ``url`` (app/hardware/phantom/urls.py says which)."""
    from app.hardware.phantom.urls import PhantomUrlError, check_phantom_url

    try:
        check_phantom_url(url, request.app.state.settings.phantom_hosts)
    except PhantomUrlError as exc:
        raise ApiError(422, f"{what}: {exc}", "invalid_port_url") from None


def _check_geometry(geometry: dict[str, Any] | None) -> None:
    if geometry is None:
        return
    from app.core.kinematics import PhantomGeometry

    try:
        PhantomGeometry.from_dict(geometry)
    except (ValueError, TypeError) as exc:
        raise ApiError(422, f"Phantom geometry: {exc}", "invalid_geometry") from None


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
    _check_geometry(body.geometry)
    ph = repo.create_item(db, Phantom, body.model_dump(), user_id=user.id)
    db.commit()
    return ph


@router.patch(
    "/{phantom_id}", responses=errors(409), response_model=PhantomOut, summary="Change a phantom"
)
def update_phantom(
    phantom_id: Id, body: PhantomPatch, request: Request, db: DbSession, user: Physicist
) -> Phantom:
    ph = repo.get(db, Phantom, phantom_id)
    if body.port_url is not None:
        check_port_url(request, body.port_url)
    _check_geometry(body.geometry)
    repo.update_item(db, ph, body.model_dump(exclude_unset=True), user_id=user.id)
    db.commit()
    return ph


add_item_routes(router, Phantom, PhantomOut, noun="phantom", used_by="sessions ran on")
