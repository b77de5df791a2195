"""Shared code of the catalogue routers: lookups, pagination, commits that map to 409s."""

from __future__ import annotations

from typing import Any, TypeVar

from sqlalchemy import Select, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.api.errors import ApiError, not_found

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
