"""Schedules, ``GET /due``, the overview summary, device run defaults, protocol durations
and the sessions filters, on SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt
import json
from typing import Any

import pytest
from sqlalchemy import select

from app.core.duration import expected_duration
from app.core.protocols import get_protocol
from app.storage import repository as repo
from app.storage.models import AuditEvent, QASession, Schedule, utcnow
from tests.api.conftest import Api
from tests.db_factories import add_device, add_phantom, fake_document

DAY = dt.timedelta(days=1)


def _session(api: Api, device_id: int, days_ago: float, *, status: str = "completed",
             protocol: str | None = "daily-quick", verdict: str | None = "ok") -> int:  # fmt: skip
    with api.db.transaction() as s:
        sid = repo.create_session(
            s, device_id=device_id, profile_name="srs", profile_version=1, source="import",
            status=status, protocol_name=protocol, created_at=utcnow() - days_ago * DAY,
        ).id  # fmt: skip
        if verdict is not None:
            repo.save_result(s, sid, fake_document([0.1] * 6, verdict))
    return sid


def _device(api: Api, name: str, **kw: Any) -> int:
    with api.db.transaction() as s:
        return add_device(s, name, **kw).id


def _due(api: Api, **params: Any) -> dict[str, Any]:
    r = api.get("/api/v1/due", "viewer", params=params)
    assert r.status_code == 200, r.text
    return r.json()


def _by_device(due: dict[str, Any]) -> dict[int, list[dict[str, Any]]]:
    out: dict[int, list[dict[str, Any]]] = {}
    for item in due["items"]:
        out.setdefault(item["device_id"], []).append(item)
    return out


def test_schedule_crud_is_audited_with_before_and_after(api: Api) -> None:
    dev = _device(api, "polaris")
    r = api.post(f"/api/v1/devices/{dev}/schedules", "physicist",
                 json={"name": "Weekly full", "kind": "weekly", "window_days": 2,
                       "protocol_name": "paper-2016"})  # fmt: skip
    assert r.status_code == 201, r.text
    sch = r.json()
    assert (sch["kind"], sch["window_days"], sch["every_n_days"]) == ("weekly", 2, None)
    r = api.patch(f"/api/v1/schedules/{sch['id']}", "admin",
                  json={"kind": "interval", "every_n_days": 3})  # fmt: skip
    assert r.status_code == 200, r.text
    assert (r.json()["kind"], r.json()["every_n_days"], r.json()["window_days"]) == (
        "interval", 3, 2)  # fmt: skip
    # Back to monthly: every_n_days is dropped with the interval kind.
    r = api.patch(f"/api/v1/schedules/{sch['id']}", "physicist", json={"kind": "monthly"})
    assert r.status_code == 200 and r.json()["every_n_days"] is None, r.text
    listed = api.get(f"/api/v1/devices/{dev}/schedules", "viewer").json()
    assert [x["id"] for x in listed] == [sch["id"]]
    assert api.delete(f"/api/v1/schedules/{sch['id']}", "physicist").status_code == 204
    assert api.get(f"/api/v1/schedules/{sch['id']}", "viewer").status_code == 404

    with api.db.session() as s:
        events = list(s.scalars(select(AuditEvent).where(AuditEvent.entity == "schedule")
                                .order_by(AuditEvent.id)))  # fmt: skip
    assert [e.action for e in events] == ["schedule.create", "schedule.update",
                                          "schedule.update", "schedule.delete"]  # fmt: skip
    assert all(e.entity_id == str(sch["id"]) and e.hash for e in events)
    assert events[0].user_id == api.users["physicist"] and events[1].user_id == api.users["admin"]
    assert events[1].detail["before"]["kind"] == "weekly"
    assert events[1].detail["after"]["kind"] == "interval"
    assert events[1].detail["after"]["every_n_days"] == 3
    assert events[3].detail["before"]["kind"] == "monthly"


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ({"kind": "hourly"}, "kind"),
        ({"kind": "interval"}, "every_n_days"),
        ({"kind": "interval", "every_n_days": 0}, "every_n_days"),
        ({"kind": "interval", "every_n_days": 367}, "every_n_days"),
        ({"kind": "interval", "every_n_days": 2**40}, "every_n_days"),
        ({"kind": "interval", "every_n_days": 2.5}, "every_n_days"),
        ({"kind": "interval", "every_n_days": "3"}, "every_n_days"),
        ({"kind": "daily", "every_n_days": 3}, "only for 'interval'"),
        ({"kind": "daily", "window_days": -1}, "window_days"),
        ({"kind": "daily", "window_days": 1e9}, "window_days"),
        ({"kind": "daily", "name": "x" * 101}, "name"),
        ({"kind": "daily", "name": "a\u0000b"}, "name"),
        ({"kind": "daily", "name": "bell\u0007"}, "name"),
        ({"kind": "daily", "protocol_name": "no-such-protocol"}, "unknown protocol"),
        ({"kind": "daily", "cron": "* * * * *"}, "cron"),
        ({}, "kind"),
    ],
)
def test_hostile_schedule_bodies_are_refused(api: Api, body: dict[str, Any], needle: str) -> None:
    dev = _device(api, "victim")
    r = api.post(f"/api/v1/devices/{dev}/schedules", "physicist", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["code"] == "validation_error" and needle in r.text
    with api.db.session() as s:
        assert s.scalars(select(Schedule)).all() == []


def test_unencodable_and_oversized_requests(api: Api) -> None:
    dev = _device(api, "victim")
    url = f"/api/v1/devices/{dev}/schedules"
    # A lone surrogate, as an attacker's JSON escapes it.
    raw = b'{"kind": "daily", "name": "\\ud800"}'
    r = api.post(url, "physicist", content=raw, headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["code"] == "validation_error", r.text
    r = api.post(url, "physicist", content=b'{"kind": "daily", "name": "\xff\xfe"}',
                 headers={"Content-Type": "application/json"})  # fmt: skip
    assert r.status_code in (400, 422) and "code" in r.json(), r.text
    huge = json.dumps({"kind": "daily", "name": "x" * 20_000_000}).encode()
    r = api.post(url, "physicist", content=huge, headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and r.json()["code"], r.text[:200]
    # Unknown things, wrong ids and roles.
    assert api.post("/api/v1/devices/999999/schedules", "physicist",
                    json={"kind": "daily"}).json()["code"] == "not_found"  # fmt: skip
    assert api.post(f"/api/v1/devices/{2**40}/schedules", "physicist",
                    json={"kind": "daily"}).status_code == 422  # fmt: skip
    assert api.patch("/api/v1/schedules/999999", json={"kind": "daily"}).status_code == 404
    assert api.delete("/api/v1/schedules/999999").status_code == 404
    assert api.post(url, "operator", json={"kind": "daily"}).status_code == 403
    assert api.post(url, "viewer", json={"kind": "daily"}).status_code == 403
    sch = api.post(url, "physicist", json={"kind": "daily"}).json()
    assert api.delete(f"/api/v1/schedules/{sch['id']}", "operator").status_code == 403
    for patch, needle in (({"kind": None}, "cannot be null"),
                          ({"kind": "interval"}, "every_n_days"),
                          ({"every_n_days": 4}, "only for 'interval'"),
                          ({"window_days": 367}, "window_days")):  # fmt: skip
        r = api.patch(f"/api/v1/schedules/{sch['id']}", "physicist", json=patch)
        assert r.status_code == 422 and needle in r.text, (patch, r.text)
    assert api.get(f"/api/v1/schedules/{sch['id']}", "viewer").json()["kind"] == "daily"
    assert api.get("/api/v1/due?status=late", "viewer").status_code == 422
    assert api.get("/api/v1/due?device_id=999999", "viewer").status_code == 404


def test_due_states_of_explicit_and_implicit_schedules(api: Api) -> None:
    a = _device(api, "a")  # daily, done 2 days ago: overdue by one day
    b = _device(api, "b")  # weekly (window 1) done 3 days ago, monthly paper-2016 never
    c = _device(api, "c: implicit", qa_frequency_days=3)  # no schedule: every 3 days
    d = _device(api, "d: retired", active=False)
    for dev, body in ((a, {"kind": "daily"}), (b, {"kind": "weekly", "window_days": 1}),
                      (b, {"kind": "monthly", "protocol_name": "paper-2016"}),
                      (d, {"kind": "daily"})):  # fmt: skip
        assert (
            api.post(f"/api/v1/devices/{dev}/schedules", "physicist", json=body).status_code == 201
        )
    _session(api, a, 2.0)
    _session(api, a, 1.0, status="failed", verdict=None)  # not done: it failed
    sb = _session(api, b, 3.0)  # daily-quick: counts for the weekly, not the monthly
    _session(api, c, 5.0)
    _session(api, d, 30.0)
    due = _due(api)
    today = dt.date.fromisoformat(due["today"])
    assert due["timezone"] == "UTC" and today == utcnow().date()
    got = _by_device(due)
    assert d not in got  # retired devices are not due
    [ia] = got[a]
    assert (ia["status"], ia["days_overdue"]) == ("overdue", 1)
    assert dt.date.fromisoformat(ia["due_date"]) == today - DAY
    weekly, monthly = sorted(got[b], key=lambda i: i["kind"], reverse=True)
    assert (weekly["kind"], weekly["status"], weekly["last_session_id"]) == (
        "weekly",
        "upcoming",
        sb,
    )
    assert dt.date.fromisoformat(weekly["due_date"]) == today + 4 * DAY
    assert (monthly["kind"], monthly["status"], monthly["last_done_at"]) == ("monthly", "due", None)
    [ic] = got[c]
    assert (ic["implicit"], ic["kind"], ic["every_n_days"], ic["status"]) == (
        True, "interval", 3, "overdue")  # fmt: skip
    assert due["summary"] == {"overdue": 2, "due": 1, "upcoming": 1}
    # Overdue first; a status filter keeps those only.
    assert [i["status"] for i in due["items"]] == ["overdue", "overdue", "due", "upcoming"]
    assert {i["device_id"] for i in _due(api, status="overdue")["items"]} == {a, c}
    assert [i["device_id"] for i in _due(api, device_id=b)["items"]] == [b, b]
    # QA done today makes the daily schedule upcoming (due tomorrow).
    _session(api, a, 0.0)
    [ia] = _by_device(_due(api))[a]
    assert ia["status"] == "upcoming" and dt.date.fromisoformat(ia["due_date"]) == today + DAY


def test_overview_summary_and_running_session(api: Api) -> None:
    a = _device(api, "a")
    b = _device(api, "b")
    api.post(f"/api/v1/devices/{a}/schedules", "physicist", json={"kind": "daily"})
    _session(api, a, 3.0, verdict="action")  # overdue, last verdict action, unreviewed
    _session(api, b, 0.0, verdict="tolerance")  # done today
    run = _session(api, b, 0.0, status="running", verdict=None)
    retired = _device(api, "c: retired", active=False)  # overdue and action, but retired
    _session(api, retired, 9.0, verdict="action")
    body = api.get("/api/v1/overview", "viewer").json()
    assert body["summary"] == {"overdue": 1, "due": 0, "action": 1, "tolerance": 1,
                               "running": 1, "unreviewed": 3}  # fmt: skip
    active_only = api.get("/api/v1/overview?active=true", "viewer").json()["summary"]
    assert active_only == body["summary"] | {"unreviewed": 2}
    items = {e["device"]["id"]: e for e in body["items"]}
    assert items[a]["due_status"] == "overdue" and items[a]["running"] is None
    assert items[a]["last_completed"]["verdict"] == "action"  # shown although not done today
    assert items[b]["due_status"] == "upcoming" and items[b]["running"]["id"] == run
    assert items[b]["done_today"] is True and items[a]["done_today"] is False
    assert items[retired]["due"] == [] and items[retired]["due_status"] is None


def test_device_defaults(api: Api) -> None:
    with api.db.transaction() as s:
        ph = add_phantom(s, "second hexapod").id
    r = api.post("/api/v1/devices", "physicist", json={
        "name": "hd", "kind": "surface", "default_phantom_id": ph,
        "default_protocol_name": "paper-2016", "default_profile_name": "conventional"})  # fmt: skip
    assert r.status_code == 201, r.text
    dev = r.json()
    keys = ("default_phantom_id", "default_protocol_name", "default_profile_name")
    assert [dev[k] for k in keys] == [ph, "paper-2016", "conventional"]
    for patch, needle in (({"default_phantom_id": 999999}, "phantom 999999 does not exist"),
                          ({"default_protocol_name": "nope"}, "unknown protocol 'nope'"),
                          ({"default_profile_name": "nope"}, "unknown profile 'nope'"),
                          ({"default_profile_name": "x" * 101}, "default_profile_name"),
                          ({"default_phantom_id": 0}, "default_phantom_id")):  # fmt: skip
        r = api.patch(f"/api/v1/devices/{dev['id']}", "physicist", json=patch)
        assert r.status_code == 422 and needle in r.text, (patch, r.text)
    r = api.patch(f"/api/v1/devices/{dev['id']}", "physicist", json={"default_profile_name": None})
    assert r.status_code == 200 and r.json()["default_profile_name"] is None
    # Deleting the phantom clears the default (there is no foreign key to do it).
    assert api.delete(f"/api/v1/phantoms/{ph}", "physicist").status_code == 204
    assert api.get(f"/api/v1/devices/{dev['id']}", "viewer").json()["default_phantom_id"] is None


def test_protocol_duration(api: Api) -> None:
    r = api.get("/api/v1/protocols/paper-2016/duration", "viewer")
    assert r.status_code == 200, r.text
    body = r.json()
    truth = expected_duration(get_protocol("paper-2016"))
    assert body["n_poses"] == 112 and body["dwell_s"] == 112 * 15.0
    assert body["expected_duration_s"] == pytest.approx(truth.total_s)
    assert 30 * 60 < body["expected_duration_s"] < 40 * 60
    quick = api.get("/api/v1/protocols/daily-quick/duration", "viewer").json()
    assert 2 * 60 < quick["expected_duration_s"] < 5 * 60
    assert api.get("/api/v1/protocols/nope/duration", "viewer").json()["code"] == "not_found"
    r = api.get("/api/v1/protocols/paper-2016/duration?phantom_id=999999", "viewer")
    assert r.status_code == 422 and "phantom 999999" in r.text
    assert api.get("/api/v1/protocols/paper-2016/duration?version=0", "viewer").status_code == 422


def test_sessions_filter_by_status_and_verdict(api: Api) -> None:
    dev = _device(api, "a")
    ok = _session(api, dev, 3.0, verdict="ok")
    act = _session(api, dev, 2.0, verdict="action")
    failed = _session(api, dev, 1.5, status="failed", verdict=None)
    aborted = _session(api, dev, 1.0, status="aborted", verdict=None)
    interrupted = _session(api, dev, 0.5, status="interrupted", verdict=None)

    def ids(**params: Any) -> list[int]:
        r = api.get("/api/v1/sessions", "viewer", params={"device_id": dev, **params})
        assert r.status_code == 200, r.text
        return [x["id"] for x in r.json()["items"]]

    assert ids() == [interrupted, aborted, failed, act, ok]
    assert ids(verdict="action") == [act]
    assert ids(status=["failed", "aborted"]) == [aborted, failed]
    assert ids(verdict="ok", review="unreviewed") == [ok]
    since = (utcnow() - 1.75 * DAY).isoformat()
    assert ids(**{"from": since}) == [interrupted, aborted, failed]
    r = api.get("/api/v1/sessions?verdict=green", "viewer")
    assert r.status_code == 422 and r.json()["code"] == "validation_error"
    with api.db.session() as s:
        assert s.get(QASession, failed).status == "failed"


def test_the_clinic_time_zone_is_a_setting(db_url: str) -> None:
    from zoneinfo import ZoneInfo

    from pydantic import ValidationError

    from app.settings import Settings
    from tests.api.conftest import api_for

    with pytest.raises(ValidationError, match="unknown time zone 'Mars/Olympus'"):
        Settings(timezone="Mars/Olympus")
    # UTC+14: its calendar day is often not UTC's; the answer is on the clinic's day.
    zone = "Pacific/Kiritimati"
    for api in api_for(Settings(database_url=db_url, start_worker=False, timezone=zone)):
        dev = _device(api, "far east")
        _session(api, dev, 1.0)  # a day ago: due today there, whatever UTC's date
        due = _due(api)
        today = dt.datetime.now(ZoneInfo(zone)).date()
        assert (due["timezone"], dt.date.fromisoformat(due["today"])) == (zone, today)
        [item] = due["items"]
        assert item["status"] == "due" and item["due_date"] == today.isoformat()
