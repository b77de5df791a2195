"""``GET /api/v1/audit``: the append-only log of who did what (physicists and admins)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query
from sqlalchemy import select

from app.api.deps import DbSession, Physicist
from app.api.routes._crud import MAX_LIMIT, paginate
from app.api.schemas import AuditOut, Id, Offset, Page, SafeText, Timestamp
from app.storage.models import AuditEvent

router = APIRouter(tags=["audit"])


@router.get("/audit", response_model=Page[AuditOut], summary="Audit events, newest first")
def list_audit(
    db: DbSession,
    _: Physicist,
    user_id: Id | None = None,
    action: Annotated[SafeText | None, Query(max_length=60)] = None,
    entity: Annotated[SafeText | None, Query(max_length=40)] = None,
    entity_id: Annotated[SafeText | None, Query(max_length=60)] = None,
    from_: Annotated[Timestamp | None, Query(alias="from")] = None,
    to: Timestamp | None = None,
    limit: int = Query(default=100, ge=1, le=MAX_LIMIT),
    offset: Offset = 0,
) -> dict[str, Any]:
    q = select(AuditEvent).order_by(AuditEvent.id.desc())
    if user_id is not None:
        q = q.where(AuditEvent.user_id == user_id)
    if action is not None:
        q = q.where(AuditEvent.action == action)
    if entity is not None:
        q = q.where(AuditEvent.entity == entity)
    if entity_id is not None:
        q = q.where(AuditEvent.entity_id == entity_id)
    if from_ is not None:
        q = q.where(AuditEvent.at >= from_)
    if to is not None:
        q = q.where(AuditEvent.at < to)
    return paginate(db, q, limit, offset)
