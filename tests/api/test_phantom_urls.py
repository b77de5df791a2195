"""A phantom's port_url over HTTP: refused at create, at update and at session start.

The attack that emptied a SQLite database (a ``spy://`` URL whose ``?file=`` is the
database, then a session on it) and the SSRF (``socket://`` to an internal host) are
performed here against a real app; a host the administrator listed works against the
real phantom simulator on 127.0.0.1.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import serial
from sqlalchemy import text

from app.hardware.phantom import PhantomSimulator
from app.settings import Settings
from app.storage.models import Phantom
from tests.api.conftest import Api, api_for
from tests.recordings import TWO_POSES

BAD_URLS = [
    "spy:///dev/null?file=/tmp/trackqa-victim",
    "socket://10.255.255.1:80",
    "rfc2217://10.0.0.5:2217",
    "loop://",
    "alt:///dev/ttyUSB0?class=PosixPollSerial",
    "hwgrep://.*",
    "cp2110://0001:0004:00",
    "/dev/ttyUSB0/../../../etc/passwd",
    "socket://127.0.0.1:80?logging=debug",
    "/etc/passwd",
]


@pytest.fixture
def tripwire(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """No refused URL may reach pyserial (so nothing here can leave loopback)."""
    calls: list[str] = []
    real = serial.serial_for_url

    def guarded(url: str, *a: Any, **kw: Any) -> Any:
        if not url.startswith("socket://127.0.0.1:"):
            calls.append(url)
            raise AssertionError(f"serial_for_url({url!r}) was called")
        return real(url, *a, **kw)

    monkeypatch.setattr(serial, "serial_for_url", guarded)
    return calls


@pytest.fixture
def api_hosts(db_url: str) -> Iterator[Api]:
    """The API with its worker, 127.0.0.1 listed as a phantom host, virtual time for sim://."""
    settings = Settings(database_url=db_url, sim_speed=math.inf, phantom_hosts=["127.0.0.1"])
    yield from api_for(settings)


def _device(api: Api) -> int:
    r = api.post(
        "/api/v1/devices",
        "physicist",
        json={"name": "polaris", "kind": "ir", "tracker_source": "sim:polaris-like"},
    )
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


@pytest.mark.parametrize("url", BAD_URLS)
def test_create_and_update_refuse_bad_urls(api: Api, url: str, tripwire: list[str]) -> None:
    r = api.post("/api/v1/phantoms", "physicist", json={"name": "evil", "port_url": url})
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["code"] == "invalid_port_url"
    assert body["detail"].startswith("port_url: ")
    ok = api.post("/api/v1/phantoms", "physicist", json={"name": "hexa", "port_url": "sim://"})
    assert ok.status_code == 201
    pid = ok.json()["id"]
    r = api.patch(f"/api/v1/phantoms/{pid}", "physicist", json={"port_url": url})
    assert r.status_code == 422 and r.json()["code"] == "invalid_port_url", r.text
    assert api.get(f"/api/v1/phantoms/{pid}").json()["port_url"] == "sim://"
    assert api.get("/api/v1/phantoms").json()["total"] == 1
    assert tripwire == []


def test_network_hosts_are_refused_unless_listed(api: Api) -> None:
    # the default list is empty: even loopback is refused
    r = api.post(
        "/api/v1/phantoms", "physicist", json={"name": "net", "port_url": "socket://127.0.0.1:9"}
    )
    assert r.status_code == 422
    assert "'127.0.0.1' is not in TRACKQA_PHANTOM_HOSTS (none are listed)" in r.json()["detail"]


def _db_target(db_url: str, tmp_path: Path) -> Path:
    """The file the attack overwrites: the SQLite database itself, else a stand-in."""
    if db_url.startswith("sqlite:///"):
        return Path(db_url.removeprefix("sqlite:///"))
    target = tmp_path / "stand-in.db"
    target.write_bytes(b"SQLite format 3\x00" + bytes(4096))
    return target


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_spy_attack_leaves_the_database_intact(
    api_hosts: Api, db_url: str, tmp_path: Path, tripwire: list[str]
) -> None:
    api = api_hosts
    target = _db_target(db_url, tmp_path)
    url = f"spy:///dev/null?file={target}"
    dev = _device(api)
    # 1. the API refuses the URL at create
    r = api.post("/api/v1/phantoms", "physicist", json={"name": "spy", "port_url": url})
    assert r.status_code == 422 and r.json()["code"] == "invalid_port_url"
    # 2. a row stored before the check existed (written straight into the database)
    with api.db.session() as s:
        ph = Phantom(name="legacy", port_url=url)
        s.add(ph)
        s.commit()
        pid = ph.id
    before = _digest(target) if not db_url.startswith("sqlite") else None
    r = api.post("/api/v1/sessions", "operator", json={"device_id": dev, "phantom_id": pid})
    assert r.status_code == 422, r.text
    assert r.json()["code"] == "invalid_port_url"
    assert r.json()["detail"].startswith(f"phantom {pid} port_url: the spy:// handler")
    # 3. the worker checks again, for a session that got past the API
    worker = api.client.app.state.worker  # type: ignore[attr-defined]
    sess = worker.start_acquisition(
        device_id=dev, phantom_id=pid, protocol_name="daily-quick", profile_name="srs"
    )
    worker.wait(sess.id, timeout_s=30.0)
    got = api.get(f"/api/v1/sessions/{sess.id}").json()
    assert got["status"] == "failed"
    assert "spy:// handler is not allowed" in got["failure_reason"]
    assert tripwire == []
    # the database answers and is whole
    for path in ("/api/v1/sessions", "/api/v1/phantoms", "/api/v1/devices"):
        assert api.get(path).status_code == 200
    if db_url.startswith("sqlite"):
        with api.db.session() as s:
            assert s.execute(text("PRAGMA integrity_check")).scalar() == "ok"
    else:
        assert _digest(target) == before


def _wait_final(api: Api, sid: int, timeout_s: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = api.get(f"/api/v1/sessions/{sid}").json()
        if got["status"] not in ("queued", "running", "analyzing"):
            return got
        time.sleep(0.1)
    raise AssertionError(f"session {sid} did not finish: {got}")


def test_session_start_rechecks_the_allow_list(api_hosts: Api, db_url: str) -> None:
    # A phantom registered while its host was listed, then the list changed.
    api = api_hosts
    dev = _device(api)
    with api.db.session() as s:
        ph = Phantom(name="old-rig", port_url="socket://10.255.255.1:80")
        s.add(ph)
        s.commit()
        pid = ph.id
    r = api.post("/api/v1/sessions", "operator", json={"device_id": dev, "phantom_id": pid})
    assert r.status_code == 422
    assert "'10.255.255.1' is not in TRACKQA_PHANTOM_HOSTS (127.0.0.1)" in r.json()["detail"]
    assert api.get("/api/v1/sessions").json()["total"] == 0


def test_listed_loopback_host_runs_a_session_on_the_real_simulator(api_hosts: Api) -> None:
    api = api_hosts
    sim = PhantomSimulator(speed=20.0, seed=4)
    host, port = sim.serve_tcp("127.0.0.1", 0)
    try:
        dev = _device(api)
        assert api.post("/api/v1/protocols", "physicist", json=TWO_POSES).status_code == 201
        r = api.post(
            "/api/v1/phantoms",
            "physicist",
            json={"name": "bench", "port_url": f"socket://{host}:{port}"},
        )
        assert r.status_code == 201, r.text
        body = {"device_id": dev, "phantom_id": r.json()["id"], "protocol": "two-poses"}
        r = api.post("/api/v1/sessions", "operator", json=body)
        assert r.status_code == 202, r.text
        got = _wait_final(api, r.json()["id"])
        # two poses cannot be calibrated, so the analysis may fail; the hardware worked
        assert not (got["failure_reason"] or "").startswith("cannot open the hardware"), got
        poses = api.get(f"/api/v1/sessions/{got['id']}/poses.csv").text.splitlines()
        assert [line.split(",")[0] for line in poses[1:]] == ["A", "B"]
        assert sim.commands_received >= 4
    finally:
        sim.close()
