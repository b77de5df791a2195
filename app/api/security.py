"""Browser-facing hardening and authentication before a request body is read.

:class:`RequestGuard` (pure ASGI, so it runs before FastAPI reads anything) does two things
for ``/api/`` requests:

* **Cross-site changes are refused.** A state-changing request (POST, PUT, PATCH, DELETE)
  that carries the session cookie and no ``Authorization`` header must come from the
  dashboard's own origin: its ``Origin`` must be this server's, and ``Sec-Fetch-Site``,
  when the browser sends it, must be ``same-origin``. Otherwise 403 ``cross_site``. Bearer
  tokens are not sent by browsers on their own, so bearer requests are not affected.
* **The token is checked before the body.** A request with a body on an authenticated
  route is answered 401 at once when it has no valid credentials, before a byte of the
  body is read, so an anonymous client cannot make the server spool uploads to disk.

:class:`SecurityHeaders` adds to every response a Content-Security-Policy (scripts only
from this origin, no inline script, no framing), ``X-Content-Type-Options: nosniff`` and
``Referrer-Policy: no-referrer`` (the one-time ``?token=`` login link must never leak in a
``Referer``).
"""

from __future__ import annotations

from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.errors import error_response

#: Plotly injects <style> elements and sets style attributes, hence 'unsafe-inline' for
#: styles only; scripts stay strictly same-origin, with no eval.
CONTENT_SECURITY_POLICY = "; ".join(
    (
        "default-src 'self'",
        "script-src 'self'",
        "style-src 'self' 'unsafe-inline'",
        "img-src 'self' data: blob:",
        "font-src 'self' data:",
        "connect-src 'self'",
        "object-src 'none'",
        "base-uri 'none'",
        "form-action 'self'",
        "frame-ancestors 'none'",
    )
)
SECURITY_HEADERS: tuple[tuple[bytes, bytes], ...] = (
    (b"content-security-policy", CONTENT_SECURITY_POLICY.encode()),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"DENY"),
)
_UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
#: Routes that take a body but authenticate by what the body holds, or not at all.
_NO_AUTH_PATHS = frozenset({"/api/v1/auth/login", "/api/v1/auth/logout"})


class SecurityHeaders:
    """Add :data:`SECURITY_HEADERS` to every HTTP response that does not set them itself."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers") or [])
                present = {k.lower() for k, _ in headers}
                headers += [(k, v) for k, v in SECURITY_HEADERS if k not in present]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def _own_origin(scope: Scope, headers: Headers) -> str | None:
    host = headers.get("host")
    if not host:
        return None
    scheme = "https" if scope.get("scheme") == "https" else "http"
    return f"{scheme}://{host}".lower()


def _has_body(headers: Headers) -> bool:
    length = headers.get("content-length")
    if length is not None:
        return length.strip() not in ("", "0")
    return "transfer-encoding" in headers


class RequestGuard:
    """Refuse cross-site cookie changes (403) and unauthenticated bodies (401) up front."""

    def __init__(self, app: ASGIApp, cookie_name: str, trusted_origins: tuple[str, ...] = ()):
        self.app = app
        self.cookie_name = cookie_name
        # Behind a proxy that rewrites Host, the public origin is named in the settings.
        self.trusted_origins = frozenset(o.rstrip("/").lower() for o in trusted_origins)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not scope["path"].startswith("/api/"):
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        method = scope["method"]
        bearer = "authorization" in headers
        cookie = self._cookie(headers)
        if method in _UNSAFE_METHODS and cookie is not None and not bearer:
            refusal = self._cross_site(scope, headers)
            if refusal is not None:
                database = getattr(getattr(scope.get("app"), "state", None), "db", None)
                if database is not None:  # every 403 is in the audit log
                    await run_in_threadpool(
                        _audit_cross_site, database, cookie, method, scope["path"], refusal
                    )
                await error_response(403, refusal, "cross_site")(scope, receive, send)
                return
        if _has_body(headers) and scope["path"] not in _NO_AUTH_PATHS:
            problem = await self._unauthenticated(scope, headers, cookie)
            if problem is not None:
                detail, code = problem
                # Connection: close, so the unread body is never parsed as a next request.
                response = error_response(
                    401, detail, code, {"WWW-Authenticate": "Bearer", "Connection": "close"}
                )
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)

    def _cookie(self, headers: Headers) -> str | None:
        from http.cookies import CookieError, SimpleCookie

        raw = headers.get("cookie")
        if not raw:
            return None
        try:
            jar = SimpleCookie(raw)
        except CookieError:
            return None
        morsel = jar.get(self.cookie_name)
        return morsel.value if morsel is not None and morsel.value else None

    def _cross_site(self, scope: Scope, headers: Headers) -> str | None:
        site = headers.get("sec-fetch-site")
        if site is not None and site.lower() != "same-origin":
            return f"cross-site request refused (Sec-Fetch-Site: {site[:40]})"
        origin = headers.get("origin")
        if origin is not None:
            origin = origin.rstrip("/").lower()
            if origin != _own_origin(scope, headers) and origin not in self.trusted_origins:
                return f"cross-site request refused (Origin: {origin[:100]})"
        return None

    async def _unauthenticated(
        self, scope: Scope, headers: Headers, cookie: str | None
    ) -> tuple[str, str] | None:
        """``(detail, code)`` of the 401 the route would give, or None if authenticated."""
        header = headers.get("authorization")
        if header is not None:
            scheme, _, secret = header.partition(" ")
            if scheme.lower() != "bearer" or not secret.strip():
                return "malformed Authorization header; expected 'Bearer <token>'", "unauthorized"
            kinds: tuple[str, ...] = ("api", "cookie")
            secret = secret.strip()
        elif cookie is not None:
            secret, kinds = cookie, ("cookie",)
        else:
            return (
                "authentication required before any body is accepted: send "
                "'Authorization: Bearer <token>' or log in",
                "unauthorized",
            )
        app = scope.get("app")
        database = getattr(getattr(app, "state", None), "db", None)
        if database is None:  # not started: the route answers
            return None
        if await run_in_threadpool(_token_is_live, database, secret, kinds):
            return None
        return "invalid, expired or revoked token", "invalid_token"


def _token_is_live(database: object, secret: str, kinds: tuple[str, ...]) -> bool:
    from app.api.deps import find_token
    from app.storage.models import User

    with database.session() as db:  # type: ignore[attr-defined]
        tok = find_token(db, secret, kinds)
        if tok is None:
            return False
        user = db.get(User, tok.user_id)
        return user is not None and bool(user.active)


def _audit_cross_site(database: object, cookie: str, method: str, path: str, refusal: str) -> None:
    """Record a cross-site refusal, with the cookie's user when the cookie is live."""
    from app.api.deps import find_token
    from app.storage.audit import audit

    with database.session() as db:  # type: ignore[attr-defined]
        tok = find_token(db, cookie, ("cookie",))
        user_id = None if tok is None else tok.user_id
        detail = {"method": method, "path": path, "reason": refusal[:200], "code": "cross_site"}
        audit(db, "access.denied", "user", user_id, user_id=user_id, detail=detail)
        db.commit()
