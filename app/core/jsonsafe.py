"""JSON in and out: the one cleaner that documents, records and audit details all pass
through, and the one check of an object's field names that user definitions pass."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np


def plain_json(value: Any) -> Any:
    """``value`` as JSON gives it back: numpy values made Python ones, NaN/inf made None
    (JSON has no NaN, and PostgreSQL's json type refuses it: documents store "not
    measured" as null), tuples made lists, keys and enum members made plain strings.
    What is stored is then exactly what was hashed."""
    if isinstance(value, dict):
        return {str(k): plain_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain_json(value.tolist())
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, str):
        return str(value)  # a StrEnum member or numpy string becomes a plain str
    return value


def check_fields(
    data: Any,
    allowed: Iterable[str],
    what: str,
    error: type[Exception] = ValueError,
    not_object: str | None = None,
) -> dict[str, Any]:
    """``data`` if it is an object with no field outside ``allowed``; else ``error`` with
    ``not_object`` (default "a WHAT must be an object") or "WHAT: unknown field 'x'",
    naming the first unknown field in sorted order so the message is stable."""
    if not isinstance(data, dict):
        raise error(not_object or f"a {what} must be an object")
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise error(f"{what}: unknown field {unknown[0]!r}")
    return data
