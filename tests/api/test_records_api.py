"""Records over real HTTP: the one-time login under a burst, reanalysis under a burst, and
what the audit log records (failed logins, refusals, push batches, completions).

The two bursts run against ``trackqa serve`` in its own process, with a real client per
request released together by a barrier, on SQLite and on PostgreSQL.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import httpx
import numpy as np

from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.jobs.analysis import analyze_session
from app.records import document_sha256
from app.storage import repository as repo
from app.storage.audit import verify_audit_log
from app.storage.engine import Database
from app.storage.models import AnalysisResult, ApiToken, AuditEvent
from tests.api.conftest import Api, make_tokens
from tests.api.test_sessions import _events, _setup, _start
from tests.cli.test_service import _read_login_url, _serve
from tests.db_factories import add_device


def _burst(n: int, call: Callable[[httpx.Client], httpx.Response]) -> list[httpx.Response]:
    """``n`` requests at once, each on its own connection."""
    barrier = threading.Barrier(n)
    out: list[httpx.Response | BaseException] = [RuntimeError("not run")] * n

    def run(i: int) -> None:
        with httpx.Client(timeout=120) as c:
            barrier.wait()
            try:
                out[i] = call(c)
            except BaseException as exc:  # reported below, with the others
                out[i] = exc

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    errors = [o for o in out if isinstance(o, BaseException)]
    assert not errors, errors
    return out  # type: ignore[return-value]


def _actions(db: Database, action: str) -> list[AuditEvent]:
    with db.session() as s:
        return list(s.query(AuditEvent).filter(AuditEvent.action == action))


def test_parallel_logins_with_the_one_time_token_issue_exactly_one_cookie(db_url: str) -> None:
    n = 24
    with _serve(db_url) as (base, lines, proc):
        url = _read_login_url(proc, lines)
        assert url is not None, lines
        token = url.split("?token=", 1)[1]
        answers = _burst(n, lambda c: c.post(f"{base}/api/v1/auth/login", json={"token": token}))
    codes = sorted(r.status_code for r in answers)
    assert codes == [200] + [401] * (n - 1), codes
    winner = next(r for r in answers if r.status_code == 200)
    assert "trackqa_session=" in winner.headers["set-cookie"]
    assert all(r.json()["code"] == "invalid_token" for r in answers if r.status_code == 401)
    db = Database(db_url)
    try:
        with db.session() as s:
            assert s.query(ApiToken).filter(ApiToken.kind == "cookie").count() == 1
        assert len(_actions(db, "auth.login")) == 1
        failed = _actions(db, "auth.login_failed")
        assert len(failed) == n - 1
        # Lost the race at the conditional UPDATE, or came after the winner's commit.
        assert {e.detail["reason"] for e in failed} <= {
            "one-time token already used",
            "unknown, expired or revoked token",
        }
        with db.session() as s:
            report = verify_audit_log(s)
        assert report.ok, report.message
    finally:
        db.dispose()


def test_parallel_reanalysis_leaves_exactly_one_current_result(db_url: str) -> None:
    n = 8
    db = Database(db_url)
    try:
        sim = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=5)
        with db.transaction() as s:
            dev = add_device(s)
            sess = repo.create_session(
                s, device_id=dev.id, profile_name="srs", profile_version=1, status="completed",
                protocol_name="daily-quick", protocol_version=1,
            )  # fmt: skip
            repo.save_raw(s, sess.id, sim.poses, sim.frames)
            sid = sess.id
        with db.transaction() as s:
            first = analyze_session(s, sid).id
        tokens, _ = make_tokens(db)
        auth = {"Authorization": f"Bearer {tokens['physicist']}"}
        with _serve(db_url) as (base, _lines, _proc):
            path = f"{base}/api/v1/sessions/{sid}/reanalyze"
            answers = _burst(n, lambda c: c.post(path, headers=auth, json={}))
            assert [r.status_code for r in answers] == [201] * n, [r.text for r in answers]
            current = httpx.get(f"{base}/api/v1/sessions/{sid}/result", headers=auth).json()
        with db.session() as s:
            rows = repo.list_results(s, sid)
        assert len(rows) == n + 1  # every result kept
        assert first in [r.id for r in rows]
        flags = [r.is_current for r in rows]
        assert sum(flags) == 1, flags
        # The last one to commit is current, and it is the newest.
        assert rows[-1].is_current
        assert current["content_sha256"] == rows[-1].content_sha256
        assert document_sha256(current) == current["content_sha256"]
        assert {r.json()["id"] for r in answers} == {r.id for r in rows[1:]}
    finally:
        db.dispose()


# --------------------------------------------------------------------------- what is audited


def test_failed_logins_and_refusals_are_audited(api: Api) -> None:
    r = api.client.post("/api/v1/auth/login", json={"token": "tqa_not-a-token"})
    assert r.status_code == 401
    failed = _actions(api.db, "auth.login_failed")
    assert len(failed) == 1 and failed[0].user_id is None
    assert failed[0].detail["reason"] == "unknown, expired or revoked token"
    assert "tqa_not-a-token" not in str(failed[0].detail)  # never the secret itself

    r = api.post("/api/v1/devices", "viewer", json={"name": "x", "kind": "ir"})
    assert r.status_code == 403
    r = api.get("/api/v1/audit", "operator")
    assert r.status_code == 403
    # A cross-site change riding on an admin's cookie is refused before any route runs.
    login = api.client.post("/api/v1/auth/login", json={"token": api.tokens["admin"]})
    assert login.status_code == 200
    r = api.client.post("/api/v1/devices", json={"name": "csrf", "kind": "ir"},
                        headers={"Origin": "http://evil.example"})  # fmt: skip
    assert r.status_code == 403 and r.json()["code"] == "cross_site"
    api.client.cookies.clear()
    denied = _actions(api.db, "access.denied")
    assert [(e.user_id, e.detail["method"], e.detail["path"]) for e in denied] == [
        (api.users["viewer"], "POST", "/api/v1/devices"),
        (api.users["operator"], "GET", "/api/v1/audit"),
        (api.users["admin"], "POST", "/api/v1/devices"),
    ]
    assert denied[-1].detail["code"] == "cross_site"
    with api.db.session() as s:
        assert verify_audit_log(s).ok


def test_every_push_batch_is_audited(api: Api) -> None:
    d = api.post("/api/v1/devices", "physicist", json={"name": "pushed", "kind": "ir"})
    dev = d.json()["id"]
    for k in range(3):
        t = np.arange(5) * 0.02 + k
        rows = [{"t_s": float(x), "valid": 1, "x_mm": 1.0, "y_mm": 2.0, "z_mm": 3.0,
                 "qw": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0} for x in t]  # fmt: skip
        body = {"schema": "trackqa.push/1", "device": "t", "frames": rows}
        r = api.post(f"/api/v1/devices/{dev}/frames", "operator", json=body)
        assert r.status_code == 202, r.text
    pushes = _actions(api.db, "device.push")
    assert [e.detail["n_frames"] for e in pushes] == [5, 5, 5]
    assert [e.detail["first_t_s"] for e in pushes] == [0.0, 1.0, 2.0]
    assert all(e.user_id == api.users["operator"] for e in pushes)


def test_a_completed_acquisition_and_its_result_are_audited(api_worker: Api) -> None:
    api = api_worker
    dev, ph = _setup(api)
    sid = _start(api, dev, ph)["id"]
    final = list(_events(api, sid))[-1][1]
    assert final["status"] == "completed", final
    result = api.get(f"/api/v1/sessions/{sid}/result").json()
    with api.db.session() as s:
        events = list(
            s.query(AuditEvent)
            .filter(AuditEvent.entity == "session", AuditEvent.entity_id == str(sid))
            .order_by(AuditEvent.id)
        )
        res = s.get(AnalysisResult, final["result_id"])
        assert res is not None
    by_action: dict[str, dict[str, Any]] = {e.action: e.detail for e in events}
    assert by_action["result.create"]["result_id"] == final["result_id"]
    assert by_action["result.create"]["content_sha256"] == res.content_sha256
    assert by_action["result.create"]["content_sha256"] == result["content_sha256"]
    assert by_action["session.completed"] == {
        "result_id": final["result_id"],
        "verdict": final["verdict"],
    }
    listed = api.get(f"/api/v1/sessions/{sid}/results").json()
    assert listed[0]["content_sha256"] == result["content_sha256"]
