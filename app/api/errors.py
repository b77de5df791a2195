"""JSON errors for every refused request, and request size limits.

Every error a client sees has the shape ``{"detail": "<one clear line>", "code": "<slug>"}``
(validation errors add ``errors``, the per-field list). Nothing else ever leaves the
server: an unexpected exception is logged here with its traceback and answered with a
generic 500 document, so no stack trace or SQL reaches a client.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger("trackqa.api")
#: The longest ``detail`` an error answer carries.
MAX_DETAIL_CHARS = 500

_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "payload_too_large",
    415: "unsupported_media_type",
    422: "validation_error",
    429: "too_many_requests",
    500: "internal_error",
    503: "unavailable",
}


class ApiError(Exception):
    """A refusal with an HTTP status, a one-line message and a machine-readable code."""

    def __init__(
        self,
        status_code: int,
        detail: str,
        code: str | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status_code = status_code
        self.detail = detail
        self.code = code or _CODES.get(status_code, "error")
        self.headers = headers


def not_found(what: str, ident: object) -> ApiError:
    return ApiError(404, f"{what} {ident} not found", "not_found")


class SafeJSONResponse(JSONResponse):
    """A JSON answer that can always be encoded: an error may echo part of the input (a
    field name in ``errors[].loc``), and a lone surrogate there is sent as ``?``."""

    def render(self, content: Any) -> bytes:
        text = json.dumps(
            content, ensure_ascii=False, allow_nan=False, indent=None, separators=(",", ":")
        )
        return text.encode("utf-8", "replace")


def error_response(
    status_code: int,
    detail: str,
    code: str | None = None,
    headers: dict[str, str] | None = None,
    **extra: Any,
) -> JSONResponse:
    if len(detail) > MAX_DETAIL_CHARS:  # a message may quote input; never echo it whole
        detail = detail[: MAX_DETAIL_CHARS - 1] + "…"
    body: dict[str, Any] = {"detail": detail, "code": code or _CODES.get(status_code, "error")}
    body.update(extra)
    return SafeJSONResponse(body, status_code=status_code, headers=headers)


def _loc(loc: Sequence[Any]) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header")]
    where = loc[0] if loc else ""
    name = ".".join(parts)
    if where in ("query", "path", "header") and name:
        return f"{where} parameter {name!r}"
    return name or "request body"


def _clean(value: Any) -> Any:
    """Keep validation error entries JSON-safe (inputs may hold NaN or bytes)."""
    try:
        json.dumps(value, allow_nan=False)
        return value
    except (TypeError, ValueError):
        return repr(value)[:200]


def _validation_message(errors: Sequence[dict[str, Any]]) -> tuple[str, str]:
    first = errors[0] if errors else {}
    if first.get("type") == "json_invalid":
        ctx = first.get("ctx") or {}
        reason = ctx.get("error", "not valid JSON")
        return f"malformed JSON body: {reason}", "malformed_json"
    msgs = [f"{_loc(e.get('loc', ()))}: {e.get('msg', 'invalid')}" for e in errors[:3]]
    more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
    return "; ".join(msgs) + more, "validation_error"


async def _api_error(_: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ApiError)
    return error_response(exc.status_code, exc.detail, exc.code, exc.headers)


def iter_routes(routes: Sequence[Any]) -> Iterator[Any]:
    """Every route, with included routers flattened (newer FastAPI includes them lazily)."""
    import fastapi.routing

    contexts = getattr(fastapi.routing, "iter_route_contexts", None)
    if contexts is None:
        yield from routes
    else:
        yield from contexts(routes)


def _allowed_methods(request: Request) -> str:
    """Every method some route serves at this path (Starlette names only the first route's)."""
    from starlette.routing import Match

    methods: set[str] = set()
    for route in iter_routes(request.app.router.routes):
        route_methods = getattr(route, "methods", None)
        if route_methods and route.matches(request.scope)[0] != Match.NONE:
            methods |= set(route_methods)
    return ", ".join(sorted(methods))


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    detail = exc.detail if isinstance(exc.detail, str) else json.dumps(_clean(exc.detail))
    headers = dict(getattr(exc, "headers", None) or {})
    if exc.status_code == 404 and detail == "Not Found":
        detail = "no such endpoint"
    elif exc.status_code == 405:
        if detail == "Method Not Allowed":
            detail = "method not allowed on this endpoint"
        allowed = _allowed_methods(request)
        if allowed:
            headers["Allow"] = allowed
    return error_response(exc.status_code, detail, headers=headers or None)


async def _validation_error(_: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = list(exc.errors())
    detail, code = _validation_message(errors)
    status = 400 if code == "malformed_json" else 422
    slim = [
        {"loc": [str(p) for p in e.get("loc", ())], "msg": e.get("msg"), "type": e.get("type")}
        for e in errors
    ]
    return error_response(status, detail, code, errors=_clean(slim))


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return error_response(500, "internal server error; the details are in the server log")


async def _repository_error(_: Request, exc: Exception) -> JSONResponse:
    from app.storage import repository as repo

    if isinstance(exc, repo.NotFoundError):
        return error_response(404, str(exc), "not_found")
    if isinstance(exc, repo.ConflictError):
        return error_response(409, str(exc), exc.code)
    return error_response(422, str(exc), "validation_error")


def install_error_handlers(app: FastAPI) -> None:
    from app.storage.repository import RepositoryError

    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(RepositoryError, _repository_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(Exception, _unexpected)


class BodyTooLarge(StarletteHTTPException):
    """Raised while a body streams past its limit; an HTTPException so FastAPI re-raises it."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request body exceeds the limit of {limit} bytes")


class BodySizeLimitMiddleware:
    """Refuse request bodies over a limit with 413 JSON, before reading them whole.

    The declared ``Content-Length`` is checked first; a chunked body is counted as it
    streams and cut off at the limit. Multipart uploads get ``max_upload_bytes``, every
    other body ``max_json_bytes``.

    Starlette's own ``max_body_size`` (1.x) does not cover the same cases, so this stays:
    its refusal is a plain-text 413, not ``{detail, code}``; it has one limit per app or
    route, not per content type; and a declared ``Content-Length`` over the limit still
    runs the endpoint up to its first read. (The token is checked before any byte of a
    body is read by :class:`app.api.security.RequestGuard`, which runs first.)
    """

    def __init__(self, app: ASGIApp, max_upload_bytes: int, max_json_bytes: int) -> None:
        self.app = app
        self.max_upload_bytes = max_upload_bytes
        self.max_json_bytes = max_json_bytes

    def _limit(self, scope: Scope) -> int:
        headers = dict(scope.get("headers") or [])
        ctype = headers.get(b"content-type", b"").decode("latin-1").lower()
        return self.max_upload_bytes if ctype.startswith("multipart/") else self.max_json_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self._limit(scope)
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                n = int(declared)
            except ValueError:
                await error_response(400, "invalid Content-Length header")(scope, receive, send)
                return
            if n > limit:
                await self._too_large(limit)(scope, receive, send)
                return

        received = 0
        started = False

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except BodyTooLarge:
            if not started:
                await self._too_large(limit)(scope, receive, send)

    @staticmethod
    def _too_large(limit: int) -> JSONResponse:
        return error_response(
            413, f"request body exceeds the limit of {limit} bytes", "payload_too_large"
        )
