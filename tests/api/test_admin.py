"""Administration and password sign-in, on SQLite and PostgreSQL: the attacks first.

Wrong passwords, a disabled user's live cookie, a role change by a non-admin, deleting a
device that sessions were recorded on, malformed and out-of-reach protocol uploads, and a
rate limit that a second server process over the same database must also enforce.
"""

from __future__ import annotations

import io
import json

import pytest
from argon2 import PasswordHasher
from fastapi.testclient import TestClient

from app.api import create_app
from app.api.deps import COOKIE_NAME
from app.cli import main
from app.settings import Settings
from app.storage import repository as repo
from app.storage import users as store
from app.storage.models import LoginAttempt, User
from tests.api.conftest import Api

PASSWORD = "correct horse battery"


def _set_password(api: Api, role: str, password: str = PASSWORD) -> None:
    r = api.client.put(
        f"/api/v1/users/{api.users[role]}/password",
        json={"password": password},
        headers=api.h("admin"),
    )
    assert r.status_code == 204, r.text


def _login(client: TestClient, name: str, password: str):
    return client.post("/api/v1/auth/login", json={"username": name, "password": password})


def _actions(api: Api) -> list[str]:
    return [e["action"] for e in api.get("/api/v1/audit?limit=500").json()["items"]]


# --------------------------------------------------------------------------- passwords


def test_password_is_stored_as_an_argon2id_hash_and_signs_in(api: Api) -> None:
    _set_password(api, "physicist")
    with api.db.session() as s:
        stored = s.get(User, api.users["physicist"]).password_hash
    assert stored.startswith("$argon2id$") and PASSWORD not in stored
    assert PasswordHasher().verify(stored, PASSWORD)

    r = _login(api.client, "physicist-user", PASSWORD)
    assert r.status_code == 200, r.text
    assert r.json()["role"] == "physicist" and r.json()["auth"] == "cookie"
    assert "HttpOnly" in r.headers["set-cookie"]
    me = api.client.get("/api/v1/auth/me")
    assert me.status_code == 200 and me.json()["name"] == "physicist-user"
    assert "auth.login" in _actions(api) and "user.password_set" in _actions(api)
    # The audit log never holds the password or its hash.
    assert PASSWORD not in json.dumps(api.get("/api/v1/audit?limit=500").json())


@pytest.mark.parametrize(
    ("name", "password", "why"),
    [
        ("physicist-user", "wrong password!", "wrong password"),
        ("nobody-at-all", PASSWORD, "no such user"),
        ("viewer-user", PASSWORD, "no password set"),
    ],
)
def test_failed_sign_ins_look_alike_and_are_audited(
    api: Api, name: str, password: str, why: str
) -> None:
    _set_password(api, "physicist")
    r = _login(api.client, name, password)
    assert r.status_code == 401
    # Same words whatever the reason: the answer does not tell which names exist.
    assert r.json() == {"detail": "wrong user name or password", "code": "invalid_credentials"}
    assert COOKIE_NAME not in r.headers.get("set-cookie", "")
    failed = [e for e in api.get("/api/v1/audit?action=auth.login_failed").json()["items"]]
    assert failed and failed[0]["detail"]["reason"] == why
    assert failed[0]["detail"]["username"] == name
    with api.db.session() as s:
        rows = s.query(LoginAttempt).filter_by(username=name).all()
    assert [r.success for r in rows] == [False]


def test_login_body_is_either_a_token_or_a_name_and_password(api: Api) -> None:
    for body in (
        {"username": "admin-user"},
        {"password": PASSWORD},
        {"token": api.tokens["admin"], "username": "admin-user", "password": PASSWORD},
        {"username": "admin-user", "password": "x" * 201},
        {"username": "a\u0000b", "password": PASSWORD},
        {},
    ):
        r = api.client.post("/api/v1/auth/login", json=body)
        assert r.status_code == 422, body
        assert r.json()["code"] == "validation_error"


@pytest.mark.parametrize(
    ("password", "needle"),
    [("short", "at least 10"), ("x" * 201, "200"), ("physicist-user", "user name")],
)
def test_weak_passwords_are_refused(api: Api, password: str, needle: str) -> None:
    r = api.client.put(
        f"/api/v1/users/{api.users['physicist']}/password",
        json={"password": password},
        headers=api.h("admin"),
    )
    assert r.status_code == 422 and needle in r.json()["detail"], r.text


def test_only_an_admin_sets_passwords(api: Api) -> None:
    for role in ("viewer", "operator", "physicist"):
        r = api.client.put(
            f"/api/v1/users/{api.users[role]}/password",
            json={"password": PASSWORD},
            headers=api.h(role),
        )
        assert r.status_code == 403 and r.json()["code"] == "forbidden"


def test_failed_sign_ins_are_rate_limited_in_the_database(db_url: str, api: Api) -> None:
    _set_password(api, "operator")
    for _ in range(store.MAX_FAILURES_PER_USER):
        assert _login(api.client, "operator-user", "not the password").status_code == 401
    # The right password does not help once the limit is reached ...
    r = _login(api.client, "operator-user", PASSWORD)
    assert r.status_code == 429 and r.json()["code"] == "too_many_attempts"
    assert 1 <= int(r.headers["Retry-After"]) <= store.WINDOW.total_seconds() + 1
    assert "trackqa token issue" in r.json()["detail"]
    # ... and a second server process over the same database refuses it too.
    other = create_app(Settings(database_url=db_url, start_worker=False))
    with TestClient(other, raise_server_exceptions=False) as client2:
        r2 = _login(client2, "operator-user", PASSWORD)
        assert r2.status_code == 429, r2.text
    assert "auth.login_throttled" in _actions(api)
    # Other users are not locked out by it.
    _set_password(api, "physicist")
    assert _login(api.client, "physicist-user", PASSWORD).status_code == 200


def test_a_success_clears_the_count(api: Api) -> None:
    _set_password(api, "operator")
    for _ in range(store.MAX_FAILURES_PER_USER - 1):
        assert _login(api.client, "operator-user", "not the password").status_code == 401
    assert _login(api.client, "operator-user", PASSWORD).status_code == 200
    assert _login(api.client, "operator-user", "not the password").status_code == 401
    assert _login(api.client, "operator-user", PASSWORD).status_code == 200


def test_deactivated_user_is_refused_at_once(api: Api) -> None:
    _set_password(api, "physicist")
    assert _login(api.client, "physicist-user", PASSWORD).status_code == 200
    cookie = api.client.cookies.get(COOKIE_NAME)
    assert api.client.get("/api/v1/devices").status_code == 200
    api.client.cookies.clear()

    r = api.patch(f"/api/v1/users/{api.users['physicist']}", json={"active": False})
    assert r.status_code == 200 and r.json()["active"] is False
    # The live cookie, the API token and the password all stop working.
    api.client.cookies.set(COOKIE_NAME, cookie)
    assert api.client.get("/api/v1/devices").status_code == 401
    api.client.cookies.clear()
    assert api.get("/api/v1/devices", "physicist").status_code == 401
    r = _login(api.client, "physicist-user", PASSWORD)
    assert r.status_code == 401 and r.json()["code"] == "invalid_credentials"
    reasons = [
        e["detail"]["reason"]
        for e in api.get("/api/v1/audit?action=auth.login_failed").json()["items"]
    ]
    assert reasons[0] == "the user is disabled"
    # Reactivated, the same token works again (the flag is read on every request).
    api.patch(f"/api/v1/users/{api.users['physicist']}", json={"active": True})
    assert api.get("/api/v1/devices", "physicist").status_code == 200


def test_a_new_password_ends_the_users_browser_sessions(api: Api) -> None:
    _set_password(api, "operator")
    assert _login(api.client, "operator-user", PASSWORD).status_code == 200
    cookie = api.client.cookies.get(COOKIE_NAME)
    api.client.cookies.clear()
    _set_password(api, "operator", "another long passphrase")
    api.client.cookies.set(COOKIE_NAME, cookie)
    assert api.client.get("/api/v1/auth/me").status_code == 401
    api.client.cookies.clear()
    assert _login(api.client, "operator-user", PASSWORD).status_code == 401
    assert _login(api.client, "operator-user", "another long passphrase").status_code == 200


def test_cli_sets_a_password(db_url: str, api: Api, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO("from the command line\n"))
    assert main(["user", "set-password", "viewer-user", "--stdin", "--db", db_url]) == 0
    assert _login(api.client, "viewer-user", "from the command line").status_code == 200
    monkeypatch.setattr("sys.stdin", io.StringIO("short\n"))
    assert main(["user", "set-password", "viewer-user", "--stdin", "--db", db_url]) != 0
    assert main(["user", "set-password", "nobody", "--clear", "--db", db_url]) != 0


# --------------------------------------------------------------------------- users


def test_role_change_by_a_non_admin_is_refused(api: Api) -> None:
    target = api.users["viewer"]
    for role in ("viewer", "operator", "physicist"):
        r = api.patch(f"/api/v1/users/{target}", role, json={"role": "admin"})
        assert r.status_code == 403 and r.json()["code"] == "forbidden"
        # Nor on themselves.
        r = api.patch(f"/api/v1/users/{api.users[role]}", role, json={"role": "admin"})
        assert r.status_code == 403
    with api.db.session() as s:
        assert s.get(User, target).role == "viewer"
    assert "user.update" not in _actions(api)
    assert _actions(api).count("access.denied") >= 6


def test_admin_changes_a_role_audited_with_old_and_new(api: Api) -> None:
    r = api.patch(f"/api/v1/users/{api.users['viewer']}", json={"role": "operator"})
    assert r.status_code == 200 and r.json()["role"] == "operator"
    ev = api.get("/api/v1/audit?action=user.update").json()["items"][0]
    assert ev["detail"]["changes"] == {"role": ["viewer", "operator"]}
    assert api.post("/api/v1/sessions", "viewer", json={}).status_code != 403  # now operator
    r = api.patch(f"/api/v1/users/{api.users['admin']}", json={"active": False})
    assert r.status_code == 409


# --------------------------------------------------------------------------- devices, phantoms


def _device(api: Api, **kw: object) -> dict:
    body = {"name": "Polaris LA3", "kind": "ir", "tracker_source": "sim:polaris-like", **kw}
    r = api.post("/api/v1/devices", "physicist", json=body)
    assert r.status_code == 201, r.text
    return r.json()


def test_deleting_a_device_in_use_is_refused_and_changes_nothing(api: Api) -> None:
    dev = _device(api)
    ph = api.post("/api/v1/phantoms", "physicist", json={"name": "hexa", "port_url": "sim://"})
    with api.db.transaction() as s:
        repo.create_session(
            s, device_id=dev["id"], phantom_id=ph.json()["id"], profile_name="srs",
            profile_version=1, status="completed",
        )  # fmt: skip
    before = _actions(api)
    r = api.delete(f"/api/v1/devices/{dev['id']}", "physicist")
    assert r.status_code == 409 and r.json()["code"] == "in_use"
    assert "1 session" in r.json()["detail"] and "deactivate" in r.json()["detail"]
    r = api.delete(f"/api/v1/phantoms/{ph.json()['id']}", "physicist")
    assert r.status_code == 409 and "deactivate" in r.json()["detail"]
    assert api.get(f"/api/v1/devices/{dev['id']}").status_code == 200
    assert api.get(f"/api/v1/phantoms/{ph.json()['id']}").status_code == 200
    assert _actions(api) == before
    # Retiring it is the way, and it is audited with the old and new value.
    r = api.patch(f"/api/v1/devices/{dev['id']}", "physicist", json={"active": False})
    assert r.status_code == 200 and r.json()["active"] is False
    ev = api.get("/api/v1/audit?action=device.update").json()["items"][0]
    assert ev["detail"]["changes"] == {"active": [True, False]}


def test_an_unused_device_is_deleted_and_audited(api: Api) -> None:
    dev = _device(api)
    assert api.delete(f"/api/v1/devices/{dev['id']}", "operator").status_code == 403
    assert api.delete(f"/api/v1/devices/{dev['id']}", "physicist").status_code == 204
    assert api.get(f"/api/v1/devices/{dev['id']}").status_code == 404
    ev = api.get("/api/v1/audit?action=device.delete").json()["items"][0]
    assert ev["entity_id"] == str(dev["id"]) and ev["detail"] == {"name": "Polaris LA3"}


@pytest.mark.parametrize(
    ("source", "words"),
    [
        ("sim:no-such-tracker", "there is no simulated tracker called 'no-such-tracker'"),
        ("igtl://host:99999/Tool", "port is not a number"),
        ("igtl://host:18944/", "give exactly one device name"),
        ("http://example.org/stream", "trackqa cannot read from"),
        ("polaris", "sim:polaris-like"),
    ],
)
def test_tracker_source_is_checked_in_words(api: Api, source: str, words: str) -> None:
    r = api.post(
        "/api/v1/devices", "physicist", json={"name": "d", "kind": "ir", "tracker_source": source}
    )
    assert r.status_code == 422 and r.json()["code"] == "invalid_tracker_source"
    assert words in r.json()["detail"] and r.json()["detail"].startswith("Tracker source:")
    assert "tracker_source" not in r.json()["detail"]
    dev = _device(api, name="ok")
    r = api.patch(f"/api/v1/devices/{dev['id']}", "physicist", json={"tracker_source": source})
    assert r.status_code == 422 and r.json()["code"] == "invalid_tracker_source"


@pytest.mark.parametrize(
    ("kind", "mapping", "words"),
    [
        ("surface", {"spec": "x=-LAT,y=LNG"}, "no source for z"),
        ("surface", {"spec": "x=LAT,y=LAT,z=VRT"}, "LAT is used twice"),
        ("surface", {"spec": "x=-LAT,y=LNG,z=UP"}, "unknown device axis"),
        ("ir", {"x": "X", "y": "Y", "z": 3}, "maps to a device axis name"),
        ("ir", {"spec": "x=X", "other": 1}, "write it as text"),
    ],
)
def test_axis_mapping_is_checked_in_words(api: Api, kind: str, mapping: dict, words: str) -> None:
    body = {"name": "d", "kind": kind, "axis_mapping": mapping}
    r = api.post("/api/v1/devices", "physicist", json=body)
    assert r.status_code == 422 and r.json()["code"] == "invalid_axis_mapping", r.text
    assert words in r.json()["detail"] and r.json()["detail"].startswith("Axis mapping:")


def test_good_mappings_and_sources_are_accepted(api: Api) -> None:
    for i, (kind, spec, source) in enumerate(
        [
            ("surface", "x=-LAT,y=LNG,z=VRT", "push:"),
            ("ir", "x=Y,y=-X,z=Z", "igtl://127.0.0.1:18944/ProbeToTracker"),
            ("surface", "x=X,y=Y,z=Z", "sim:hd-surface-like"),
        ]
    ):
        _device(api, name=f"d{i}", kind=kind, axis_mapping={"spec": spec}, tracker_source=source)
    # Changing the kind re-checks the stored mapping against the new kind's axes.
    dev = _device(api, name="lat", kind="surface", axis_mapping={"spec": "x=LAT,y=LNG,z=VRT"})
    r = api.patch(f"/api/v1/devices/{dev['id']}", "physicist", json={"kind": "ir"})
    assert r.status_code == 200  # LAT/LNG/VRT is accepted for either kind


def test_phantom_geometry_is_checked(api: Api) -> None:
    r = api.post(
        "/api/v1/phantoms",
        "physicist",
        json={"name": "h", "port_url": "sim://", "geometry": {"stroke_max_mm": "long"}},
    )
    assert r.status_code == 422 and r.json()["code"] == "invalid_geometry"
    assert r.json()["detail"].startswith("Phantom geometry:")


# --------------------------------------------------------------------------- protocols


def _protocol(name: str = "my-check", **pose: float) -> dict:
    return {
        "name": name,
        "dwell_s": 5,
        "poses": [
            {"pose_id": "iso", "phase": "evaluation"},
            {"pose_id": "far", "phase": "evaluation", **pose},
        ],
    }


def _upload(api: Api, body: bytes, path: str = "/api/v1/protocols"):
    return api.client.post(
        path, content=body, headers={**api.h("physicist"), "Content-Type": "application/json"}
    )


@pytest.mark.parametrize(
    ("body", "status", "code", "needle"),
    [
        (b'{"name": "p", "poses": [', 400, "malformed_json", "malformed JSON"),
        (b"[1, 2, 3]", 422, "validation_error", "dictionary"),
        (json.dumps(_protocol(lr_mm=float("nan"))).encode(), 422, "validation_error", "finite"),
        (
            b'{"name": "p", "poses": ' + b"[" * 50 + b"]" * 50 + b"}",
            422,
            "validation_error",
            "nested",
        ),
        (json.dumps({**_protocol(), "poses": []}).encode(), 422, "validation_error", "non-empty"),
        (json.dumps(_protocol(lr_mm="5")).encode(), 422, "validation_error", "must be a number"),
        (
            json.dumps({"name": "p", "poses": [{"pose_id": "a", "phase": "x", "z": 1}]}).encode(),
            422,
            "validation_error",
            "unknown field 'z'",
        ),
    ],
)
def test_malformed_protocol_uploads_are_refused(
    api: Api, body: bytes, status: int, code: str, needle: str
) -> None:
    r = _upload(api, body)
    assert r.status_code == status, r.text
    assert r.json()["code"] == code
    assert needle in r.json()["detail"]
    assert api.get("/api/v1/protocols/p").status_code == 404


def test_a_huge_protocol_upload_is_refused(api: Api) -> None:
    poses = [{"pose_id": f"p{i:06d}", "phase": "evaluation"} for i in range(30_000)]
    r = _upload(api, json.dumps({"name": "huge", "poses": poses}).encode())
    assert r.status_code in (413, 422) and r.json()["code"] in ("too_large", "validation_error")
    assert "larger than" in r.json()["detail"] or "exceeds" in r.json()["detail"]


def test_out_of_reach_poses_are_refused_naming_the_pose(api: Api) -> None:
    # Within the core's ±100 mm bound, but beyond the default hexapod's strut stroke.
    r = _upload(api, json.dumps(_protocol(lr_mm=50.0, si_mm=50.0, ap_mm=50.0)).encode())
    assert r.status_code == 422 and r.json()["code"] == "out_of_reach", r.text
    assert "pose 2 (far" in r.json()["detail"] and "strut" in r.json()["detail"]
    # A phantom with a longer stroke reaches it.
    big = {"stroke_max_mm": 400.0, "stroke_min_mm": 100.0}
    ph = api.post(
        "/api/v1/phantoms", "physicist", json={"name": "big", "port_url": "sim://", "geometry": big}
    ).json()
    body = json.dumps(_protocol(lr_mm=50.0, si_mm=50.0, ap_mm=50.0)).encode()
    assert _upload(api, body, "/api/v1/protocols?phantom_id=999999").status_code == 404
    r = _upload(api, body, f"/api/v1/protocols?phantom_id={ph['id']}")
    assert r.status_code == 201, r.text
    assert r.json()["version"] == 1 and len(r.json()["definition"]["poses"]) == 2
    # A new version of it is checked as well.
    r = _upload(api, json.dumps(_protocol(lr_mm=50.0, si_mm=50.0, ap_mm=50.0)).encode(),
                "/api/v1/protocols/my-check/versions")  # fmt: skip
    assert r.status_code == 422 and r.json()["code"] == "out_of_reach"
    ev = api.get("/api/v1/audit?action=protocol.create").json()["items"]
    assert [e["entity_id"] for e in ev] == ["my-check@1"]
