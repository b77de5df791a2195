"""Text that can be stored and sent back: valid Unicode, no NUL, no control characters.

A lone surrogate (``"\\ud800"``, which JSON can escape) cannot be encoded as UTF-8, so
neither a database nor a JSON answer can carry it; PostgreSQL refuses NUL in text. Every
layer that takes text from outside checks it with :func:`check_text`.
"""

from __future__ import annotations

import re

#: Controls other than tab, newline and carriage return; DEL; every surrogate code point.
_BAD_TEXT_RE = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\x7f\ud800-\udfff]")


def check_text(value: str) -> str:
    """``value`` if it is valid Unicode without NUL or control characters, else ValueError."""
    m = _BAD_TEXT_RE.search(value)
    if m is not None:
        c = ord(m.group())
        if 0xD800 <= c <= 0xDFFF:
            raise ValueError(
                f"lone surrogate U+{c:04X} at character {m.start()} is not valid Unicode"
            )
        raise ValueError(f"control character U+{c:04X} at character {m.start()} is not allowed")
    return value
