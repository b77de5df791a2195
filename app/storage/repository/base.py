"""Errors, lookups and pagination shared by the repository's topics, and the audit list."""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.storage.models import (
    AuditEvent,
    Base,
)

if TYPE_CHECKING:
    pass


M = TypeVar("M", bound=Base)


class RepositoryError(Exception):
    """Base of the errors below; ``str(exc)`` is the message for the client."""


class NotFoundError(RepositoryError):
    pass


class ConflictError(RepositoryError):
    #: the API's error code (409)
    code = "conflict"


class InUseError(ConflictError):
    """A device or phantom that records refer to cannot be deleted."""

    code = "in_use"


class InvalidError(RepositoryError, ValueError):
    pass


def find(s: Session, model: type[M], id_: int) -> M | None:
    """The row of ``model`` with primary key ``id_``, or None."""
    return s.get(model, id_)


def get(s: Session, model: type[M], id_: int) -> M:
    """The row of ``model`` with primary key ``id_``, or :class:`NotFoundError`."""
    obj = s.get(model, id_)
    if obj is None:
        name = getattr(model, "__tablename__", model.__name__).rstrip("s").replace("_", " ")
        raise NotFoundError(f"{name} {id_} does not exist")
    return obj


@dataclass
class Page:
    """One page of a list: ``items``, the ``total`` matching, and the window asked for."""

    items: list[Any]
    total: int
    limit: int
    offset: int


def list_audit(
    s: Session,
    *,
    entity: str | None = None,
    entity_id: object | None = None,
    user_id: int | None = None,
    action: str | None = None,
    since: dt.datetime | None = None,
    until: dt.datetime | None = None,
    limit: int = 100,
    offset: int = 0,
) -> Page:
    """Audit events, newest first; ``since`` inclusive, ``until`` exclusive."""
    q = where_given(
        select(AuditEvent),
        (AuditEvent.action, action),
        (AuditEvent.entity, entity),
        (AuditEvent.entity_id, None if entity_id is None else str(entity_id)),
        (AuditEvent.user_id, user_id),
    )
    q = in_window(q, AuditEvent.at, since, until)
    return page(s, q, AuditEvent.id.desc(), limit, offset)


def where_given(q: Any, *filters: tuple[Any, Any]) -> Any:
    """``q`` narrowed to ``column == value`` for each ``(column, value)`` whose value is
    given: a list's optional filters, where None means "any"."""
    for column, value in filters:
        if value is not None:
            q = q.where(column == value)
    return q


def in_window(q: Any, column: Any, since: Any | None, until: Any | None) -> Any:
    """``q`` narrowed to ``since <= column < until``, either bound optional."""
    if since is not None:
        q = q.where(column >= since)
    if until is not None:
        q = q.where(column < until)
    return q


def page(
    s: Session, q: Any, order: Any, limit: int, offset: int, tiebreak: Any | None = None
) -> Page:
    if not (1 <= limit <= 1000):
        raise InvalidError("limit must be between 1 and 1000")
    if offset < 0:
        raise InvalidError("offset must not be negative")
    total = s.scalar(select(func.count()).select_from(q.order_by(None).subquery())) or 0
    ordered = q.order_by(order, tiebreak) if tiebreak is not None else q.order_by(order)
    items = list(s.scalars(ordered.limit(limit).offset(offset)))
    return Page(items=items, total=int(total), limit=limit, offset=offset)


def _six(values: NDArray[np.float64] | Sequence[float] | None) -> list[float | None]:
    if values is None:
        return [None] * 6
    arr = np.asarray(values, dtype=float).reshape(6)
    return [None if math.isnan(v) else float(v) for v in arr]


def _opt_float(v: float | None) -> float | None:
    return None if v is None or math.isnan(float(v)) else float(v)


def _nan(v: float | None) -> float:
    return math.nan if v is None else float(v)
