"""``GET /overview`` answers, in one request, what the overview page asked for with
1 + 4 × devices: each device's newest completed session and its 30-day sparkline."""

from __future__ import annotations

import datetime as dt
from urllib.parse import quote

from app.storage import repository as repo
from app.storage.models import utcnow
from tests.api.conftest import Api
from tests.db_factories import add_device, fake_document

METRICS = ("max_rmse.lr_mm", "max_rmse.si_mm", "max_rmse.ap_mm")


def _seed(api: Api) -> dict[str, int]:
    now = utcnow()
    with api.db.transaction() as s:
        a = add_device(s, "a: daily").id
        b = add_device(s, "b: no sessions").id
        c = add_device(s, "c: retired", active=False).id

        def session(dev: int, days_ago: float, status: str = "completed") -> int:
            return repo.create_session(
                s, device_id=dev, profile_name="srs", profile_version=1, source="import",
                status=status, created_at=now - dt.timedelta(days=days_ago),
                requested_by_id=api.users["operator"],
            ).id  # fmt: skip

        for k, days_ago in enumerate((45, 29, 20, 10.5, 3, 1)):
            sid = session(a, days_ago)
            # The worst translational axis changes from day to day.
            rmse = [0.1 + 0.01 * k, 0.2 if k % 2 else 0.05, 0.15, 0.01, 0.02, 0.03]
            repo.save_result(s, sid, fake_document(rmse, "ok"))
            if k == 2:  # a re-analysis: only the current result counts
                rmse = [0.9, 0.05, 0.05, 0.01, 0.01, 0.01]
                repo.save_result(s, sid, fake_document(rmse, "tolerance"))
            if k == 4:  # a result without the SI value
                doc = fake_document([0.3, 0.0, 0.25, 0.01, 0.01, 0.01])
                del doc["evaluation"]["max_rmse"]["si_mm"]
                repo.save_result(s, sid, doc)
        session(a, 0.5, "failed")  # newer, but not completed
        session(a, 0.2, "running")
        repo.save_result(s, session(c, 2), fake_document([0.4] * 6, "ok"))
    return {"a": a, "b": b, "c": c}


def test_overview_equals_the_per_device_requests_it_replaces(api: Api) -> None:
    ids = _seed(api)
    r = api.get("/api/v1/overview?days=30", "viewer")
    assert r.status_code == 200, r.text
    body = r.json()
    since = body["since"]
    entries = body["items"]
    devices = api.get("/api/v1/devices", "viewer").json()["items"]
    assert [e["device"] for e in entries] == devices  # same rows, same order, same fields

    for entry in entries:
        dev = entry["device"]["id"]
        listed = api.get(
            f"/api/v1/sessions?device_id={dev}&status=completed&limit=1", "viewer"
        ).json()["items"]
        assert entry["last_completed"] == (listed[0] if listed else None)

        worst: dict[int, dict[str, object]] = {}
        for m in METRICS:
            trend = api.get(
                f"/api/v1/devices/{dev}/trends?metric={m}&from={quote(since)}", "viewer"
            ).json()
            for p in trend["points"]:
                if p["value"] is None:
                    continue
                prev = worst.get(p["session_id"])
                if prev is None or p["value"] > prev["value"]:
                    worst[p["session_id"]] = {
                        "session_id": p["session_id"], "at": p["at"], "value": p["value"],
                    }  # fmt: skip
        want = sorted(worst.values(), key=lambda p: (str(p["at"]), p["session_id"]))
        assert entry["spark"] == want

    a = next(e for e in entries if e["device"]["id"] == ids["a"])
    # Known truth: 5 sessions in the window; the re-analysed one shows its current 0.9;
    # the one without SI is the max of LR and AP.
    assert [p["value"] for p in a["spark"]] == [0.2, 0.9, 0.2, 0.3, 0.2]
    assert a["last_completed"]["verdict"] == "ok"
    assert a["last_completed"]["requested_by_name"] == "operator-user"
    b = next(e for e in entries if e["device"]["id"] == ids["b"])
    assert b["last_completed"] is None and b["spark"] == []

    active = api.get("/api/v1/overview?active=true", "viewer").json()["items"]
    assert [e["device"]["id"] for e in active] == [ids["a"], ids["b"]]
    longer = api.get("/api/v1/overview?days=60", "viewer").json()["items"]
    assert len(next(e for e in longer if e["device"]["id"] == ids["a"])["spark"]) == 6


def test_overview_needs_a_login_and_checks_its_window(api: Api) -> None:
    assert api.client.get("/api/v1/overview").status_code == 401
    for bad in ("0", "-1", "3661", "x"):
        r = api.get(f"/api/v1/overview?days={bad}", "viewer")
        assert r.status_code == 422, bad
        assert r.json()["code"] == "validation_error"
