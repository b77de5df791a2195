"""``current_document_json`` serves the stored JSON text, and means exactly
``{**document, "content_sha256": <stored hash>}`` for every kind of stored result."""

from __future__ import annotations

import json

from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.models import AnalysisResult
from tests.db_factories import add_device, fake_document


def _session(s, device_id: int) -> int:  # type: ignore[no-untyped-def]
    return repo.create_session(
        s, device_id=device_id, profile_name="srs", profile_version=1, source="import",
        status="completed",
    ).id  # fmt: skip


def _raw_result(s, session_id: int, document: dict, sha: str | None) -> None:  # type: ignore[no-untyped-def]
    """A row as an older version stored it, bypassing save_result."""
    s.add(
        AnalysisResult(
            session_id=session_id, software_version="0.0.9", method="joint",
            reference="intended", document=document, summary={}, verdict_status="ok",
            profile_name="srs", profile_version=1, profile_snapshot={}, is_current=True,
            content_sha256=sha,
        )
    )  # fmt: skip
    s.flush()


def test_the_served_text_is_the_document_with_its_stored_hash(db: Database) -> None:
    doc = fake_document([0.1, 0.2, 0.3, 0.01, 0.02, 0.03])
    doc["verdict"]["reasons"] = [{"message": 'a "quoted" content_sha256 ünïcode {}'}]
    with db.transaction() as s:
        dev = add_device(s).id
        fresh = _session(s, dev)
        repo.save_result(s, fresh, doc)
        older = _session(s, dev)
        _raw_result(s, older, doc, "ab" * 32)  # hash only beside the document
        tampered = _session(s, dev)
        _raw_result(s, tampered, {**doc, "content_sha256": "cd" * 32}, "ef" * 32)
        no_hash = _session(s, dev)
        _raw_result(s, no_hash, doc, None)
        empty = _session(s, dev)
        _raw_result(s, empty, {}, "01" * 32)
        # What an older version could store: a lone surrogate escape, unencodable text.
        surrogate = _session(s, dev)
        bad = {**doc, "verdict": {**doc["verdict"], "reasons": [{"message": "x\ud800"}]}}
        _raw_result(s, surrogate, bad, "23" * 32)
        missing = _session(s, dev)
    with db.session() as s:
        for sid in (fresh, older, tampered, no_hash, empty, surrogate):
            res = repo.current_result(s, sid)
            assert res is not None
            text = repo.current_document_json(s, sid)
            assert text is not None
            assert json.loads(text) == {**res.document, "content_sha256": res.content_sha256}
        fresh_res = repo.current_result(s, fresh)
        assert fresh_res is not None and fresh_res.content_sha256
        assert json.loads(repo.current_document_json(s, older) or "")["content_sha256"] == "ab" * 32
        assert json.loads(repo.current_document_json(s, tampered) or "")["content_sha256"] == (
            "ef" * 32
        )
        served = repo.current_document_json(s, surrogate) or ""
        served.encode("utf-8")  # sendable
        assert json.loads(served)["verdict"]["reasons"] == [{"message": "x\ufffd"}]
        assert repo.current_document_json(s, missing) is None
        assert repo.current_document_json(s, 10_000) is None
