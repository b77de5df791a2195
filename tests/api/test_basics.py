"""Health, CRUD and the JSON error contract."""

from __future__ import annotations

import json

import pytest

from tests.api.conftest import Api

DEVICE = {"name": "Polaris room 3", "kind": "ir", "vendor": "NDI", "room": "LA3"}


def test_health_needs_no_auth(api: Api) -> None:
    r = api.client.get("/api/v1/health")
    assert r.status_code == 200
    assert r.json()["status"] == "ok"
    assert r.json()["database"] == "ok"
    assert r.json()["demo"] is False and r.json()["demo_data"] is None


def test_openapi_schema_is_served(api: Api) -> None:
    r = api.client.get("/api/v1/openapi.json")
    assert r.status_code == 200
    paths = r.json()["paths"]
    for p in ("/api/v1/sessions", "/api/v1/devices/{device_id}/imports", "/api/v1/health"):
        assert p in paths
    assert "text/event-stream" in str(paths["/api/v1/sessions/{session_id}/events"])
    docs = api.client.get("/api/v1/docs")
    assert docs.status_code == 200 and "/api/v1/openapi.json" in docs.text


def test_docs_where_fastapi_apps_keep_them_redirect_to_the_api_docs(api: Api) -> None:
    r = api.client.get("/docs", follow_redirects=False)
    assert r.status_code == 308 and r.headers["location"] == "/api/v1/docs"


def test_health_reports_the_one_version(api: Api) -> None:
    from app import __version__

    assert api.client.get("/api/v1/health").json()["version"] == __version__


def test_device_crud_and_audit(api: Api) -> None:
    r = api.post("/api/v1/devices", "physicist", json=DEVICE)
    assert r.status_code == 201, r.text
    dev = r.json()
    assert dev["name"] == DEVICE["name"] and dev["kind"] == "ir" and dev["active"] is True
    r = api.get("/api/v1/devices", "viewer")
    assert r.json()["total"] == 1 and r.json()["items"][0]["id"] == dev["id"]
    r = api.patch(f"/api/v1/devices/{dev['id']}", "physicist", json={"room": "LA4"})
    assert r.status_code == 200 and r.json()["room"] == "LA4"
    assert api.get("/api/v1/devices?room=LA4").json()["total"] == 1
    assert api.get("/api/v1/devices?room=LA3").json()["total"] == 0
    r = api.post("/api/v1/devices", "physicist", json=DEVICE)
    assert r.status_code == 409 and r.json()["code"] == "conflict"
    r = api.delete(f"/api/v1/devices/{dev['id']}", "physicist")
    assert r.status_code == 204
    r = api.get(f"/api/v1/devices/{dev['id']}")
    assert r.status_code == 404 and r.json()["code"] == "not_found"
    actions = [e["action"] for e in api.get("/api/v1/audit", "physicist").json()["items"]]
    assert actions[:3] == ["device.delete", "device.update", "device.create"]


def test_phantom_crud(api: Api) -> None:
    r = api.post("/api/v1/phantoms", "physicist", json={"name": "hexa", "port_url": "sim://"})
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    r = api.patch(f"/api/v1/phantoms/{pid}", "physicist", json={"active": False})
    assert r.json()["active"] is False
    assert api.get("/api/v1/phantoms?active=false").json()["total"] == 1


def _raw_post(api: Api, path: str, body: bytes, role: str = "physicist"):
    return api.client.post(
        path, content=body, headers={**api.h(role), "Content-Type": "application/json"}
    )


@pytest.mark.parametrize(
    ("body", "status", "code", "needle"),
    [
        (b'{"name": "x", "kind": ', 400, "malformed_json", "malformed JSON"),
        (b'{"name": "x", "kind": "ir", "qa_frequency_days": NaN}', 422, "validation_error", ""),
        (b'{"name": "x", "kind": "ir", "qa_frequency_days": 0}', 422, "validation_error", "qa_"),
        (b'{"name": "x", "kind": "laser"}', 422, "validation_error", "kind"),
        (b'{"name": "", "kind": "ir"}', 422, "validation_error", "name"),
        (b'{"name": "a\\u0000b", "kind": "ir"}', 422, "validation_error", "control character"),
        (b'{"name": "' + b"x" * 500 + b'", "kind": "ir"}', 422, "validation_error", ""),
        (b'{"name": "x", "kind": "ir", "surprise": 1}', 422, "validation_error", "surprise"),
        (b'{"name": "x", "kind": "ir", "axis_mapping": {"a": Infinity}}', 422, "", "finite"),
        (b"[1, 2, 3]", 422, "validation_error", ""),
    ],
)
def test_bad_bodies_get_json_errors(
    api: Api, body: bytes, status: int, code: str, needle: str
) -> None:
    r = _raw_post(api, "/api/v1/devices", body)
    assert r.status_code == status, r.text
    doc = r.json()
    assert isinstance(doc["detail"], str) and "\n" not in doc["detail"]
    assert "Traceback" not in r.text
    if code:
        assert doc["code"] == code
    assert needle in doc["detail"]
    assert api.get("/api/v1/devices").json()["total"] == 0


def test_hostile_strings_are_stored_verbatim_not_interpreted(api: Api) -> None:
    name = "'; DROP TABLE devices; -- <script>alert(1)</script> Ünïcødé"
    r = api.post("/api/v1/devices", "physicist", json={"name": name, "kind": "surface"})
    assert r.status_code == 201, r.text
    assert api.get(f"/api/v1/devices/{r.json()['id']}").json()["name"] == name
    assert api.get("/api/v1/devices").json()["total"] == 1


def test_oversize_body_is_413_json(db_url: str) -> None:
    from app.settings import Settings
    from tests.api.conftest import api_for

    gen = api_for(
        Settings(
            database_url=db_url, start_worker=False, max_json_bytes=1000, max_upload_bytes=5000
        )
    )
    a = next(gen)
    try:
        big = json.dumps({"name": "x", "kind": "ir", "vendor": "v" * 5000}).encode()
        r = _raw_post(a, "/api/v1/devices", big)
        assert r.status_code == 413
        assert r.json()["code"] == "payload_too_large" and "1000 bytes" in r.json()["detail"]
        # A chunked body without Content-Length is cut off at the limit as well.
        r = a.client.post(
            "/api/v1/devices",
            content=iter([big[:600], big[600:]]),
            headers={**a.h("physicist"), "Content-Type": "application/json"},
        )
        assert r.status_code == 413 and r.json()["code"] == "payload_too_large"
        assert a.get("/api/v1/devices").json()["total"] == 0
        # Uploads have their own, larger limit.
        dev = a.post("/api/v1/devices", "physicist", json={"name": "d", "kind": "ir"}).json()
        files = {"poses": ("poses.csv", b"x" * 3000), "frames": ("frames.csv", b"y" * 3000)}
        r = a.post(f"/api/v1/devices/{dev['id']}/imports", "operator", files=files)
        assert r.status_code == 413 and "5000 bytes" in r.json()["detail"]
        files = {"poses": ("poses.csv", b"x" * 1500), "frames": ("frames.csv", b"y" * 1500)}
        r = a.post(f"/api/v1/devices/{dev['id']}/imports", "operator", files=files)
        assert r.status_code == 422 and r.json()["code"] == "bad_file"  # past the size check
    finally:
        gen.close()


def test_unknown_endpoint_and_method_are_json(api: Api) -> None:
    r = api.get("/api/v1/nope")
    assert r.status_code == 404 and r.json()["code"] == "not_found"
    r = api.client.put("/api/v1/health")
    assert r.status_code == 405 and r.json()["code"] == "method_not_allowed"


def test_bad_query_parameter_is_json(api: Api) -> None:
    r = api.get("/api/v1/sessions?limit=100000")
    assert r.status_code == 422 and "limit" in r.json()["detail"]
    r = api.get("/api/v1/sessions?from=yesterday")
    assert r.status_code == 422 and "from" in r.json()["detail"]
