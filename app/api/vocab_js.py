"""The frontend's copy of the vocabulary, made from the API's OpenAPI schema.

``frontend/js/vocab.js`` is this module's output (``trackqa schema vocab-js``); a test
regenerates it and fails when the checked-in file differs, so the browser never carries a
value set the server has changed. Everything in it is read from the published schema,
as any client of the API could: the enums of ``components.schemas``, the six-vector's
axis order from the result document's ``Six`` object, and the session statuses that end
a session from ``SessionStatus``'s ``x-terminal``.
"""

from __future__ import annotations

import json
from typing import Any

#: The enums the frontend uses, by their OpenAPI component names.
ENUMS: tuple[str, ...] = (
    "SessionStatus",
    "SessionSource",
    "VerdictStatus",
    "ReviewState",
    "ReviewDecision",
    "Role",
    "DeviceKind",
    "Attachment",
    "CalibrationMethod",
    "Reference",
    "Phase",
    "ScheduleKind",
    "DueStatus",
)

HEADER = """\
// The API's vocabulary, generated from its OpenAPI schema by `trackqa schema vocab-js`.
// Do not edit: a test regenerates it and fails when this file differs.
"""


def openapi_schema() -> dict[str, Any]:
    """The OpenAPI schema the server publishes at /api/v1/openapi.json."""
    from app.api import create_app
    from app.settings import Settings

    return create_app(Settings(database_url="sqlite://")).openapi()


def vocab_js(schema: dict[str, Any] | None = None) -> str:
    """The text of frontend/js/vocab.js for ``schema`` (default: this server's)."""
    comps = (schema or openapi_schema())["components"]["schemas"]

    def frozen(values: list[str]) -> str:
        return f"Object.freeze({json.dumps(values)})"

    lines = [HEADER]
    for name in ENUMS:
        enum = comps[name]["enum"]
        lines.append(f"export const {name} = {frozen(enum)};")
    lines.append(
        f"/** Statuses a session ends in. */\n"
        f"export const TERMINAL_STATUSES = {frozen(comps['SessionStatus']['x-terminal'])};"
    )
    lines.append(
        "/** The six-vector's components, in order. */\n"
        f"export const AXES = {frozen(list(comps['Six']['properties']))};"
    )
    return "\n".join(lines) + "\n"
