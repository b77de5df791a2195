"""Browser login: trade a token (the printed one-time URL's, or an API token), or a user
name and password, for a cookie.

The cookie is HttpOnly and ``SameSite=Strict`` (so other sites cannot ride on it), and
``Secure`` when ``TRACKQA_COOKIE_SECURE`` is set. It holds its own random secret, stored
hashed like every token, and is revoked by logout.
"""

from __future__ import annotations

import datetime as dt

from fastapi import APIRouter, Request, Response
from sqlalchemy import update

from app.api.deps import COOKIE_NAME, CurrentUser, DbSession, find_token
from app.api.errors import ApiError
from app.api.openapi import errors
from app.api.schemas import LoginIn, MeOut
from app.api.tokens import issue_token
from app.resources import installed_command
from app.storage import users as store
from app.storage.audit import audit
from app.storage.engine import affected_rows
from app.storage.models import ApiToken, User, utcnow

router = APIRouter(prefix="/auth", tags=["auth"])


def _refuse_login(db: DbSession, request: Request, reason: str, **detail: object) -> ApiError:
    """Audit a failed login (committed on its own) and return the 401 to raise."""
    db.rollback()
    detail = {"reason": reason, "client": _client(request), **detail}
    audit(db, "auth.login_failed", "user", None, detail=detail)
    db.commit()
    return ApiError(401, "invalid, expired, revoked or already used token", "invalid_token")


def _client(request: Request) -> str | None:
    return request.client.host if request.client is not None else None


def _password_login(db: DbSession, request: Request, username: str, password: str) -> User:
    """The user, or a 401 / 429 after the attempt is recorded and audited (committed)."""
    client = _client(request)
    try:
        user = store.password_login(db, username, password, client)
    except store.TooManyAttemptsError as exc:
        db.rollback()
        audit(db, "auth.login_throttled", "user", None,
              detail={"username": username, "client": client, "scope": exc.scope})  # fmt: skip
        db.commit()
        raise ApiError(
            429,
            f"too many failed sign-ins for this {exc.scope}; try again in "
            f"{exc.retry_after_s} s, or ask an admin for a login link; an admin can make one "
            f"on the server with `{installed_command()} token issue NAME`",
            "too_many_attempts",
            {"Retry-After": str(exc.retry_after_s)},
        ) from None
    except store.LoginRefusedError as exc:
        db.rollback()
        store.record_attempt(db, username, client, success=False)
        audit(db, "auth.login_failed", "user", None if exc.user is None else exc.user.id,
              detail={"reason": exc.reason, "client": client, "username": username})  # fmt: skip
        db.commit()
        raise ApiError(401, "wrong user name or password", "invalid_credentials") from None
    store.record_attempt(db, username, client, success=True)
    return user


@router.post(
    "/login",
    response_model=MeOut,
    summary="Trade a token, or a user name and password, for a cookie",
    responses=errors(
        s401="The token is invalid, expired, revoked or already used; or the user name and "
        "password do not match",
        s429="Too many failed sign-ins with this user name or from this address",
    ),
)
def login(body: LoginIn, request: Request, response: Response, db: DbSession) -> MeOut:
    """Failed password sign-ins are counted in the database (so across every worker):
    after 5 within 15 minutes for one user name the answer is 429 until the window ends."""
    now = utcnow()
    if body.token is None:
        assert body.username is not None and body.password is not None  # LoginIn checks
        user = _password_login(db, request, body.username, body.password)
        detail: dict[str, object] = {"kind": "password"}
    else:
        tok = find_token(db, body.token, ("login", "api"))
        if tok is None:
            raise _refuse_login(db, request, "unknown, expired or revoked token")
        found = db.get(User, tok.user_id)
        if found is None or not found.active:
            raise _refuse_login(db, request, "the token's user is disabled", token_id=tok.id)
        user = found
        if tok.one_time:
            # Consume the one-time token atomically: of parallel logins with it, only the
            # one whose conditional UPDATE changes the row wins (the row or write lock).
            won = affected_rows(
                db.execute(
                    update(ApiToken)
                    .where(ApiToken.id == tok.id, ApiToken.revoked_at.is_(None))
                    .values(revoked_at=now, last_used_at=now)
                    .execution_options(synchronize_session=False)
                )
            )
            if won != 1:
                raise _refuse_login(db, request, "one-time token already used", token_id=tok.id)
        else:
            tok.last_used_at = now
        detail = {"token_id": tok.id, "kind": tok.kind}
    settings = request.app.state.settings
    max_age = int(settings.cookie_max_age_s)
    secret, _ = issue_token(
        db, user, kind="cookie", name="browser", expires_at=now + dt.timedelta(seconds=max_age)
    )
    audit(db, "auth.login", "user", user.id, user_id=user.id, detail=detail)
    db.commit()
    response.set_cookie(
        COOKIE_NAME,
        secret,
        max_age=max_age,
        httponly=True,
        samesite="strict",
        secure=bool(settings.cookie_secure),
        path="/",
    )
    return MeOut(id=user.id, name=user.name, role=user.role, auth="cookie")


@router.post("/logout", status_code=204, summary="End the browser session")
def logout(request: Request, db: DbSession) -> Response:
    secret = request.cookies.get(COOKIE_NAME)
    if secret:
        tok = find_token(db, secret, ("cookie",))
        if tok is not None:
            tok.revoked_at = utcnow()
            audit(db, "auth.logout", "user", tok.user_id, user_id=tok.user_id)
            db.commit()
    response = Response(status_code=204)
    response.delete_cookie(COOKIE_NAME, path="/", httponly=True, samesite="strict")
    return response


@router.get("/me", response_model=MeOut, summary="Who am I")
def me(user: CurrentUser, request: Request) -> MeOut:
    how = "bearer" if request.headers.get("authorization") else "cookie"
    return MeOut(id=user.id, name=user.name, role=user.role, auth=how)
