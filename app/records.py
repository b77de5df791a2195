"""The record hash: one canonical JSON text, and its SHA-256, for everything that is hashed.

A result document's ``content_sha256`` and an audit event's ``hash`` are SHA-256 of the
canonical JSON of their content (:func:`canonical_json`: sorted keys, no spaces, ASCII
only, no NaN). The storage computes them when a record is written, the report prints the
document's, a sign-off records the hash of what was signed, and ``trackqa audit verify``
recomputes them all (docs/records.md).

:func:`document_sha256` always recomputes: the ``content_sha256`` a document carries is
what it *claims*, and a claim is never taken for the hash. :func:`document_fault` says
why a stored document is not the record it claims to be.

Standard library only, so that every layer that writes or reads a record may use it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from typing import Any

#: The key of a result document that carries its content hash (left out of the hash).
CONTENT_KEY = "content_sha256"


def canonical_json(value: Any) -> str:
    """The one JSON text of ``value`` that is hashed: sorted keys, no spaces, ASCII only."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=False)  # fmt: skip


def sha256_hex(value: Any) -> str:
    """SHA-256 of :func:`canonical_json` of ``value``, as 64 hex digits."""
    return hashlib.sha256(canonical_json(value).encode("ascii")).hexdigest()


def document_sha256(document: Mapping[str, Any]) -> str:
    """The content hash of a result document, computed from its content: SHA-256 of its
    canonical JSON without the ``content_sha256`` key itself (whatever that key says)."""
    return sha256_hex({k: v for k, v in document.items() if k != CONTENT_KEY})


def document_fault(document: Mapping[str, Any], recorded_sha256: str | None) -> str | None:
    """Why a stored ``document`` is not the record whose hash is ``recorded_sha256`` (the
    result row's ``content_sha256``), or None when it is.

    The answer completes "result N ...": it has no content hash, was edited (its content
    no longer gives the recorded hash), or carries a content hash that is not its own.
    """
    if recorded_sha256 is None:
        return "has no content hash"
    if document_sha256(document) != recorded_sha256:
        return "was edited"
    if document.get(CONTENT_KEY) not in (None, recorded_sha256):
        return "carries a content hash that is not its own"
    return None
