"""Auth: every role is refused what it must not do; the one-time login URL; cookies."""

from __future__ import annotations

import datetime as dt

import pytest

from app.api.deps import COOKIE_NAME
from app.api.tokens import bootstrap_login, issue_token
from app.storage.models import ApiToken, User, utcnow
from app.storage.vocab import Role
from tests.api.conftest import Api

RANK = {r: i for i, r in enumerate(tuple(Role))}

# (method, path, json body, the lowest role allowed)
ENDPOINTS: list[tuple[str, str, object, str]] = [
    ("GET", "/api/v1/devices", None, "viewer"),
    ("GET", "/api/v1/sessions", None, "viewer"),
    ("GET", "/api/v1/protocols", None, "viewer"),
    ("GET", "/api/v1/profiles/srs", None, "viewer"),
    ("GET", "/api/v1/auth/me", None, "viewer"),
    ("POST", "/api/v1/sessions", {"device_id": 1, "phantom_id": 1}, "operator"),
    ("POST", "/api/v1/devices/1/imports", None, "operator"),
    ("POST", "/api/v1/devices/1/frames", {"frames": []}, "operator"),
    ("POST", "/api/v1/sessions/1/abort", None, "operator"),
    ("POST", "/api/v1/devices", {"name": "d", "kind": "ir"}, "physicist"),
    ("PATCH", "/api/v1/devices/1", {"room": "x"}, "physicist"),
    ("DELETE", "/api/v1/devices/1", None, "physicist"),
    ("POST", "/api/v1/phantoms", {"name": "p", "port_url": "sim://"}, "physicist"),
    ("POST", "/api/v1/protocols", {"name": "x"}, "physicist"),
    ("POST", "/api/v1/profiles/srs/versions", {}, "physicist"),
    ("POST", "/api/v1/sessions/1/reanalyze", {}, "physicist"),
    ("GET", "/api/v1/audit", None, "physicist"),
    ("GET", "/api/v1/users", None, "admin"),
    ("POST", "/api/v1/users", {"name": "eve", "role": "admin"}, "admin"),
    ("PATCH", "/api/v1/users/9999", {"active": False}, "admin"),
    ("GET", "/api/v1/tokens", None, "admin"),
    ("POST", "/api/v1/tokens", {"user_id": 1}, "admin"),
    ("DELETE", "/api/v1/tokens/9999", None, "admin"),
]


def _call(api: Api, method: str, path: str, body: object, headers: dict[str, str]):
    return api.client.request(method, path, json=body, headers=headers)


def test_every_role_is_refused_what_it_must_not_do(api: Api) -> None:
    for method, path, body, lowest in ENDPOINTS:
        r = _call(api, method, path, body, {})
        assert r.status_code == 401, (method, path, r.text)
        assert r.json()["code"] == "unauthorized"
        r = _call(api, method, path, body, {"Authorization": "Bearer tqa_not-a-real-token"})
        assert r.status_code == 401 and r.json()["code"] == "invalid_token", (method, path)
        for role in tuple(Role):
            r = _call(api, method, path, body, api.h(role))
            if RANK[role] < RANK[lowest]:
                assert r.status_code == 403, (method, path, role, r.text)
                assert r.json()["code"] == "forbidden" and lowest in r.json()["detail"]
            else:
                assert r.status_code not in (401, 403), (method, path, role, r.text)
    # Only the admin's request created a user; the refused ones changed nothing.
    names = [u["name"] for u in api.get("/api/v1/users").json()["items"]]
    assert sorted(names) == sorted([*(f"{r}-user" for r in tuple(Role)), "eve"])
    creators = {e["user_id"] for e in api.get("/api/v1/audit?action=user.create").json()["items"]}
    assert creators == {api.users["admin"]}


def test_health_and_frontend_need_no_token(api: Api) -> None:
    assert api.client.get("/api/v1/health").status_code == 200
    r = api.client.get("/")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]


def test_malformed_authorization_header(api: Api) -> None:
    r = api.client.get("/api/v1/devices", headers={"Authorization": "Basic dXNlcjpwYXNz"})
    assert r.status_code == 401 and "Bearer" in r.json()["detail"]


def test_revoked_expired_and_disabled_tokens_are_refused(api: Api) -> None:
    with api.db.session() as s:
        user = s.get(User, api.users["operator"])
        assert user is not None
        past = utcnow() - dt.timedelta(seconds=1)
        expired, _ = issue_token(s, user, expires_at=past)
        s.commit()
    assert api.client.get("/api/v1/devices", headers=_bearer(expired)).status_code == 401

    viewer_id = api.users["viewer"]
    tok_id = api.get(f"/api/v1/tokens?user_id={viewer_id}").json()["items"][0]["id"]
    assert api.get("/api/v1/devices", "viewer").status_code == 200
    assert api.delete(f"/api/v1/tokens/{tok_id}").status_code == 204
    assert api.get("/api/v1/devices", "viewer").status_code == 401

    r = api.patch(f"/api/v1/users/{api.users['physicist']}", json={"active": False})
    assert r.status_code == 200
    assert api.get("/api/v1/devices", "physicist").status_code == 401
    actions = {e["action"] for e in api.get("/api/v1/audit").json()["items"]}
    assert {"token.revoke", "user.update"} <= actions


def _bearer(secret: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {secret}"}


def test_one_time_login_url_flow(api: Api) -> None:
    with api.db.session() as s:
        secret = bootstrap_login(s)
    assert secret is not None and secret.startswith("tqa_")
    with api.db.session() as s:
        stored = s.query(ApiToken).filter_by(kind="login").one()
        assert stored.token_hash != secret and len(stored.token_hash) == 64
        assert secret not in str(stored.__dict__)
    # A login token is no bearer token: it only buys a cookie.
    assert api.client.get("/api/v1/devices", headers=_bearer(secret)).status_code == 401

    r = api.client.post("/api/v1/auth/login", json={"token": secret})
    assert r.status_code == 200, r.text
    assert r.json()["name"] == "admin" and r.json()["role"] == "admin"
    cookie = r.headers["set-cookie"]
    assert (
        f"{COOKIE_NAME}=" in cookie and "HttpOnly" in cookie and "samesite=strict" in cookie.lower()
    )
    me = api.client.get("/api/v1/auth/me")  # the TestClient keeps the cookie
    assert me.status_code == 200 and me.json() == {**r.json(), "auth": "cookie"}
    assert api.client.get("/api/v1/users").status_code == 200

    # One time only.
    api.client.cookies.clear()
    r2 = api.client.post("/api/v1/auth/login", json={"token": secret})
    assert r2.status_code == 401 and r2.json()["code"] == "invalid_token"

    # After an admin has logged in, a restart prints no login URL.
    with api.db.session() as s:
        assert bootstrap_login(s) is None


def test_each_start_before_login_issues_a_fresh_token(api: Api) -> None:
    with api.db.session() as s:
        first = bootstrap_login(s)
    with api.db.session() as s:
        second = bootstrap_login(s)
    assert first and second and first != second
    assert api.client.post("/api/v1/auth/login", json={"token": first}).status_code == 401
    assert api.client.post("/api/v1/auth/login", json={"token": second}).status_code == 200


def test_logout_revokes_the_cookie(api: Api) -> None:
    r = api.client.post("/api/v1/auth/login", json={"token": api.tokens["operator"]})
    assert r.status_code == 200 and r.json()["role"] == "operator"
    stolen = api.client.cookies.get(COOKIE_NAME)
    assert stolen
    assert api.client.get("/api/v1/auth/me").status_code == 200
    assert api.client.post("/api/v1/auth/logout").status_code == 204
    api.client.cookies.set(COOKIE_NAME, stolen)
    assert api.client.get("/api/v1/auth/me").status_code == 401
    # The API token used to log in still works.
    assert api.get("/api/v1/auth/me", "operator").json()["auth"] == "bearer"


def test_admin_creates_user_with_working_token(api: Api) -> None:
    r = api.post("/api/v1/users", json={"name": "dana", "role": "physicist"})
    assert r.status_code == 201, r.text
    token = r.json()["token"]
    me = api.client.get("/api/v1/auth/me", headers=_bearer(token)).json()
    assert me["name"] == "dana" and me["role"] == "physicist"
    assert api.post("/api/v1/users", json={"name": "dana", "role": "viewer"}).status_code == 409
    listed = api.get("/api/v1/tokens").json()["items"]
    assert all("token" not in t and "token_hash" not in t for t in listed)
    r = api.patch(f"/api/v1/users/{api.users['admin']}", json={"role": "viewer"})
    assert r.status_code == 409


@pytest.mark.parametrize("bad", ["", "x" * 300])
def test_login_validation(api: Api, bad: str) -> None:
    r = api.client.post("/api/v1/auth/login", json={"token": bad})
    assert r.status_code == 422 and r.json()["code"] == "validation_error"
