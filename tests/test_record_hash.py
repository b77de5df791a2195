"""The record hash (app.records): recomputed from the content, never taken from a claim,
and defined once for storage, reports, the CLI and the sign-off."""

from __future__ import annotations

import hashlib
import math
import re
from pathlib import Path

import pytest

from app.records import canonical_json, document_fault, document_sha256, sha256_hex

APP = Path(__file__).resolve().parents[1] / "app"
DOC = {"schema": "trackqa.result/2", "verdict": {"status": "ok"}, "note": "café", "n": [1, 2.5]}
#: Written out by hand: sorted keys, no spaces, non-ASCII escaped.
DOC_TEXT = '{"n":[1,2.5],"note":"caf\\u00e9","schema":"trackqa.result/2","verdict":{"status":"ok"}}'
REAL = hashlib.sha256(DOC_TEXT.encode("ascii")).hexdigest()


def test_the_canonical_text_and_its_hash() -> None:
    assert canonical_json(DOC) == DOC_TEXT
    assert sha256_hex(DOC) == REAL
    with pytest.raises(ValueError):
        canonical_json({"x": math.nan})  # JSON has no NaN: a record never holds one


def test_a_documents_hash_is_recomputed_whatever_it_claims() -> None:
    assert document_sha256(DOC) == REAL
    assert document_sha256({**DOC, "content_sha256": REAL}) == REAL
    assert document_sha256({**DOC, "content_sha256": "0" * 64}) == REAL
    assert document_sha256({**DOC, "note": "cafe", "content_sha256": REAL}) != REAL


def test_what_is_wrong_with_a_stored_document() -> None:
    assert document_fault(DOC, REAL) is None
    assert document_fault({**DOC, "content_sha256": REAL}, REAL) is None
    assert document_fault(DOC, None) == "has no content hash"
    assert document_fault({**DOC, "note": "cafe"}, REAL) == "was edited"
    assert (
        document_fault({**DOC, "content_sha256": "0" * 64}, REAL)
        == "carries a content hash that is not its own"
    )


def test_the_hash_rule_is_defined_once_in_the_code() -> None:
    defs = re.compile(r"^\s*def (canonical_json|sha256_hex|document_sha256)\b", re.M)
    found: dict[str, list[str]] = {}
    for path in sorted(APP.rglob("*.py")):
        for m in defs.finditer(path.read_text(encoding="utf-8")):
            found.setdefault(m.group(1), []).append(str(path.relative_to(APP)))
    assert found == {
        "canonical_json": ["records.py"],
        "sha256_hex": ["records.py"],
        "document_sha256": ["records.py"],
    }, found
