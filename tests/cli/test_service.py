"""``trackqa serve`` really starting, the printed login URL, and ``trackqa user``/``token``."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

from app.api.deps import find_token
from app.storage.engine import Database
from tests.live_servers import REPO, TRACKQA, free_port, stop_process, wait_until_healthy


def _trackqa(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*TRACKQA, *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
        env={**os.environ, **(env or {})},
    )


@contextmanager
def _serve(
    db_url: str, *extra: str, env: dict[str, str] | None = None
) -> Iterator[tuple[str, list[str], subprocess.Popen[str]]]:
    """Start ``trackqa serve``; yields its base URL, the lines printed before it answered."""
    port = free_port()
    proc = subprocess.Popen(
        [*TRACKQA, "serve", "--port", str(port), "--db", db_url, *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=REPO,
        env={**os.environ, **(env or {})},
    )
    base = f"http://127.0.0.1:{port}"
    lines: list[str] = []
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line.rstrip("\n"))
            if line.startswith("trackqa ") and "service on" in line:
                break  # the login URL, if any, follows on the next two lines
        assert lines, "serve printed nothing"
        wait_until_healthy(base, proc, log=lambda: "\n".join(lines))
        yield base, lines, proc
    finally:
        stop_process(proc)


def _read_login_url(proc: subprocess.Popen[str], lines: list[str]) -> str | None:
    assert proc.stdout is not None
    if "one-time" not in "\n".join(lines):
        lines.append(proc.stdout.readline().rstrip("\n"))
        if "one-time" not in lines[-1]:
            return None
        lines.append(proc.stdout.readline().rstrip("\n"))
    urls = [m.group(0) for ln in lines for m in [re.search(r"http://\S+\?token=\S+", ln)] if m]
    return urls[-1] if urls else None


def test_serve_prints_login_url_and_serves_api_and_frontend(tmp_path: Path) -> None:
    db_url = f"sqlite:///{tmp_path / 'serve.db'}"
    with _serve(db_url) as (base, lines, proc):
        url = _read_login_url(proc, lines)
        assert url is not None and url.startswith(f"{base}/?token="), lines
        token = url.split("?token=", 1)[1]
        with httpx.Client(base_url=base) as c:
            assert c.get("/").status_code == 200
            assert c.get("/api/v1/devices").status_code == 401
            r = c.post("/api/v1/auth/login", json={"token": token})
            assert r.status_code == 200 and r.json()["role"] == "admin", r.text
            assert "httponly" in r.headers["set-cookie"].lower()
            assert c.get("/api/v1/users").status_code == 200  # by cookie
            assert c.get("/api/v1/openapi.json").json()["info"]["title"] == "trackqa"
    assert proc.returncode == 0
    # An admin has logged in: the next start prints no login URL.
    with _serve(db_url) as (_, lines, proc):
        assert _read_login_url(proc, lines) is None


def test_serve_demo_answers_quickly_and_seeds_devices(tmp_path: Path) -> None:
    db_url = f"sqlite:///{tmp_path / 'demo.db'}"
    with _serve(db_url, "--demo") as (base, lines, proc):
        url = _read_login_url(proc, lines)
        assert url is not None and "?token=" in url
        assert "demo" in lines[0]
        with httpx.Client(base_url=base) as c:
            assert c.post("/api/v1/auth/login", json={"token": url.split("=", 1)[1]}).is_success
            assert c.get("/api/v1/health").json()["demo"] is True
            for _ in range(200):
                devices = c.get("/api/v1/devices").json()["items"]
                if len(devices) == 3:
                    break
                time.sleep(0.1)
            sources = sorted(d["tracker_source"] for d in devices)
            assert sources == [
                "sim:hd-surface-like",
                "sim:legacy-surface-like",
                "sim:polaris-like",
            ]
            phantoms = c.get("/api/v1/phantoms").json()["items"]
            assert [p["port_url"] for p in phantoms] == ["sim://"]
            assert c.get("/api/v1/health").json()["demo_data"] in ("seeding", "ready")


def test_user_add_prints_token_on_last_line(tmp_path: Path) -> None:
    db_url = f"sqlite:///{tmp_path / 'users.db'}"
    r = _trackqa("user", "add", "olga", "--role", "operator", "--db", db_url)
    assert r.returncode == 0, r.stderr
    token = r.stdout.strip().splitlines()[-1]
    assert re.fullmatch(r"tqa_[A-Za-z0-9_\-]{40,}", token)
    db = Database(db_url)
    try:
        with db.session() as s:
            tok = find_token(s, token, ("api",))
            assert tok is not None and tok.user.name == "olga" and tok.user.role == "operator"
        # TRACKQA_DATABASE_URL is used without --db.
        r = _trackqa("user", "list", env={"TRACKQA_DATABASE_URL": db_url})
        assert r.returncode == 0 and "olga" in r.stdout and "operator" in r.stdout
        r = _trackqa("user", "add", "olga", "--role", "viewer", "--db", db_url)
        assert r.returncode == 2 and "already exists" in r.stderr
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
        r = _trackqa("token", "revoke", token[:14], "--db", db_url)
        assert r.returncode == 0 and "revoked" in r.stdout, r.stderr
        with db.session() as s:
            assert find_token(s, token, ("api",)) is None
    finally:
        db.dispose()


def test_cli_database_errors_are_one_line(tmp_path: Path) -> None:
    r = _trackqa("user", "list", "--db", f"sqlite:///{tmp_path / 'missing' / 'x.db'}")
    assert r.returncode == 2 and "does not exist" in r.stderr and "Traceback" not in r.stderr
    r = _trackqa("user", "add", "x", "--role", "god", "--db", "sqlite://")
    assert r.returncode == 2 and "invalid choice" in r.stderr
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = str(busy.getsockname()[1])
        r = _trackqa("serve", "--port", port, "--db", f"sqlite:///{tmp_path / 's.db'}")
    assert r.returncode == 2 and f"cannot listen on 127.0.0.1:{port}" in r.stderr
    assert "Traceback" not in r.stderr and "token=" not in r.stdout


def test_a_killed_server_leaves_an_interrupted_session_with_its_data(tmp_path: Path) -> None:
    db_url = f"sqlite:///{tmp_path / 'killed.db'}"
    fast = {"TRACKQA_SIM_SPEED": "10"}  # paper-2016 then lasts about three minutes
    with _serve(db_url, env=fast) as (base, lines, proc), httpx.Client(base_url=base) as c:
        url = _read_login_url(proc, lines)
        assert url is not None
        assert c.post("/api/v1/auth/login", json={"token": url.split("=", 1)[1]}).is_success
        body = {"name": "d", "kind": "ir", "tracker_source": "sim:polaris-like"}
        dev = c.post("/api/v1/devices", json=body).json()
        ph = c.post("/api/v1/phantoms", json={"name": "p", "port_url": "sim://"}).json()
        sess = c.post(
            "/api/v1/sessions",
            json={"device_id": dev["id"], "phantom_id": ph["id"], "protocol": "paper-2016"},
        ).json()
        # Wait until the first pose is stored...
        for _ in range(600):
            if c.get(f"/api/v1/sessions/{sess['id']}/poses.csv").text.count("\n") >= 2:
                break
            time.sleep(0.05)
        proc.kill()  # ... then the server dies without any chance to clean up.
        proc.wait(10)
    with _serve(db_url) as (base, _, _proc), httpx.Client(base_url=base) as c:
        admin = _trackqa("user", "add", "later", "--role", "viewer", "--db", db_url)
        token = admin.stdout.strip().splitlines()[-1]
        h = {"Authorization": f"Bearer {token}"}
        # The dead server's lease (5 s by default) must run out before its session is
        # declared interrupted: a live owner in another process would still be renewing it.
        deadline = time.monotonic() + 30.0
        while (got := c.get(f"/api/v1/sessions/{sess['id']}", headers=h).json())[
            "status"
        ] == "running" and time.monotonic() < deadline:
            time.sleep(0.2)
        assert got["status"] == "interrupted", got
        poses = c.get(f"/api/v1/sessions/{sess['id']}/poses.csv", headers=h).text.splitlines()
        assert poses[1].startswith("CT01,")
        frames = c.get(f"/api/v1/sessions/{sess['id']}/frames.csv", headers=h).text
        assert frames.count("\n") > 100  # the first pose's dwell at the tracker's rate
