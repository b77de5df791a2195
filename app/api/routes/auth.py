"""Browser login: trade a token (the printed one-time URL's, or an API token) for a cookie.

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
from app.storage.audit import audit
from app.storage.models import ApiToken, User, utcnow

router = APIRouter(prefix="/auth", tags=["auth"])


def _refuse_login(db: DbSession, request: Request, reason: str, **detail: object) -> ApiError:
    """Audit a failed login (committed on its own) and return the 401 to raise."""
    db.rollback()
    client = request.client.host if request.client is not None else None
    detail = {"reason": reason, "client": client, **detail}
    audit(db, "auth.login_failed", "user", None, detail=detail)
    db.commit()
    return ApiError(401, "invalid, expired, revoked or already used token", "invalid_token")


@router.post(
    "/login",
    response_model=MeOut,
    summary="Trade a login or API token for a cookie",
    responses=errors(s401="The token is invalid, expired, revoked or already used"),
)
def login(body: LoginIn, request: Request, response: Response, db: DbSession) -> MeOut:
    tok = find_token(db, body.token, ("login", "api"))
    if tok is None:
        raise _refuse_login(db, request, "unknown, expired or revoked token")
    user = db.get(User, tok.user_id)
    if user is None or not user.active:
        raise _refuse_login(db, request, "the token's user is disabled", token_id=tok.id)
    now = utcnow()
    if tok.one_time:
        # Consume the one-time token atomically: of parallel logins with it, only the one
        # whose conditional UPDATE changes the row wins (the row lock / write lock decides).
        won = db.execute(
            update(ApiToken)
            .where(ApiToken.id == tok.id, ApiToken.revoked_at.is_(None))
            .values(revoked_at=now, last_used_at=now)
            .execution_options(synchronize_session=False)
        ).rowcount  # type: ignore[attr-defined]  # DML gives a CursorResult
        if won != 1:
            raise _refuse_login(db, request, "one-time token already used", token_id=tok.id)
    else:
        tok.last_used_at = now
    settings = request.app.state.settings
    max_age = int(settings.cookie_max_age_s)
    secret, _ = issue_token(
        db, user, kind="cookie", name="browser", expires_at=now + dt.timedelta(seconds=max_age)
    )
    audit(
        db,
        "auth.login",
        "user",
        user.id,
        user_id=user.id,
        detail={"token_id": tok.id, "kind": tok.kind},
    )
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
