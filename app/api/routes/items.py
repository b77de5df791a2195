"""The routes a device and a phantom share: read one, and delete one that nothing uses.

Both are catalogue rows (:mod:`app.storage.repository.catalogue`) that sessions refer to,
so their ``GET /{id}`` and ``DELETE /{id}`` are the same code, declared here once per
router.

No ``from __future__ import annotations`` here: FastAPI reads the handlers' annotations
at run time, and the path parameter's type is made inside :func:`add_item_routes`.
"""

from typing import Annotated, Any

from fastapi import APIRouter, Path, Response
from pydantic import BaseModel

from app.api.deps import DbSession, Physicist, Viewer
from app.api.openapi import errors
from app.api.schemas import Id
from app.storage import repository as repo
from app.storage.models import Device, Phantom


def add_item_routes(
    router: APIRouter,
    model: type[Device] | type[Phantom],
    out: type[BaseModel],
    *,
    noun: str,
    used_by: str,
) -> None:
    """``GET`` and ``DELETE`` of ``/{<noun>_id}`` on ``router``, named ``get_<noun>`` and
    ``delete_<noun>`` as if written out. ``used_by`` completes "a <noun> that ... is kept"."""
    param = f"{noun}_id"
    ItemId = Annotated[Id, Path(alias=param, title=param.replace("_", " ").title())]

    @router.get(f"/{{{param}}}", response_model=out, summary=f"One {noun}", name=f"get_{noun}")
    def get_item(item_id: ItemId, db: DbSession, _: Viewer) -> Any:
        return repo.get(db, model, item_id)

    @router.delete(
        f"/{{{param}}}",
        status_code=204,
        responses=errors(s409=f"Sessions refer to the {noun}: deactivate it instead"),
        summary=f"Delete a {noun} without sessions",
        name=f"delete_{noun}",
        description=f"A {noun} that {used_by} is kept for their records: 409 ``conflict``,\n"
        'deactivate it instead (``PATCH {"active": false}``).',
    )
    def delete_item(item_id: ItemId, db: DbSession, user: Physicist) -> Response:
        repo.delete_item(db, repo.get(db, model, item_id), user_id=user.id)
        db.commit()
        return Response(status_code=204)
