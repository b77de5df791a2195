"""The static dashboard routes: content types, no auth, nothing outside ``frontend/``."""

from __future__ import annotations

import gzip
import re
from pathlib import Path

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from app.api.frontend import (
    FRONTEND_DIR,
    PLOTLY_PARTIAL_VERSION,
    PLOTLY_PARTIALS,
    VENDOR_DIR,
    mount_frontend,
    plotly_bundle_path,
)


@pytest.fixture(scope="module")
def client() -> TestClient:
    app = FastAPI()
    mount_frontend(app)
    return TestClient(app)


@pytest.mark.parametrize(
    ("path", "ctype"),
    [
        ("/", "text/html"),
        ("/js/app.js", "text/javascript"),
        ("/js/pages/session.js", "text/javascript"),
        ("/css/app.css", "text/css"),
        ("/favicon.ico", "image/svg+xml"),
    ],
)
def test_static_files_are_served_with_their_type(client: TestClient, path: str, ctype: str) -> None:
    r = client.get(path)
    assert r.status_code == 200
    assert r.headers["content-type"].startswith(ctype)
    rel = "index.html" if path == "/" else "favicon.svg" if path == "/favicon.ico" else path[1:]
    assert r.content == (FRONTEND_DIR / rel).read_bytes()


def test_plotly_comes_from_the_installed_package(client: TestClient) -> None:
    r = client.get("/vendor/plotly.min.js")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/javascript")
    assert r.content == plotly_bundle_path().read_bytes()
    assert "plotly.js" in r.text[:400]


@pytest.mark.parametrize(
    ("name", "kind"), [("plotly-basic.min.js", "basic"), ("plotly-gl3d.min.js", "gl3d")]
)
def test_the_partial_plotly_bundles_are_served_compressed_and_are_the_named_release(
    client: TestClient, name: str, kind: str
) -> None:
    assert name in PLOTLY_PARTIALS
    raw = (VENDOR_DIR / name).read_bytes()
    assert f"plotly.js ({kind} - minified) v{PLOTLY_PARTIAL_VERSION}" in raw[:200].decode()
    r = client.get(f"/vendor/{name}", headers={"Accept-Encoding": "identity"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/javascript")
    assert r.content == raw and "content-encoding" not in r.headers
    # Pre-compressed: the body on the wire is gzip of the file, well under half its size.
    with client.stream("GET", f"/vendor/{name}", headers={"Accept-Encoding": "gzip"}) as z:
        wire = b"".join(z.iter_raw())
        assert z.headers["content-encoding"] == "gzip"
    assert gzip.decompress(wire) == raw and len(wire) < len(raw) / 2


@pytest.mark.parametrize(
    "path",
    ["/vendor/README.md", "/vendor/LICENSE", "/vendor/..%2F..%2Fpyproject.toml", "/vendor/x.js"],
)
def test_only_the_plotly_bundles_are_served_from_vendor(client: TestClient, path: str) -> None:
    r = client.get(path)
    assert r.status_code == 404, r.text[:200]
    assert "pyproject" not in r.text or "not found" in r.text


@pytest.mark.parametrize(
    "path",
    ["/js/../../pyproject.toml", "/js/%2e%2e/%2e%2e/pyproject.toml", "/css/nothing.css", "/js/"],
)
def test_nothing_outside_the_frontend_is_served(client: TestClient, path: str) -> None:
    r = client.get(path)
    assert r.status_code == 404
    assert "pyproject" not in r.text or "not found" in r.text


def test_no_file_of_the_dashboard_names_another_host() -> None:
    """Closed networks: no CDN, no web fonts, no absolute URL anywhere in frontend/."""
    files = [p for p in Path(FRONTEND_DIR).rglob("*") if p.is_file()]
    assert any(p.suffix == ".js" for p in files)
    for p in files:
        # An XML namespace names a URI, it fetches nothing.
        text = re.sub(r'xmlns="[^"]*"', "", p.read_text(encoding="utf-8"))
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", text, re.I), p
        assert "@import" not in text and "@font-face" not in text, p
