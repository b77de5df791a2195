"""``/api/v1/users`` and ``/api/v1/tokens`` (admin only): accounts and their API tokens."""

from __future__ import annotations

import datetime as dt
from typing import Any

from fastapi import APIRouter, Query, Request, Response
from sqlalchemy import select

from app.api.deps import Admin, DbSession
from app.api.errors import ApiError
from app.api.openapi import errors
from app.api.routes._crud import MAX_LIMIT, commit_or_409, get_or_404, paginate
from app.api.schemas import (
    Id,
    Offset,
    Page,
    TokenCreated,
    TokenIn,
    TokenOut,
    UserCreated,
    UserIn,
    UserOut,
    UserPatch,
)
from app.api.tokens import issue_token
from app.storage.audit import audit
from app.storage.models import ApiToken, User, utcnow

router = APIRouter(tags=["users and tokens"])


@router.get("/users", response_model=Page[UserOut], summary="List users")
def list_users(
    db: DbSession,
    _: Admin,
    limit: int = Query(default=100, ge=1, le=MAX_LIMIT),
    offset: Offset = 0,
) -> dict[str, Any]:
    return paginate(db, select(User).order_by(User.name), limit, offset)


@router.post(
    "/users",
    response_model=UserCreated,
    status_code=201,
    summary="Add a user",
    responses=errors(s409="A user of that name exists"),
)
def create_user(body: UserIn, db: DbSession, admin: Admin) -> UserCreated:
    """Creates the user and a first API token; the token is shown only in this answer."""
    if db.scalars(select(User).where(User.name == body.name)).first() is not None:
        raise ApiError(409, f"user {body.name!r} already exists", "conflict")
    user = User(name=body.name, role=body.role, active=True)
    db.add(user)
    commit_or_409(db, f"user {body.name!r}")
    secret, tok = issue_token(db, user, kind="api", name=body.token_name or "default")
    audit(
        db,
        "user.create",
        "user",
        user.id,
        user_id=admin.id,
        detail={"name": user.name, "role": user.role},
    )
    audit(
        db,
        "token.issue",
        "token",
        tok.id,
        user_id=admin.id,
        detail={"user": user.name, "kind": "api"},
    )
    db.commit()
    return UserCreated(user=UserOut.model_validate(user), token=secret)


@router.patch(
    "/users/{user_id}",
    response_model=UserOut,
    summary="Change a role or disable",
    responses=errors(s409="An admin cannot demote or disable themselves"),
)
def update_user(user_id: Id, body: UserPatch, db: DbSession, admin: Admin) -> User:
    user = get_or_404(db, User, user_id, "user")
    changes = body.model_dump(exclude_unset=True)
    if user.id == admin.id and (
        changes.get("active") is False or changes.get("role", "admin") != "admin"
    ):
        raise ApiError(409, "you cannot demote or disable yourself", "conflict")
    for key, value in changes.items():
        setattr(user, key, value)
    audit(db, "user.update", "user", user.id, user_id=admin.id, detail=changes)
    db.commit()
    return user


@router.get("/tokens", response_model=Page[TokenOut], summary="List tokens (never secrets)")
def list_tokens(
    db: DbSession,
    _: Admin,
    user_id: Id | None = None,
    include_revoked: bool = False,
    limit: int = Query(default=100, ge=1, le=MAX_LIMIT),
    offset: Offset = 0,
) -> dict[str, Any]:
    q = select(ApiToken).where(ApiToken.kind == "api").order_by(ApiToken.id)
    if user_id is not None:
        q = q.where(ApiToken.user_id == user_id)
    if not include_revoked:
        q = q.where(ApiToken.revoked_at.is_(None))
    return paginate(db, q, limit, offset)


@router.post(
    "/tokens",
    response_model=TokenCreated,
    status_code=201,
    summary="Issue a token",
    responses=errors(s404="No user with that user_id"),
)
def create_token(body: TokenIn, db: DbSession, admin: Admin) -> TokenCreated:
    user = get_or_404(db, User, body.user_id, "user")
    expires = utcnow() + dt.timedelta(days=body.expires_in_days) if body.expires_in_days else None
    secret, tok = issue_token(db, user, kind="api", name=body.name, expires_at=expires)
    audit(
        db,
        "token.issue",
        "token",
        tok.id,
        user_id=admin.id,
        detail={"user": user.name, "kind": "api"},
    )
    db.commit()
    return TokenCreated(token=secret, info=TokenOut.model_validate(tok))


@router.delete(
    "/tokens/{token_id}",
    status_code=204,
    summary="Revoke a token",
    responses=errors(s409="The token authenticates this very request; log out instead"),
)
def revoke_token(token_id: Id, request: Request, db: DbSession, admin: Admin) -> Response:
    tok = get_or_404(db, ApiToken, token_id, "token")
    if tok.id == getattr(request.state, "token_id", None):
        # An admin revoking their own credential mid-request locks themselves out.
        raise ApiError(409, "this token authenticates this request; revoke it with another")
    if tok.revoked_at is None:
        tok.revoked_at = utcnow()
        audit(
            db, "token.revoke", "token", tok.id, user_id=admin.id, detail={"user_id": tok.user_id}
        )
        db.commit()
    return Response(status_code=204)
