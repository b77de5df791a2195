"""Attacks from a browser's side and from a careless or hostile uploader.

Each test performs the attack against the real app: cross-site requests riding on the
cookie, anonymous uploads, a file whose one line is megabytes long, CSV formula cells,
and checks the answers and response headers a browser relies on.
"""

from __future__ import annotations

import csv
import io
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from app.importers.csvfiles import (
    CsvFormatError,
    frames_csv_text,
    parse_frames_csv,
    parse_frames_csv_file,
)
from app.settings import Settings
from app.storage.engine import Database
from app.storage.repository import load_raw
from tests.api.conftest import Api, make_tokens
from tests.live_servers import serve, trackqa_command
from tests.recordings import simulate_recording

EVIL = "http://evil.example"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("recorded")
    simulate_recording(out, seed=5)
    return out


def _device(api: Api, name: str = "polaris-W") -> int:
    r = api.post("/api/v1/devices", json={"name": name, "kind": "ir"})
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def _files(poses: bytes, frames: bytes) -> dict[str, tuple[str, bytes, str]]:
    return {
        "poses": ("poses.csv", poses, "text/csv"),
        "frames": ("frames.csv", frames, "text/csv"),
    }


def _cookie(api: Api, role: str = "admin") -> str:
    r = api.client.post("/api/v1/auth/login", json={"token": api.tokens[role]})
    assert r.status_code == 200, r.text
    cookie = r.cookies.get("trackqa_session")
    assert cookie
    api.client.cookies.clear()
    return cookie


# --------------------------------------------------------------------------- cross-site


def test_a_cookie_change_from_another_site_is_refused(api: Api) -> None:
    cookie = _cookie(api)
    body = {"name": "csrf-device", "kind": "ir"}
    api.client.cookies.set("trackqa_session", cookie)
    # what a malicious page's form or fetch would send
    for headers in ({"Origin": EVIL}, {"Sec-Fetch-Site": "cross-site"},
                    {"Origin": EVIL, "Sec-Fetch-Site": "same-site"}):  # fmt: skip
        r = api.client.post("/api/v1/devices", json=body, headers=headers)
        assert r.status_code == 403, (headers, r.text)
        assert r.json()["code"] == "cross_site"
        r = api.client.delete("/api/v1/tokens/1", headers=headers)
        assert r.status_code == 403
    names = [d["name"] for d in api.get("/api/v1/devices").json()["items"]]
    assert "csrf-device" not in names
    # the dashboard itself: same origin, or a client that sends neither header
    own = {"Origin": "http://testserver", "Sec-Fetch-Site": "same-origin"}
    r = api.client.post("/api/v1/devices", json=body, headers=own)
    assert r.status_code == 201, r.text
    # reads are not affected, and bearer requests are not cookie requests
    assert api.client.get("/api/v1/devices", headers={"Origin": EVIL}).is_success
    r = api.post("/api/v1/devices", json={"name": "bearer-dev", "kind": "ir"},
                 headers={"Origin": EVIL})  # fmt: skip
    assert r.status_code == 201, r.text
    api.client.cookies.clear()


def test_cors_wildcard_with_credentials_is_refused_at_start_up(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="CORS_ORIGINS"):
        Settings(cors_origins="*")
    with pytest.raises(ValueError, match="CORS_ORIGINS"):
        Settings(cors_origins="https://qa.example, *")
    assert Settings(cors_origins="https://qa.example").cors_origins == ["https://qa.example"]
    env = {"TRACKQA_CORS_ORIGINS": "*", "PATH": "/usr/bin:/bin"}
    run = subprocess.run(
        [*trackqa_command(), "serve", "--port", "0", "--db", f"sqlite:///{tmp_path / 'x.db'}"],
        env=env, capture_output=True, text=True, timeout=60, cwd=tmp_path,
    )  # fmt: skip
    assert run.returncode != 0
    assert "CORS_ORIGINS" in run.stdout + run.stderr


# --------------------------------------------------------------------------- headers, docs


def test_every_response_carries_the_browser_security_headers(api: Api) -> None:
    for path in ("/", "/js/app.js", "/api/v1/health", "/api/v1/devices/999999",
                 "/api/v1/docs", "/api/v1/openapi.json", "/no-such-page"):  # fmt: skip
        r = api.get(path)
        csp = r.headers.get("content-security-policy", "")
        directives = dict(
            [*d.split(" ", 1), ""][:2] for d in (x.strip() for x in csp.split(";")) if d
        )
        assert directives.get("script-src") == "'self'", (path, csp)
        assert directives.get("frame-ancestors") == "'none'", (path, csp)
        assert "'unsafe-inline'" not in directives["script-src"]
        assert "unsafe-eval" not in csp
        assert directives.get("default-src") == "'self'"
        assert r.headers.get("x-content-type-options") == "nosniff", path
        assert r.headers.get("referrer-policy") == "no-referrer", path
    # unauthenticated refusals carry them too
    r = api.client.get("/api/v1/devices")
    assert r.status_code == 401 and r.headers["referrer-policy"] == "no-referrer"


def test_api_docs_are_served_without_a_cdn_or_inline_script(api: Api) -> None:
    r = api.client.get("/api/v1/docs")
    assert r.status_code == 200
    html = r.text
    assert "cdn." not in html and "https://" not in html and "http://" not in html
    assert "<script>" not in html  # every script has a src
    srcs = [part.split('"', 1)[0] for part in html.split('src="')[1:]]
    hrefs = [part.split('"', 1)[0] for part in html.split('href="')[1:]]
    hrefs.remove("/api/v1/openapi.json")
    assert len(srcs) == 2
    for url in srcs + hrefs:
        assert url.startswith("/api/v1/docs/")
        a = api.client.get(url)
        assert a.status_code == 200 and len(a.content) > 100, url
    assert b"SwaggerUIBundle" in api.client.get("/api/v1/docs/assets/swagger-ui-bundle.js").content
    assert api.client.get("/api/v1/docs/assets/..%2F..%2Fsettings.py").status_code == 404


# --------------------------------------------------------------------------- CSV exports


def test_csv_export_neutralises_formula_cells_but_keeps_numbers(api: Api, recorded: Path) -> None:
    poses = (recorded / "poses.csv").read_text().splitlines()
    header, rows = poses[0], poses[1:]
    # (leading tab and CR are stripped from a pose_id at import; the writer handles them too)
    evil_ids = ['=HYPERLINK("http://evil.example","x")', "+SUM(A1)", "-2+3", "@cmd"]
    new_rows = []
    for i, row in enumerate(rows):
        fields = row.split(",")
        if i < len(evil_ids):
            fields[0] = '"' + evil_ids[i].replace('"', '""') + '"'
        new_rows.append(",".join(fields))
    body = "\n".join([header, *new_rows]) + "\n"
    dev = _device(api)
    r = api.post(f"/api/v1/devices/{dev}/imports",
                 files=_files(body.encode(), (recorded / "frames.csv").read_bytes()))  # fmt: skip
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    out = api.get(f"/api/v1/sessions/{sid}/poses.csv")
    assert out.status_code == 200
    got = list(csv.reader(io.StringIO(out.text)))
    ids = [row[0] for row in got[1:]]
    for evil, cell in zip(evil_ids, ids, strict=False):
        assert cell == "'" + evil, (evil, cell)
    assert all(not c.startswith(("=", "+", "-", "@", "\t", "\r")) for c in ids)
    # numeric cells are untouched: some intended values are negative and stay numbers
    numbers = [row[2:10] for row in got[1:]]
    flat = [float(v) for row in numbers for v in row]
    assert any(v < 0 for v in flat)
    assert any(c.startswith("-") for row in numbers for c in row)


# --------------------------------------------------------------------------- uploads


def test_a_megabyte_line_is_not_echoed_in_the_error(api: Api, recorded: Path) -> None:
    dev = _device(api)
    poses = (recorded / "poses.csv").read_bytes()
    junk = b"x" * (3 * 1024 * 1024)  # one 3 MB line, no newline
    cases = {
        "frames header": _files(poses, junk),
        "frames data line": _files(poses, b"t_s,x_mm,y_mm,z_mm,qw,qx,qy,qz,valid\n" + junk),
        "poses header": _files(junk[: 1024 * 1024], (recorded / "frames.csv").read_bytes()),
    }
    for what, files in cases.items():
        r = api.post(f"/api/v1/devices/{dev}/imports", files=files)
        assert r.status_code == 422, (what, r.status_code)
        assert len(r.content) < 1200, (what, len(r.content))
        assert len(r.json()["detail"]) <= 500
    for fmt in ("plus", "alignrt", "csv"):
        data = {"format": fmt, "columns": "t=t_s"} if fmt == "csv" else {"format": fmt}
        r = api.post(f"/api/v1/devices/{dev}/imports", files=_files(poses, junk), data=data)
        assert r.status_code == 422, (fmt, r.text[:300])
        assert len(r.content) < 1200, (fmt, len(r.content))


def test_streamed_frames_parse_equals_the_text_parse(recorded: Path, monkeypatch) -> None:
    import app.importers.csvfiles as csvfiles

    text = (recorded / "frames.csv").read_bytes()
    monkeypatch.setattr(csvfiles, "STREAM_CHUNK_BYTES", 997)  # cut everywhere
    want = parse_frames_csv(text)
    for variant in (text, text.replace(b"\n", b"\r\n"), b"\xef\xbb\xbf" + text):
        got = parse_frames_csv_file(io.BytesIO(variant))
        for col in ("t_s", "position_mm", "quat_wxyz", "valid"):
            np.testing.assert_array_equal(getattr(got, col), getattr(want, col))
    lines = text.decode().splitlines()
    bad = {
        "a bad number": [*lines[:500], "1.0,abc" + ",0" * 7, *lines[500:]],
        "backwards time": [*lines[:300], lines[299], *lines[300:]],
        "a short row": [*lines[:700], "1,2,3", *lines[700:]],
        "a blank line inside": [*lines[:400], "", *lines[400:410]],
    }
    for what, ls in bad.items():
        raw = ("\n".join(ls) + "\n").encode()
        try:
            expected = str(parse_frames_csv(raw))
        except CsvFormatError as exc:
            expected = str(exc)
        try:
            got_msg = str(parse_frames_csv_file(io.BytesIO(raw)))
        except CsvFormatError as exc:
            got_msg = str(exc)
        assert got_msg == expected, what


def _raw_request(port: int, head: bytes, body_prefix: bytes = b"") -> tuple[bytes, float]:
    """Send request headers (and maybe a little body), then read the answer at once."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        started = time.monotonic()
        s.sendall(head + body_prefix)
        s.settimeout(10)
        data = b""
        while b"\r\n\r\n" not in data or len(data) < data.find(b"\r\n\r\n") + 60:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        return data, time.monotonic() - started


def test_anonymous_upload_is_refused_before_its_body_is_read(db_url: str, tmp_path: Path) -> None:
    db = Database(db_url)
    try:
        tokens, _ = make_tokens(db)
    finally:
        db.dispose()
    declared = 60 * 1024 * 1024
    with serve(db_url, tmp_path, TRACKQA_START_WORKER="false") as srv:
        for auth, code in ((b"", "unauthorized"),
                           (b"Authorization: Bearer tqa_not-a-real-token\r\n", "invalid_token"),
                           (b"Cookie: trackqa_session=forged\r\n", "invalid_token")):  # fmt: skip
            head = (
                b"POST /api/v1/devices/1/imports HTTP/1.1\r\nHost: 127.0.0.1\r\n" + auth
                + b"Content-Type: multipart/form-data; boundary=XyZ\r\n"
                + f"Content-Length: {declared}\r\n\r\n".encode()
            )  # fmt: skip
            # Nothing of the 60 MB body is sent: the answer must come anyway.
            data, took = _raw_request(srv.port, head)
            status_line = data.split(b"\r\n", 1)[0]
            assert status_line.startswith(b"HTTP/1.1 401"), data[:300]
            body = json.loads(data.split(b"\r\n\r\n", 1)[1])
            assert body["code"] == code
            assert took < 5.0
            # with a first slice of the body already sent, still the same answer
            data, _ = _raw_request(srv.port, head, b"--XyZ\r\n" + b"a" * 65536)
            assert data.startswith(b"HTTP/1.1 401"), data[:300]
        # JSON bodies too, and a valid token still works
        r = httpx.post(f"{srv.base_url}/api/v1/devices", content=b"{" * 1000)
        assert r.status_code == 401
        r = httpx.post(f"{srv.base_url}/api/v1/devices", json={"name": "ok", "kind": "ir"},
                       headers={"Authorization": f"Bearer {tokens['admin']}"})  # fmt: skip
        assert r.status_code == 201, r.text
        assert "Traceback" not in srv.log()


def test_frames_export_is_streamed_and_exact(db_url: str, tmp_path: Path, recorded: Path) -> None:
    db = Database(db_url)
    try:
        tokens, _ = make_tokens(db)
    finally:
        db.dispose()
    auth = {"Authorization": f"Bearer {tokens['admin']}"}
    with (
        serve(db_url, tmp_path, TRACKQA_START_WORKER="false") as srv,
        httpx.Client(base_url=srv.base_url, headers=auth, timeout=60) as c,
    ):
        dev = c.post("/api/v1/devices", json={"name": "stream", "kind": "ir"}).json()["id"]
        files = _files((recorded / "poses.csv").read_bytes(),
                       (recorded / "frames.csv").read_bytes())  # fmt: skip
        r = c.post(f"/api/v1/devices/{dev}/imports", files=files)
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        with c.stream("GET", f"/api/v1/sessions/{sid}/frames.csv") as resp:
            assert resp.status_code == 200
            assert resp.headers.get("transfer-encoding") == "chunked"
            assert "content-length" not in resp.headers
            assert resp.headers["content-type"].startswith("text/csv")
            pieces = list(resp.iter_bytes())  # decoded: the export travels gzipped
        assert c.get(f"/api/v1/sessions/{sid + 1000}/frames.csv").status_code == 404
    got = b"".join(pieces).decode()
    db = Database(db_url)
    try:
        with db.session() as s:
            _, frames = load_raw(s, sid)
    finally:
        db.dispose()
    assert got == frames_csv_text(frames)
    assert len(frames) > 1000
    # and it reads back exactly as the recording
    np.testing.assert_array_equal(parse_frames_csv(got).t_s, frames.t_s)


def test_an_admin_cannot_revoke_the_token_of_the_request(api: Api) -> None:
    tokens = api.get("/api/v1/tokens").json()["items"]
    mine = [t for t in tokens if t["user_id"] == api.users["admin"]]
    assert len(mine) == 1
    r = api.delete(f"/api/v1/tokens/{mine[0]['id']}")
    assert r.status_code == 409 and r.json()["code"] == "conflict"
    assert api.get("/api/v1/auth/me").status_code == 200
    # another admin's, or a physicist's token, can be revoked
    other = next(t for t in tokens if t["user_id"] == api.users["physicist"])
    assert api.delete(f"/api/v1/tokens/{other['id']}").status_code == 204
    assert api.get("/api/v1/auth/me", "physicist").status_code == 401


def test_the_schema_documents_the_real_error_body(api: Api) -> None:
    schema = api.client.get("/api/v1/openapi.json").json()
    comps = schema["components"]["schemas"]
    assert "HTTPValidationError" not in comps and "ErrorOut" in comps
    assert set(comps["ErrorOut"]["required"]) == {"detail", "code"}
    n = 0
    for path, item in schema["paths"].items():
        for method, op in item.items():
            n += 1
            for status, resp in op["responses"].items():
                if status.startswith(("4", "5")):
                    ref = resp["content"]["application/json"]["schema"]["$ref"]
                    assert ref.endswith("/ErrorOut"), (method, path, status)
            codes = set(op["responses"])
            if path != "/api/v1/health" and not path.startswith("/api/v1/auth/log"):
                assert "401" in codes, (method, path)
            if "{" in path:
                assert "404" in codes and "422" in codes, (method, path)
            if "requestBody" in op:
                assert {"400", "413", "422"} <= codes, (method, path)
            if method in ("post", "patch", "delete"):
                assert "403" in codes, (method, path)
    assert n >= 40
    # and the body a route really sends has that shape
    r = api.post("/api/v1/devices", json={"name": 5})
    assert r.status_code == 422
    assert set(r.json()) == {"detail", "code", "errors"}
    assert sys.getsizeof(r.content) < 5000
