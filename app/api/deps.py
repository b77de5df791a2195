"""FastAPI dependencies: the database session, the authenticated user and role guards.

Authentication is by a bearer token (``Authorization: Bearer <token>``) or by the browser's
HttpOnly session cookie, which ``POST /api/v1/auth/login`` issues in exchange for a
one-time login token. Tokens are stored as SHA-256 digests: a request's token is hashed
and looked up by its digest, so the secret is never compared character by character
against stored data (the final equality check uses :func:`hmac.compare_digest`).

Roles are ordered ``viewer < operator < physicist < admin``; each role may do everything
the roles below it may.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import secrets
from collections.abc import Callable, Iterator
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy import select
from sqlalchemy.orm import Session, joinedload

from app.api.errors import ApiError
from app.storage.audit import audit
from app.storage.db import Database
from app.storage.models import ApiToken, User, utcnow
from app.storage.vocab import Role, TokenKind

COOKIE_NAME = "trackqa_session"
TOKEN_PREFIX = "tqa_"
ROLE_RANK: dict[str, int] = {r: i for i, r in enumerate(Role)}
#: ``last_used_at`` is refreshed at most this often, so reads don't become writes.
_TOUCH_INTERVAL = dt.timedelta(seconds=60)


def new_token_secret() -> str:
    """A fresh bearer secret: 256 random bits, URL-safe (it travels in a login URL)."""
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def hash_token(secret: str) -> str:
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


def get_database(request: Request) -> Database:
    return request.app.state.db


def get_db(request: Request) -> Iterator[Session]:
    """A session per request; routes commit what they change, the rest is rolled back."""
    db: Database = request.app.state.db
    with db.session() as session:
        yield session


DbSession = Annotated[Session, Depends(get_db)]


def find_token(
    db: Session, secret: str, kinds: tuple[str, ...], now: dt.datetime | None = None
) -> ApiToken | None:
    """The live token (not revoked, not expired, of one of ``kinds``) with this secret."""
    if not secret or len(secret) > 200:
        return None
    digest = hash_token(secret)
    # The user comes in the same query: every authenticated request needs both.
    q = select(ApiToken).where(ApiToken.token_hash == digest).options(joinedload(ApiToken.user))
    tok = db.scalars(q).first()
    if tok is None or not hmac.compare_digest(tok.token_hash, digest):
        return None
    now = now or utcnow()
    if tok.kind not in kinds or tok.revoked_at is not None:
        return None
    if tok.expires_at is not None and tok.expires_at <= now:
        return None
    return tok


def _credentials(request: Request) -> tuple[str | None, str]:
    header = request.headers.get("authorization")
    if header:
        scheme, _, value = header.partition(" ")
        if scheme.lower() != "bearer" or not value.strip():
            raise ApiError(
                401,
                "malformed Authorization header; expected 'Bearer <token>'",
                "unauthorized",
                {"WWW-Authenticate": "Bearer"},
            )
        return value.strip(), "bearer"
    return request.cookies.get(COOKIE_NAME), TokenKind.COOKIE


def get_current_user(request: Request, db: DbSession) -> User:
    secret, how = _credentials(request)
    if not secret:
        raise ApiError(
            401,
            "authentication required: send 'Authorization: Bearer <token>' or log in",
            "unauthorized",
            {"WWW-Authenticate": "Bearer"},
        )
    # A one-time login token only works at /auth/login; a cookie only as a cookie or bearer.
    kinds = (TokenKind.API, TokenKind.COOKIE) if how == "bearer" else (TokenKind.COOKIE,)
    tok = find_token(db, secret, kinds)
    if tok is None:
        raise ApiError(
            401,
            "invalid, expired or revoked token",
            "invalid_token",
            {"WWW-Authenticate": "Bearer"},
        )
    if tok.phantom_id is not None:
        agent = db.get(User, tok.user_id)
        audit_refusal(db, request, agent, "an agent token outside the agent endpoints",
                      token_id=tok.id, phantom_id=tok.phantom_id)  # fmt: skip
        raise ApiError(
            403,
            "a room agent's token may use only the /api/v1/agent endpoints of its phantom",
            "forbidden",
        )
    user = db.get(User, tok.user_id)
    if user is None or not user.active:
        raise ApiError(401, "this token's user is disabled", "invalid_token")
    now = utcnow()
    if tok.last_used_at is None or now - tok.last_used_at > _TOUCH_INTERVAL:
        tok.last_used_at = now
    # End the transaction either way: its connection goes back to the pool, so a route
    # that hands work to a service (which opens its own session) or streams events never
    # holds two connections, or one while it waits. The route's next query takes one anew.
    db.commit()
    request.state.user_id = user.id
    request.state.token_id = tok.id
    return user


CurrentUser = Annotated[User, Depends(get_current_user)]


def get_agent_token(request: Request, db: DbSession) -> ApiToken:
    """The room agent's token (bearer only), scoped to one phantom; other tokens get 403."""
    secret, how = _credentials(request)
    if not secret or how != "bearer":
        raise ApiError(
            401,
            "a room agent authenticates with 'Authorization: Bearer <agent token>'",
            "unauthorized",
            {"WWW-Authenticate": "Bearer"},
        )
    tok = find_token(db, secret, ("api",))
    if tok is None:
        raise ApiError(
            401,
            "invalid, expired or revoked token",
            "invalid_token",
            {"WWW-Authenticate": "Bearer"},
        )
    if tok.phantom_id is None:
        user = db.get(User, tok.user_id)
        audit_refusal(db, request, user, "a user's token on an agent endpoint")
        raise ApiError(403, "this endpoint is for room agents' tokens only", "forbidden")
    user = db.get(User, tok.user_id)
    if user is None or not user.active:
        raise ApiError(401, "this token's user is disabled", "invalid_token")
    now = utcnow()
    if tok.last_used_at is None or now - tok.last_used_at > _TOUCH_INTERVAL:
        tok.last_used_at = now
    db.commit()  # as in get_current_user: no connection held into the route's work
    request.state.user_id = user.id
    request.state.token_id = tok.id
    return tok


AgentToken = Annotated[ApiToken, Depends(get_agent_token)]


def require_role(role: str) -> Callable[[User], User]:
    """A dependency that passes users with ``role`` or a higher one, else 403."""
    if role not in ROLE_RANK:
        raise ValueError(f"unknown role {role!r}")
    needed = ROLE_RANK[role]

    def guard(user: CurrentUser, request: Request, db: DbSession) -> User:
        if ROLE_RANK.get(user.role, -1) < needed:
            audit_refusal(db, request, user, f"needs the {role} role", role=user.role)
            raise ApiError(
                403,
                f"this needs the {role} role or higher; {user.name!r} is {user.role}",
                "forbidden",
            )
        return user

    guard.__name__ = f"require_{role}"
    guard.required_role = role  # type: ignore[attr-defined]  # read by app.api.openapi
    return guard


Viewer = Annotated[User, Depends(require_role(Role.VIEWER))]
Operator = Annotated[User, Depends(require_role(Role.OPERATOR))]
Physicist = Annotated[User, Depends(require_role(Role.PHYSICIST))]
Admin = Annotated[User, Depends(require_role(Role.ADMIN))]


def audit_refusal(
    db: Session, request: Request, user: User | None, reason: str, **detail: object
) -> None:
    """Record a 403 in the audit log, committed on its own (the request changes nothing)."""
    db.rollback()
    audit(
        db,
        "access.denied",
        "user",
        None if user is None else user.id,
        user_id=None if user is None else user.id,
        detail={"method": request.method, "path": request.url.path, "reason": reason, **detail},
    )
    db.commit()
