"""Review and sign-off over HTTP, on SQLite and PostgreSQL: approve, reject, the refusal
of one's own session, the lock after sign-off, a reanalysis that needs a new review, the
review filter, append-only records, and the PDF report of a session."""

from __future__ import annotations

import hashlib
import io
import json
from typing import Any

import pytest
from sqlalchemy import inspect, text
from sqlalchemy.exc import DBAPIError, IntegrityError

from app.core.protocols import BUILTIN_PROTOCOLS
from app.core.simulator import SimulatedSession, simulate_session
from app.jobs.analysis import analyze_session
from app.records import document_sha256
from app.storage import repository as repo
from app.storage.hooks import ImmutableRowError
from app.storage.models import AnalysisResult, ResultReview
from tests.api.conftest import Api
from tests.db_factories import add_device

S = "/api/v1/sessions"


@pytest.fixture(scope="module")
def recording() -> SimulatedSession:
    return simulate_session(BUILTIN_PROTOCOLS["daily-quick"], "polaris-like", seed=12)


def _session(
    api: Api, rec: SimulatedSession, ran_by: str = "operator", *, analysed: bool = True
) -> int:
    """A stored session with the recording's raw data, analysed like the worker does."""
    with api.db.transaction() as s:
        n = s.execute(text("SELECT count(*) FROM devices")).scalar_one()
        dev = add_device(s, name=f"Polaris {n}", serial=f"P9-{n:04d}", vendor="NDI")
        sess = repo.create_session(
            s,
            device_id=dev.id,
            profile_name="srs",
            profile_version=1,
            protocol_name="daily-quick",
            protocol_version=1,
            requested_by_id=api.users[ran_by],
            source="import",
            status="completed" if analysed else "failed",
        )
        repo.save_raw(s, sess.id, rec.poses, rec.frames)
        if analysed:
            analyze_session(s, sess.id)
        return sess.id


def _review(api: Api, sid: int, role: str, decision: str, comment: str = "", **kw: Any):
    return api.post(
        f"{S}/{sid}/review", role, json={"decision": decision, "comment": comment, **kw}
    )


def _ids(api: Api, review: str) -> set[int]:
    r = api.get(f"{S}?review={review}&limit=500", "viewer")
    assert r.status_code == 200, r.text
    return {x["id"] for x in r.json()["items"]}


def _audit(api: Api, sid: int) -> list[dict[str, Any]]:
    r = api.get(f"/api/v1/audit?entity=session&entity_id={sid}&limit=100", "admin")
    assert r.status_code == 200, r.text
    return r.json()["items"]


def test_approve_signs_the_current_result_and_is_audited(
    api: Api, recording: SimulatedSession
) -> None:
    sid = _session(api, recording)
    s = api.get(f"{S}/{sid}", "viewer").json()
    assert s["review"] == "unreviewed" and s["reviewed_by_name"] is None
    assert sid in _ids(api, "unreviewed")

    r = _review(api, sid, "physicist", "approve", "  checked against the logbook  ")
    assert r.status_code == 201, r.text
    rec = r.json()
    assert rec["decision"] == "approve" and rec["result_id"] == s["result_id"]
    assert rec["comment"] == "checked against the logbook"
    assert rec["user_name"] == "physicist-user" and rec["own_work"] is False
    # The sign-off names the content it covers.
    doc = api.get(f"{S}/{sid}/result", "viewer").json()
    from app.records import document_sha256

    assert rec["result_sha256"] == document_sha256(doc)

    s = api.get(f"{S}/{sid}", "viewer").json()
    assert s["review"] == "approved" and s["reviewed_by_name"] == "physicist-user"
    assert s["reviewed_at"] is not None
    assert sid in _ids(api, "approved") and sid not in _ids(api, "unreviewed")
    events = [e for e in _audit(api, sid) if e["action"] == "result.approve"]
    assert len(events) == 1
    assert events[0]["user_id"] == api.users["physicist"]
    assert events[0]["detail"]["result_id"] == s["result_id"]
    assert events[0]["detail"]["comment"] == "checked against the logbook"


def test_reject_needs_a_comment_and_sets_the_state(api: Api, recording: SimulatedSession) -> None:
    sid = _session(api, recording)
    r = _review(api, sid, "physicist", "reject")
    assert r.status_code == 422 and r.json()["code"] == "validation_error", r.text
    assert "rejection needs" in r.json()["detail"]
    r = _review(api, sid, "admin", "reject", "marker loose on the phantom, repeat")
    assert r.status_code == 201, r.text
    s = api.get(f"{S}/{sid}", "viewer").json()
    assert s["review"] == "rejected" and s["reviewed_by_name"] == "admin-user"
    assert sid in _ids(api, "rejected") and sid not in _ids(api, "approved")
    assert [e["action"] for e in _audit(api, sid)].count("result.reject") == 1


def test_roles_below_physicist_may_not_sign(api: Api, recording: SimulatedSession) -> None:
    sid = _session(api, recording, ran_by="admin")
    for role in ("viewer", "operator"):
        r = _review(api, sid, role, "approve")
        assert r.status_code == 403 and r.json()["code"] == "forbidden", (role, r.text)
    assert api.get(f"{S}/{sid}", "viewer").json()["review"] == "unreviewed"
    assert api.get(f"{S}/{sid}/reviews", "viewer").json() == []


def test_approving_your_own_session_needs_the_permission(
    api: Api, recording: SimulatedSession
) -> None:
    sid = _session(api, recording, ran_by="physicist")
    r = _review(api, sid, "physicist", "approve", "looks fine")
    assert r.status_code == 403 and r.json()["code"] == "own_session", r.text
    assert "may approve own" in r.json()["detail"]
    assert api.get(f"{S}/{sid}", "viewer").json()["review"] == "unreviewed"
    assert not [e for e in _audit(api, sid) if e["action"] == "result.approve"]
    # The refusal itself is in the audit log.
    denied = api.get(f"/api/v1/audit?entity=user&entity_id={api.users['physicist']}&limit=50",
                     "admin").json()["items"]  # fmt: skip
    mine = [e for e in denied if e["action"] == "access.denied"]
    assert mine and mine[0]["detail"]["reason"] == "approving own session"
    assert mine[0]["detail"]["session_id"] == sid

    # The flag is off by default and an admin's to give.
    me = api.get("/api/v1/users?limit=100", "admin").json()["items"]
    assert next(u for u in me if u["id"] == api.users["physicist"])["may_approve_own"] is False
    r = api.patch(
        f"/api/v1/users/{api.users['physicist']}", "physicist", json={"may_approve_own": True}
    )
    assert r.status_code == 403
    r = api.patch(
        f"/api/v1/users/{api.users['physicist']}", "admin", json={"may_approve_own": True}
    )
    assert r.status_code == 200 and r.json()["may_approve_own"] is True
    r = _review(api, sid, "physicist", "approve", "weekend, alone on site")
    assert r.status_code == 201, r.text
    assert r.json()["own_work"] is True
    assert api.get(f"{S}/{sid}", "viewer").json()["review"] == "approved"


def test_a_reanalysis_of_your_making_counts_as_your_own(
    api: Api, recording: SimulatedSession
) -> None:
    sid = _session(api, recording, ran_by="operator")
    r = api.post(f"{S}/{sid}/reanalyze", "physicist", json={"method": "sequential"})
    assert r.status_code == 201, r.text
    r = _review(api, sid, "physicist", "approve")
    assert r.status_code == 403 and r.json()["code"] == "own_session"
    assert _review(api, sid, "admin", "approve").status_code == 201


def test_a_signed_result_is_locked_and_comments_are_appended(
    api: Api, recording: SimulatedSession
) -> None:
    sid = _session(api, recording)
    assert _review(api, sid, "physicist", "approve", "ok").status_code == 201
    for role, decision in (("admin", "approve"), ("physicist", "reject")):
        r = _review(api, sid, role, decision, "second opinion")
        assert r.status_code == 409 and r.json()["code"] == "locked", r.text
        assert "already signed" in r.json()["detail"]
    c = api.post(f"{S}/{sid}/comments", "operator", json={"comment": "phantom re-levelled after"})
    assert c.status_code == 201 and c.json()["decision"] == "comment", c.text
    c2 = api.post(f"{S}/{sid}/comments", "viewer", json={"comment": "x"})
    assert c2.status_code == 403
    records = api.get(f"{S}/{sid}/reviews", "viewer").json()
    assert [(x["decision"], x["comment"]) for x in records] == [
        ("approve", "ok"),
        ("comment", "phantom re-levelled after"),
    ]
    assert api.get(f"{S}/{sid}", "viewer").json()["review"] == "approved"

    # Records are never edited or deleted: the ORM refuses, and below it the database.
    with api.db.session() as s:
        row = s.get(ResultReview, records[0]["id"])
        assert row is not None
        row.comment = "edited"
        with pytest.raises(ImmutableRowError):
            s.flush()
        s.rollback()
        s.delete(s.get(ResultReview, records[0]["id"]))
        with pytest.raises(ImmutableRowError):
            s.flush()
        s.rollback()
    for sql, verb in (
        ("UPDATE result_reviews SET comment = 'edited'", "never updated"),
        ("DELETE FROM result_reviews", "never deleted"),
    ):
        with api.db.engine.connect() as conn, pytest.raises(DBAPIError, match=verb):
            conn.execute(text(sql))
    # One sign-off per result, even from a writer that skips the checks (a race).
    with api.db.session() as s, pytest.raises(IntegrityError):
        s.add(
            ResultReview(
                result_id=records[0]["result_id"],
                session_id=sid,
                user_id=api.users["admin"],
                user_name="admin-user",
                user_role="admin",
                decision="reject",
                comment="race",
                own_work=False,
            )
        )
        s.flush()


def _plant_result(api: Api, sid: int, document: dict[str, Any], recorded: str) -> int:
    """Make a new current result of ``sid`` whose stored document and recorded hash the
    test chooses: how a document edited behind the database's back (or stored with a
    false ``content_sha256`` key) looks to the sign-off. Rows are only added."""
    with api.db.transaction() as s:
        old = repo.current_result(s, sid)
        assert old is not None
        cols = {a.key: getattr(old, a.key) for a in inspect(old).mapper.column_attrs}
        del cols["id"]
        old.is_current = False
        s.flush()
        row = AnalysisResult(**{**cols, "document": document, "content_sha256": recorded})
        s.add(row)
        s.flush()
        return row.id


def test_a_sign_off_records_the_documents_real_hash_never_its_claim(
    api: Api, recording: SimulatedSession
) -> None:
    sid = _session(api, recording)
    doc = api.get(f"{S}/{sid}/result", "viewer").json()
    real = hashlib.sha256(
        json.dumps(
            {k: v for k, v in doc.items() if k != "content_sha256"},
            sort_keys=True,
            separators=(",", ":"),
        ).encode("ascii")
    ).hexdigest()
    assert doc["content_sha256"] == real
    false_claim = "0" * 64
    edited = json.loads(json.dumps(doc))
    edited["verdict"]["status"] = "ok" if doc["verdict"]["status"] != "ok" else "action"
    for stored, fault in (
        ({**doc, "content_sha256": false_claim}, "carries a content hash that is not its own"),
        (edited, "was edited"),
    ):
        rid = _plant_result(api, sid, stored, real)
        for decision in ("approve", "reject"):
            r = _review(api, sid, "physicist", decision, "looks fine", result_id=rid)
            assert r.status_code == 409, r.text
            assert r.json()["code"] == "not_intact", r.text
            assert f"result {rid} of session {sid} {fault}" in r.json()["detail"]
        # A comment is no signature: it is kept, under the hash of the content as it is.
        c = api.post(f"{S}/{sid}/comments", "operator", json={"comment": "numbers look odd"})
        assert c.status_code == 201, c.text
        assert c.json()["result_sha256"] == document_sha256(stored) != false_claim
    assert [x["decision"] for x in api.get(f"{S}/{sid}/reviews", "viewer").json()] == [
        "comment",
        "comment",
    ]
    assert api.get(f"{S}/{sid}", "viewer").json()["review"] == "unreviewed"


def test_reanalysing_a_signed_session_needs_its_own_review(
    api: Api, recording: SimulatedSession
) -> None:
    sid = _session(api, recording)
    first = api.get(f"{S}/{sid}", "viewer").json()["result_id"]
    assert _review(api, sid, "physicist", "approve", "ok").status_code == 201
    r = api.post(f"{S}/{sid}/reanalyze", "admin", json={"method": "sequential"})
    assert r.status_code == 201, r.text
    second = r.json()["id"]
    s = api.get(f"{S}/{sid}", "viewer").json()
    assert s["result_id"] == second != first
    assert s["review"] == "unreviewed" and sid in _ids(api, "unreviewed")
    # A reviewer who looked at the old result cannot sign the new one by accident.
    r = _review(api, sid, "physicist", "approve", "ok", result_id=first)
    assert r.status_code == 409 and "not the current result" in r.json()["detail"]
    r = _review(api, sid, "physicist", "reject", "sequential differs", result_id=second)
    assert r.status_code == 201 and r.json()["result_id"] == second
    records = api.get(f"{S}/{sid}/reviews", "viewer").json()
    assert [(x["result_id"], x["decision"]) for x in records] == [
        (first, "approve"),
        (second, "reject"),
    ]
    assert api.get(f"{S}/{sid}", "viewer").json()["review"] == "rejected"


def test_the_review_filter_and_sessions_without_a_result(
    api: Api, recording: SimulatedSession
) -> None:
    waiting = _session(api, recording)
    approved = _session(api, recording)
    rejected = _session(api, recording)
    failed = _session(api, recording, analysed=False)
    assert _review(api, approved, "physicist", "approve").status_code == 201
    assert _review(api, rejected, "physicist", "reject", "no").status_code == 201
    assert _ids(api, "unreviewed") == {waiting}
    assert _ids(api, "approved") == {approved}
    assert _ids(api, "rejected") == {rejected}
    # A session without a result has no review state and cannot be signed.
    assert api.get(f"{S}/{failed}", "viewer").json()["review"] is None
    r = _review(api, failed, "physicist", "approve")
    assert r.status_code == 409 and r.json()["code"] == "no_result", r.text
    r = api.get(f"{S}?review=pending", "viewer")
    assert r.status_code == 422 and r.json()["code"] == "validation_error"
    assert _review(api, 99999, "physicist", "approve").status_code == 404


def test_the_source_and_verdict_filters_take_their_vocabularies_only(
    api: Api, recording: SimulatedSession
) -> None:
    sid = _session(api, recording)
    verdict = api.get(f"{S}/{sid}", "viewer").json()["verdict"]
    assert verdict in ("ok", "tolerance", "action")

    def listed(query: str) -> set[int]:
        r = api.get(f"{S}?{query}&limit=500", "viewer")
        assert r.status_code == 200, r.text
        return {x["id"] for x in r.json()["items"]}

    assert sid in listed("source=import") and sid not in listed("source=acquisition")
    assert sid in listed(f"verdict={verdict}")
    assert all(
        sid not in listed(f"verdict={v}") for v in ("ok", "tolerance", "action") if v != verdict
    )
    for query, field, allowed in (
        ("source=Import", "source", "'acquisition' or 'import'"),
        ("source=import%0A", "source", "'acquisition' or 'import'"),
        ("verdict=ok|action", "verdict", "'ok', 'tolerance' or 'action'"),
        ("verdict=" + "x" * 5000, "verdict", "'ok', 'tolerance' or 'action'"),
    ):
        r = api.get(f"{S}?{query}", "viewer")
        assert r.status_code == 422 and r.json()["code"] == "validation_error", (query, r.text)
        assert field in r.json()["detail"] and allowed in r.json()["detail"], r.text


def test_hostile_review_bodies_get_precise_422s(api: Api, recording: SimulatedSession) -> None:
    sid = _session(api, recording)
    url = f"{S}/{sid}/review"
    bodies: list[Any] = [
        {"decision": "approve", "comment": "x" * 2001},
        {"decision": "approve", "comment": "nul\u0000byte"},
        {"decision": "approve", "comment": "bell\u0007"},
        {"decision": "maybe"},
        {"decision": "approve", "signed_by": "someone else"},
        {"decision": "approve", "comment": ["a", "list"]},
        {"decision": "approve", "result_id": 0},
        {},
    ]
    for body in bodies:
        r = api.post(url, "physicist", json=body)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["code"] == "validation_error" and r.json()["detail"], body
    # A lone surrogate cannot come from json=; send the raw escape.
    raw = b'{"decision": "approve", "comment": "half \\ud800 pair"}'
    r = api.post(url, "physicist", content=raw, headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert r.json()["code"] == "validation_error" and r.json()["detail"].startswith("comment")
    # Nothing was recorded.
    assert api.get(f"{S}/{sid}/reviews", "viewer").json() == []
    assert api.get(f"{S}/{sid}", "viewer").json()["review"] == "unreviewed"


def test_the_report_pdf_holds_the_session_and_its_sign_off(
    api: Api, recording: SimulatedSession
) -> None:
    from pypdf import PdfReader

    sid = _session(api, recording)
    s = api.get(f"{S}/{sid}", "viewer").json()
    assert _review(api, sid, "physicist", "approve", "fine").status_code == 201
    doc = api.get(f"{S}/{sid}/result", "viewer").json()
    r = api.get(f"{S}/{sid}/report.pdf", "viewer")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/pdf"
    assert f"session-{sid}-report.pdf" in r.headers["content-disposition"]
    reader = PdfReader(io.BytesIO(r.content))
    body = "\n".join(page.extract_text() for page in reader.pages)
    dev = api.get(f"/api/v1/devices/{s['device_id']}", "viewer").json()
    from app.records import document_sha256

    for want in (
        f"session {sid}",
        dev["name"],
        dev["serial"],
        "daily-quick v1",
        "Approved by physicist-user (physicist)",
        "fine",
        document_sha256(doc),
        f"trackqa {doc['software_version']}",
        "Table I",
        f"{doc['calibration']['lever_arm_mm']:.2f} mm",
        "u(δHN) (1σ)",
        f"Profile srs v{doc['verdict']['profile_version']}",
        "translation_action_mm",
    ):
        assert want in body, want
    verdict = {"ok": "OK", "tolerance": "TOLERANCE", "action": "ACTION"}
    assert verdict[doc["verdict"]["status"]] in body
    for row in doc["evaluation"]["table_i"]:
        assert f"{row['rmse']['si_mm']:.3f}" in body
    for pose in doc["evaluation"]["poses"]:
        assert pose["pose_id"] in body
    states = {p["angular_state"] for p in doc["evaluation"]["poses"]}
    images = [img for page in reader.pages for img in page.images]
    assert len(images) == len(states) > 1
    assert all(img.image.size[0] > 300 for img in images)

    # No result, no report; unknown session, 404; viewers may read it, nobody anonymous.
    failed = _session(api, recording, analysed=False)
    r = api.get(f"{S}/{failed}/report.pdf", "viewer")
    assert r.status_code == 404 and r.json()["code"] == "no_result"
    assert api.get(f"{S}/99999/report.pdf", "viewer").status_code == 404
    assert api.client.get(f"{S}/{sid}/report.pdf").status_code == 401
