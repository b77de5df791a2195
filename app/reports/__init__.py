"""Session reports: a PDF per session for the service, the CLI and notebooks.

This package sits beside the storage layer: it imports ``app.core`` only, and reads plain
result documents (the JSON of ``docs/architecture.md``) plus a little context (device,
site, sign-off), so the same report comes from the API, ``trackqa analyze --pdf`` and
``TrackingQA.publish_pdf``. reportlab and matplotlib are imported when a report is drawn,
never at import time.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any


def canonical_json(value: Any) -> str:
    """The JSON text of ``value`` that is hashed: sorted keys, no spaces, ASCII only."""
    return json.dumps(
        value, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )


def document_sha256(document: dict[str, Any]) -> str:
    """A result document's content hash: its stored ``content_sha256`` when it has one,
    else SHA-256 of its canonical JSON without that key (the same rule)."""
    stored = document.get("content_sha256")
    if isinstance(stored, str) and len(stored) == 64:
        return stored
    body = {k: v for k, v in document.items() if k != "content_sha256"}
    return hashlib.sha256(canonical_json(body).encode("ascii")).hexdigest()
