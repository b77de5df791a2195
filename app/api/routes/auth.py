"""Browser login: trade a token (the printed one-time URL's, or an API token) for a cookie.

The cookie is HttpOnly and ``SameSite=Strict`` (so other sites cannot ride on it), and
``Secure`` when ``TRACKQA_COOKIE_SECURE`` is set. It holds its own random secret, stored
hashed like every token, and is revoked by logout.
"""

from __future__ import annotations

import datetime as dt

from fastapi import APIRouter, Request, Response

from app.api.deps import COOKIE_NAME, CurrentUser, DbSession, audit, find_token
from app.api.errors import ApiError
from app.api.openapi import errors
from app.api.schemas import LoginIn, MeOut
from app.api.tokens import issue_token
from app.storage.models import User, utcnow

router = APIRouter(prefix="/auth", tags=["auth"])


@router.post(
    "/login",
    response_model=MeOut,
    summary="Trade a login or API token for a cookie",
    responses=errors(s401="The token is invalid, expired, revoked or already used"),
)
def login(body: LoginIn, request: Request, response: Response, db: DbSession) -> MeOut:
    tok = find_token(db, body.token, ("login", "api"))
    if tok is None:
        raise ApiError(401, "invalid, expired, revoked or already used token", "invalid_token")
    user = db.get(User, tok.user_id)
    if user is None or not user.active:
        raise ApiError(401, "this token's user is disabled", "invalid_token")
    now = utcnow()
    tok.last_used_at = now
    if tok.one_time:
        tok.revoked_at = now
    settings = request.app.state.settings
    max_age = int(settings.cookie_max_age_s)
    secret, _ = issue_token(
        db, user, kind="cookie", name="browser", expires_at=now + dt.timedelta(seconds=max_age)
    )
    audit(db, user, "auth.login", "user", user.id, token_id=tok.id, kind=tok.kind)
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
            audit(db, tok.user, "auth.logout", "user", tok.user_id)
            db.commit()
    response = Response(status_code=204)
    response.delete_cookie(COOKIE_NAME, path="/", httponly=True, samesite="strict")
    return response


@router.get("/me", response_model=MeOut, summary="Who am I")
def me(user: CurrentUser, request: Request) -> MeOut:
    how = "bearer" if request.headers.get("authorization") else "cookie"
    return MeOut(id=user.id, name=user.name, role=user.role, auth=how)
