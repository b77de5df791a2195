"""``GET /api/v1/audit``: the append-only log of who did what (physicists and admins)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import DbSession, Physicist
from app.api.schemas import AuditOut, Id, Limit, Offset, Page, SafeText, Timestamp
from app.storage import repository as repo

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
    limit: Limit = 100,
    offset: Offset = 0,
) -> repo.Page:
    return repo.list_audit(
        db, user_id=user_id, action=action, entity=entity, entity_id=entity_id,
        since=from_, until=to, limit=limit, offset=offset,
    )  # fmt: skip
