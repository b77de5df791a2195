"""The OpenAPI schema, told truthfully: every error an operation can answer, in its real shape.

FastAPI documents only a success response and its own ``HTTPValidationError`` 422, but
every refusal here is the ``{detail, code}`` document of :mod:`app.api.errors`. This module
derives, from each route itself, which refusals it can give:

* ``401`` when it authenticates; ``403`` when it needs more than the viewer role or changes
  state (a cookie-authenticated change from another site is refused, :mod:`app.api.security`);
* ``404`` when it has path parameters (the thing they name may not exist);
* ``422`` when it takes any parameter or body;
* ``400`` (malformed body) and ``413`` (too large) when it takes a body;

and adds the statuses a route declares itself in ``responses=`` (``409``, ``429``, ``503``).
Every 4xx/5xx response is given the :class:`ErrorOut` schema, which replaces FastAPI's.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from fastapi import FastAPI
from fastapi.dependencies.models import Dependant
from fastapi.openapi.utils import get_openapi
from fastapi.routing import APIRoute
from pydantic import BaseModel, Field

from app.api.errors import iter_routes

_REF = "#/components/schemas/"
_UNSAFE = {"POST", "PUT", "PATCH", "DELETE"}
DESCRIPTIONS = {
    400: "Malformed request: the body is not valid JSON, or a header is invalid",
    401: "Not authenticated: no token, or an invalid, expired or revoked one",
    403: "Authenticated, but the role is too low, or a cookie request came from another site",
    404: "The resource named in the path does not exist",
    409: "Conflicts with the current state (a duplicate name, a busy phantom, data in use)",
    413: "The request body exceeds the configured size limit",
    422: "A parameter or the body is invalid; `errors` lists each problem",
    429: "Too much data waiting; slow down and retry",
    503: "The service part this needs (the session worker) is not running",
}


class ErrorItem(BaseModel):
    """One problem found by request validation."""

    loc: list[str] = Field(description="where: 'body', 'query', 'path', then field names")
    msg: str | None = None
    type: str | None = None


class ErrorOut(BaseModel):
    """Every refusal: one clear line and a machine-readable code."""

    detail: str = Field(description="what is wrong, in one line")
    code: str = Field(description="a stable slug, e.g. not_found, validation_error, conflict")
    errors: list[ErrorItem] | None = Field(
        default=None, description="validation errors only: each problem found"
    )
    session_id: int | None = Field(
        default=None, description="analysis_failed only: the session that keeps the raw data"
    )


def errors(*statuses: int, **described: str) -> dict[int | str, dict[str, Any]]:
    """A route's ``responses=`` for refusals it gives beyond the derived ones.

    ``errors(409, 503)`` uses the standard descriptions; ``errors(s409="...")`` a specific one.
    """
    out: dict[int | str, dict[str, Any]] = {
        s: {"model": ErrorOut, "description": DESCRIPTIONS.get(s, "Error")} for s in statuses
    }
    for key, text in described.items():
        out[int(key.removeprefix("s"))] = {"model": ErrorOut, "description": text}
    return out


def _dependencies(dep: Dependant) -> Iterator[Dependant]:
    yield dep
    for sub in dep.dependencies:
        yield from _dependencies(sub)


def _error_statuses(route: Any, method: str) -> set[int]:
    from app.api.deps import get_current_user

    deps = list(_dependencies(route.dependant))
    calls = {d.call for d in deps}
    roles = {getattr(d.call, "required_role", None) for d in deps} - {None}
    path_params = any(d.path_params for d in deps)
    other_params = any(d.query_params or d.header_params or d.cookie_params for d in deps)
    has_body = route.body_field is not None or "requestBody" in (route.openapi_extra or {})
    out: set[int] = set()
    if get_current_user in calls:
        out.add(401)
        if roles - {"viewer"} or method in _UNSAFE:
            out.add(403)
    elif method in _UNSAFE:
        out.add(403)  # the cross-site check applies to every cookie-carrying change
    if path_params:
        out |= {404, 422}
    if other_params:
        out.add(422)
    if has_body:
        out |= {400, 413, 422}
    return out


def _error_content() -> dict[str, Any]:
    return {"application/json": {"schema": {"$ref": f"{_REF}ErrorOut"}}}


def build_openapi(app: FastAPI) -> dict[str, Any]:
    schema = get_openapi(
        title=app.title,
        version=app.version,
        description=app.description,
        routes=app.routes,
    )
    schemas = schema.setdefault("components", {}).setdefault("schemas", {})
    for name in ("HTTPValidationError", "ValidationError"):
        schemas.pop(name, None)
    defs = ErrorOut.model_json_schema(ref_template=_REF + "{model}")
    schemas.update(defs.pop("$defs", {}))
    schemas["ErrorOut"] = defs
    for route in iter_routes(app.routes):
        original = getattr(route, "original_route", route)
        if not isinstance(original, APIRoute) or not route.include_in_schema:
            continue
        item = schema["paths"].get(route.path_format, {})
        for method in route.methods:
            op = item.get(method.lower())
            if op is None:
                continue
            responses = op.setdefault("responses", {})
            for status in sorted(_error_statuses(route, method)):
                responses.setdefault(str(status), {"description": DESCRIPTIONS[status]})
            for status, resp in responses.items():
                if status[:1] in "45":
                    resp["content"] = _error_content()
            # a hand-written request body (openapi_extra) keeps its models in components
            for media in op.get("requestBody", {}).get("content", {}).values():
                schemas.update(media.get("schema", {}).pop("$defs", {}))
    return schema


def install_openapi(app: FastAPI) -> None:
    """Replace ``app.openapi`` with :func:`build_openapi` (computed once, then cached)."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = build_openapi(app)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
