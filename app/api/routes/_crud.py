"""Shared code of the catalogue routers: lookups, pagination, commits that map to 409s."""

from __future__ import annotations

from typing import Any, TypeVar

from fastapi import Response
from pydantic import BaseModel
from sqlalchemy import Select, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.api.errors import ApiError, not_found
from app.storage.audit import audit
from app.storage.models import User

M = TypeVar("M")
MAX_LIMIT = 500


def get_or_404(db: Session, model: type[M], ident: int, what: str) -> M:
    obj = db.get(model, ident)
    if obj is None:
        raise not_found(what, ident)
    return obj


def paginate(db: Session, query: Select[Any], limit: int, offset: int) -> dict[str, Any]:
    total = db.scalar(select(func.count()).select_from(query.order_by(None).subquery())) or 0
    items = db.scalars(query.limit(limit).offset(offset)).all()
    return {"items": list(items), "total": int(total), "limit": limit, "offset": offset}


def commit_or_409(db: Session, what: str) -> None:
    """Commit; a uniqueness or reference violation becomes a 409 with a readable message."""
    try:
        db.commit()
    except IntegrityError as exc:
        db.rollback()
        text = str(exc.orig).lower()
        if "unique" in text or "duplicate" in text:
            raise ApiError(409, f"{what} with that name already exists", "conflict") from None
        if "foreign key" in text or "restrict" in text:
            raise ApiError(
                409, f"{what} is still referenced by sessions; deactivate it instead", "in_use"
            ) from None
        raise ApiError(409, f"{what} conflicts with existing data", "conflict") from None


def patch_row(db: Session, user: User, row: Any, body: BaseModel, entity: str) -> None:
    """Apply the fields a PATCH body set, audit which ones, and commit."""
    changes = body.model_dump(exclude_unset=True)
    for key, value in changes.items():
        setattr(row, key, value)
    audit(
        db, f"{entity}.update", entity, row.id, user_id=user.id, detail={"changes": sorted(changes)}
    )
    commit_or_409(db, f"{entity} {row.name!r}")


def delete_row(db: Session, user: User, row: Any, entity: str) -> Response:
    """Delete a catalogue row; one still referenced by sessions is refused with a 409."""
    ident, name = row.id, row.name
    db.delete(row)
    audit(db, f"{entity}.delete", entity, ident, user_id=user.id, detail={"name": name})
    commit_or_409(db, f"{entity} {name!r}")
    return Response(status_code=204)
