"""``/api/v1/users`` and ``/api/v1/tokens`` (admin only): accounts and their API tokens."""

from __future__ import annotations

import datetime as dt

from fastapi import APIRouter, Request, Response
from sqlalchemy.orm import Session

from app.api.deps import Admin, DbSession
from app.api.errors import ApiError
from app.api.openapi import errors
from app.api.schemas import (
    Id,
    Limit,
    Offset,
    Page,
    PasswordIn,
    TokenCreated,
    TokenIn,
    TokenOut,
    UserCreated,
    UserIn,
    UserOut,
    UserPatch,
)
from app.api.tokens import issue_token
from app.storage import repository as repo
from app.storage import users as store
from app.storage.audit import audit
from app.storage.models import ApiToken, User, utcnow

router = APIRouter(tags=["users and tokens"])


def _issue_api_token(
    db: Session, user: User, admin: User, name: str | None, expires_at: dt.datetime | None = None
) -> tuple[str, ApiToken]:
    """An API token for ``user``, audited as issued by ``admin``; the secret is shown once."""
    secret, tok = issue_token(db, user, kind="api", name=name, expires_at=expires_at)
    audit(
        db, "token.issue", "token", tok.id, user_id=admin.id,
        detail={"user": user.name, "kind": "api"},
    )  # fmt: skip
    return secret, tok


@router.get("/users", response_model=Page[UserOut], summary="List users")
def list_users(
    db: DbSession,
    _: Admin,
    limit: Limit = 100,
    offset: Offset = 0,
) -> repo.Page:
    return store.list_users(db, limit=limit, offset=offset)


@router.post(
    "/users",
    response_model=UserCreated,
    status_code=201,
    summary="Add a user",
    responses=errors(s409="A user of that name exists"),
)
def create_user(body: UserIn, db: DbSession, admin: Admin) -> UserCreated:
    """Creates the user and a first API token; the token is shown only in this answer."""
    user = store.create_user(db, body.name, body.role, by_id=admin.id)
    secret, _ = _issue_api_token(db, user, admin, body.token_name or "default")
    db.commit()
    return UserCreated(user=UserOut.model_validate(user), token=secret)


@router.patch(
    "/users/{user_id}",
    response_model=UserOut,
    summary="Change a role or disable",
    responses=errors(s409="An admin cannot demote or disable themselves"),
)
def update_user(user_id: Id, body: UserPatch, db: DbSession, admin: Admin) -> User:
    """A disabled user's tokens and browser cookies are refused from the next request on."""
    user = repo.get(db, User, user_id)
    store.update_user(db, user, body.model_dump(exclude_unset=True), by=admin)
    db.commit()
    return user


@router.put(
    "/users/{user_id}/password",
    status_code=204,
    summary="Set or remove a user's password",
    responses=errors(s422="The password is too short or too long"),
)
def set_password(user_id: Id, body: PasswordIn, db: DbSession, admin: Admin) -> Response:
    """Hashed with argon2id; the user's browser sessions end, their API tokens stay."""
    user = repo.get(db, User, user_id)
    store.set_password(db, user, body.password, by_id=admin.id)
    store.revoke_cookies(db, user)
    db.commit()
    return Response(status_code=204)


@router.get("/tokens", response_model=Page[TokenOut], summary="List tokens (never secrets)")
def list_tokens(
    db: DbSession,
    _: Admin,
    user_id: Id | None = None,
    include_revoked: bool = False,
    limit: Limit = 100,
    offset: Offset = 0,
) -> repo.Page:
    return store.list_tokens(
        db, user_id=user_id, include_revoked=include_revoked, limit=limit, offset=offset
    )


@router.post(
    "/tokens",
    response_model=TokenCreated,
    status_code=201,
    summary="Issue a token",
    responses=errors(s404="No user with that user_id"),
)
def create_token(body: TokenIn, db: DbSession, admin: Admin) -> TokenCreated:
    user = repo.get(db, User, body.user_id)
    expires = utcnow() + dt.timedelta(days=body.expires_in_days) if body.expires_in_days else None
    secret, tok = _issue_api_token(db, user, admin, body.name, expires_at=expires)
    db.commit()
    return TokenCreated(token=secret, info=TokenOut.model_validate(tok))


@router.delete(
    "/tokens/{token_id}",
    status_code=204,
    summary="Revoke a token",
    responses=errors(s409="The token authenticates this very request; log out instead"),
)
def revoke_token(token_id: Id, request: Request, db: DbSession, admin: Admin) -> Response:
    tok = repo.get(db, ApiToken, token_id)
    if tok.id == getattr(request.state, "token_id", None):
        # An admin revoking their own credential mid-request locks themselves out.
        raise ApiError(409, "this token authenticates this request; revoke it with another")
    store.revoke_token(db, tok, by_id=admin.id)
    db.commit()
    return Response(status_code=204)
