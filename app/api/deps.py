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

from fastapi import BackgroundTasks, Depends, Request, Security
from fastapi.security import APIKeyCookie, HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy import select, update
from sqlalchemy.orm import Session, joinedload

from app.api.errors import ApiError
from app.storage.audit import audit
from app.storage.engine import Database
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


#: The two ways to authenticate, as the framework's security schemes: OpenAPI lists them,
#: and they only read the request (``auto_error=False``: the refusals are ours, below).
bearer_scheme = HTTPBearer(
    auto_error=False,
    scheme_name="bearer",
    description="An API token (scripts, the room agent): `Authorization: Bearer tqa_…`.",
)
cookie_scheme = APIKeyCookie(
    name=COOKIE_NAME,
    auto_error=False,
    scheme_name="cookie",
    description="The dashboard's HttpOnly session cookie, issued by POST /auth/login.",
)
Bearer = Annotated[HTTPAuthorizationCredentials | None, Security(bearer_scheme)]
Cookie = Annotated[str | None, Security(cookie_scheme)]


def _unauthorized(detail: str, code: str = "unauthorized") -> ApiError:
    return ApiError(401, detail, code, {"WWW-Authenticate": "Bearer"})


def _credentials(request: Request, bearer: Bearer, cookie: Cookie) -> tuple[str | None, str]:
    if bearer is not None:
        return bearer.credentials.strip(), "bearer"
    if request.headers.get("authorization"):  # present, but not 'Bearer <token>'
        raise _unauthorized("malformed Authorization header; expected 'Bearer <token>'")
    return cookie, TokenKind.COOKIE


def _authenticate(
    request: Request, secret: str, kinds: tuple[str, ...], agent: bool
) -> tuple[ApiToken, User]:
    """The live token and its active user, looked up in a short session of their own.

    The request's own session is not touched, so the route's transaction starts with the
    route and holds no connection meanwhile: a route that hands work to a service (which
    opens its own session) or streams events never holds two connections, or one while it
    waits. The refusals are audited the same way (:func:`audit_refusal`).
    """
    database = get_database(request)
    with database.session() as s:  # closed before any refusal is audited: one connection
        tok = find_token(s, secret, kinds)
    if tok is None:
        raise _unauthorized("invalid, expired or revoked token", "invalid_token")
    user = tok.user
    if agent and tok.phantom_id is None:
        audit_refusal(database, request, user, "a user's token on an agent endpoint")
        raise ApiError(403, "this endpoint is for room agents' tokens only", "forbidden")
    if not agent and tok.phantom_id is not None:
        audit_refusal(database, request, user, "an agent token outside the agent endpoints",
                      token_id=tok.id, phantom_id=tok.phantom_id)  # fmt: skip
        raise ApiError(
            403,
            "a room agent's token may use only the /api/v1/agent endpoints of its phantom",
            "forbidden",
        )
    if user is None or not user.active:
        raise _unauthorized("this token's user is disabled", "invalid_token")
    request.state.user_id = user.id
    request.state.token_id = tok.id
    return tok, user


def _touch_later(request: Request, background: BackgroundTasks, tok: ApiToken) -> None:
    """Stamp the token's last use after the response, in its own transaction: reads stay
    reads, and the route's transaction is the route's alone."""
    now = utcnow()
    if tok.last_used_at is None or now - tok.last_used_at > _TOUCH_INTERVAL:
        background.add_task(_touch, get_database(request), tok.id, now)


def _touch(database: Database, token_id: int, now: dt.datetime) -> None:
    with database.transaction() as s:
        s.execute(
            update(ApiToken)
            .where(ApiToken.id == token_id)
            .where(
                (ApiToken.last_used_at.is_(None)) | (ApiToken.last_used_at < now - _TOUCH_INTERVAL)
            )
            .values(last_used_at=now)
        )


def get_current_user(
    request: Request, db: DbSession, background: BackgroundTasks, bearer: Bearer, cookie: Cookie
) -> User:
    secret, how = _credentials(request, bearer, cookie)
    if not secret:
        raise _unauthorized(
            "authentication required: send 'Authorization: Bearer <token>' or log in"
        )
    # A one-time login token only works at /auth/login; a cookie only as a cookie or bearer.
    kinds = (TokenKind.API, TokenKind.COOKIE) if how == "bearer" else (TokenKind.COOKIE,)
    tok, user = _authenticate(request, secret, kinds, agent=False)
    _touch_later(request, background, tok)
    # The route's session gets the user without a query (it was just loaded).
    return db.merge(user, load=False)


CurrentUser = Annotated[User, Depends(get_current_user)]


def get_agent_token(
    request: Request, db: DbSession, background: BackgroundTasks, bearer: Bearer
) -> ApiToken:
    """The room agent's token (bearer only), scoped to one phantom; other tokens get 403."""
    if bearer is None:
        raise _unauthorized("a room agent authenticates with 'Authorization: Bearer <agent token>'")
    tok, _ = _authenticate(request, bearer.credentials.strip(), (TokenKind.API,), agent=True)
    _touch_later(request, background, tok)
    return db.merge(tok, load=False)


AgentToken = Annotated[ApiToken, Depends(get_agent_token)]


def require_role(role: str) -> Callable[..., User]:
    """A dependency that passes users with ``role`` or a higher one, else 403."""
    if role not in ROLE_RANK:
        raise ValueError(f"unknown role {role!r}")
    needed = ROLE_RANK[role]

    def guard(user: CurrentUser, request: Request) -> User:
        if ROLE_RANK.get(user.role, -1) < needed:
            audit_refusal(
                get_database(request), request, user, f"needs the {role} role", role=user.role
            )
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
    db: Database | Session, request: Request, user: User | None, reason: str, **detail: object
) -> None:
    """Record a 403 in the audit log, committed on its own (the request changes nothing).

    Given the ``Database`` (the auth dependencies, whose request session is untouched) it
    writes in a transaction of its own; given the request's session (a route that already
    queried) it rolls that back and writes there, so a request never holds two connections.
    """
    what = {"method": request.method, "path": request.url.path, "reason": reason, **detail}
    uid = None if user is None else user.id

    def write(s: Session) -> None:
        audit(s, "access.denied", "user", uid, user_id=uid, detail=what)

    if isinstance(db, Database):
        with db.transaction() as s:
            write(s)
    else:
        db.rollback()
        write(db)
        db.commit()
