"""The JSON columns as read back: every stored document can be sent again.

The engine (:func:`app.storage.engine.make_engine`) reads JSON columns with
:func:`safe_json_loads`; the repository's queries that read a column's text themselves use
it too, so both see the same value.
"""

from __future__ import annotations

import json
import re
from typing import Any

SURROGATE_ESCAPE_RE = re.compile(r"\\u[dD][89abAB]")


def _scrub(value: Any) -> Any:
    """``value`` with every lone surrogate replaced by U+FFFD (pairs become their character)."""
    if isinstance(value, str):
        return value.encode("utf-16", "surrogatepass").decode("utf-16", "replace")
    if isinstance(value, dict):
        return {_scrub(k): _scrub(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_scrub(v) for v in value]
    return value


def safe_json_loads(text: str | bytes) -> Any:
    """Read a stored JSON column so that it can always be sent back.

    A lone surrogate escape (``"\\ud800"``) is valid JSON but not encodable Unicode: one
    stored by an older version made every list that contained it fail. Such strings are
    read with U+FFFD in its place; the row itself is left as it is.
    """
    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    value = json.loads(text)
    return _scrub(value) if SURROGATE_ESCAPE_RE.search(text) else value
