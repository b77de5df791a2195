"""Sessions over HTTP: run on the simulated phantom and tracker, follow SSE, fetch the
result; 409 on a busy phantom; abort keeps the data; interrupted sessions after a crash."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from app.storage import repository as repo
from app.storage.models import Device, Phantom
from tests.api.conftest import Api, api_for


def _setup(api: Api, preset: str = "polaris-like") -> tuple[int, int]:
    d = api.post(
        "/api/v1/devices",
        "physicist",
        json={"name": f"dev-{preset}", "kind": "ir", "tracker_source": f"sim:{preset}"},
    )
    p = api.post("/api/v1/phantoms", "physicist", json={"name": "hexa", "port_url": "sim://"})
    assert d.status_code == 201 and p.status_code == 201, (d.text, p.text)
    return int(d.json()["id"]), int(p.json()["id"])


def _events(api: Api, sid: int, role: str = "viewer") -> Iterator[tuple[str, dict[str, Any]]]:
    with api.client.stream("GET", f"/api/v1/sessions/{sid}/events", headers=api.h(role)) as s:
        assert s.status_code == 200
        assert s.headers["content-type"].startswith("text/event-stream")
        event = None
        for line in s.iter_lines():
            if line.startswith("event: "):
                event = line[len("event: ") :]
            elif line.startswith("data: "):
                assert event is not None
                yield event, json.loads(line[len("data: ") :])
                event = None


def _start(api: Api, dev: int, ph: int, **extra: Any) -> dict[str, Any]:
    body = {"device_id": dev, "phantom_id": ph, "protocol": "daily-quick", **extra}
    r = api.post("/api/v1/sessions", "operator", json=body)
    assert r.status_code == 202, r.text
    return r.json()


def test_full_simulated_session_over_http(api_worker: Api) -> None:
    api = api_worker
    dev, ph = _setup(api)
    sess = _start(api, dev, ph, conditions={"room_lights": "on"})
    # The worker may pick the session up before the answer is written: not yet final.
    assert sess["status"] in ("queued", "running")
    assert sess["requested_by_id"] == api.users["operator"]
    assert sess["requested_by_name"] == "operator-user"

    events = list(_events(api, sess["id"]))
    kinds = [e for e, _ in events]
    progress = [d for e, d in events if e == "progress"]
    assert kinds[-1] == "status" and events[-1][1]["status"] == "completed"
    assert "status" not in kinds[:-1] or all(
        d["status"] not in ("completed", "failed", "aborted") for e, d in events[:-1]
    )
    ks = [d["k"] for d in progress]
    assert ks == sorted(ks) and ks[-1] == progress[-1]["n"] == 25  # daily-quick: 9 + 6 + 10
    assert {"calibration-translation", "calibration-rotation", "evaluation"} <= {
        d["phase"] for d in progress
    }
    assert all(d["eta_s"] >= 0 for d in progress)
    final = events[-1][1]
    doc = api.get(f"/api/v1/sessions/{sess['id']}/result", "viewer").json()
    assert final["verdict"] == doc["verdict"]["status"] == "ok"
    assert final["result_id"] == api.get(f"/api/v1/sessions/{sess['id']}").json()["result_id"]

    # Polaris-like noise is ~0.1 mm: every translational max RMSE far below SRS tolerance.
    rmse = doc["evaluation"]["max_rmse"]
    assert 0.0 < max(rmse["lr_mm"], rmse["si_mm"], rmse["ap_mm"]) < 0.5
    assert doc["evaluation"]["untracked"] == []
    # The calibration recovers the simulator's hidden extrinsics.
    truth = api.get("/api/v1/audit?action=session.simulated", "physicist").json()["items"]
    assert len(truth) == 1 and truth[0]["entity_id"] == str(sess["id"])
    ext = truth[0]["detail"]["extrinsics"]
    err = Rotation.from_matrix(doc["calibration"]["R_HA"]) * Rotation.from_matrix(ext["R_HA"]).inv()
    assert np.degrees(err.magnitude()) < 0.5
    assert np.linalg.norm(np.subtract(doc["calibration"]["delta_HN_mm"], ext["delta_HN_mm"])) < 2.0

    got = api.get(f"/api/v1/sessions/{sess['id']}", "viewer").json()
    assert got["status"] == "completed" and got["verdict"] == "ok"
    assert got["started_at"] and got["finished_at"] and got["conditions"] == {"room_lights": "on"}
    # A finished session's stream is just its final status.
    again = list(_events(api, sess["id"]))
    assert [e for e, _ in again] == ["status"] and again[0][1]["status"] == "completed"
    listed = api.get(f"/api/v1/sessions?device_id={dev}&status=completed").json()
    assert listed["total"] == 1 and listed["items"][0]["id"] == sess["id"]
    assert api.get(f"/api/v1/sessions?device_id={dev}&status=failed").json()["total"] == 0


def test_busy_phantom_409_and_abort_keeps_data(api_paced: Api) -> None:
    api = api_paced
    dev, ph = _setup(api)
    sess = _start(api, dev, ph)
    seen = 0
    for event, data in _events(api, sess["id"]):
        if event == "progress" and data["k"] >= 4 and not seen:
            # The phantom is busy: a second session is refused while this one runs.
            r = api.post(
                "/api/v1/sessions",
                "operator",
                json={"device_id": dev, "phantom_id": ph, "protocol": "daily-quick"},
            )
            assert r.status_code == 409 and r.json()["code"] == "busy", r.text
            assert "busy" in r.json()["detail"]
            assert api.post(f"/api/v1/sessions/{sess['id']}/abort", "viewer").status_code == 403
            r = api.post(f"/api/v1/sessions/{sess['id']}/abort", "operator")
            assert r.status_code == 200, r.text
            seen = data["k"]
        if event == "status" and data["status"] in ("completed", "aborted", "failed"):
            assert data["status"] == "aborted"
            break
    assert seen >= 4
    got = api.get(f"/api/v1/sessions/{sess['id']}").json()
    assert got["status"] == "aborted" and "aborted by operator-user" in got["failure_reason"]
    poses = api.get(f"/api/v1/sessions/{sess['id']}/poses.csv").text.strip().splitlines()
    frames = api.get(f"/api/v1/sessions/{sess['id']}/frames.csv").text.strip().splitlines()
    assert 3 <= len(poses) - 1 < 25  # the completed poses, not the whole protocol
    assert len(frames) - 1 > 10 * (len(poses) - 1)
    r = api.get(f"/api/v1/sessions/{sess['id']}/result")
    assert r.status_code == 404 and r.json()["code"] == "no_result"
    r = api.post(f"/api/v1/sessions/{sess['id']}/abort", "operator")
    assert r.status_code == 409
    # The phantom is free again.
    nxt = _start(api, dev, ph)
    assert api.post(f"/api/v1/sessions/{nxt['id']}/abort", "operator").status_code == 200


def test_session_requests_are_validated(api_worker: Api) -> None:
    api = api_worker
    dev, ph = _setup(api)
    cases = [
        ({"device_id": 999, "phantom_id": ph}, 422, "device 999"),
        ({"device_id": dev, "phantom_id": 999}, 422, "phantom 999"),
        ({"device_id": dev, "phantom_id": ph, "protocol": "nope"}, 422, "nope"),
        ({"device_id": dev, "phantom_id": ph, "profile": "nope"}, 422, "nope"),
        ({"device_id": dev, "phantom_id": ph, "method": "magic"}, 422, "method"),
        ({"device_id": dev, "phantom_id": ph, "conditions": {"x": "\u0007"}}, 422, "control"),
    ]
    for body, status, needle in cases:
        r = api.post("/api/v1/sessions", "operator", json=body)
        assert r.status_code == status and needle in r.json()["detail"], (body, r.text)
    assert api.get("/api/v1/sessions").json()["total"] == 0


def test_interrupted_session_is_marked_and_keeps_data(db_url: str) -> None:
    """A session left running by a dead server is `interrupted` at the next start."""
    from app.core.data import FrameSet
    from app.settings import Settings
    from app.storage.engine import Database

    db = Database(db_url)
    with db.transaction() as s:
        s.add(Device(name="d", kind="ir", tracker_source="sim:polaris-like"))
        s.add(Phantom(name="p", port_url="sim://"))
        s.flush()
        sess = repo.create_session(
            s, device_id=1, phantom_id=1, profile_name="srs", profile_version=1,
            protocol_name="daily-quick", protocol_version=1, status="running",
        )  # fmt: skip
        n = 7
        frames = FrameSet(
            t_s=np.arange(n) * 0.1,
            position_mm=np.arange(3 * n, dtype=float).reshape(n, 3),
            quat_wxyz=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
            valid=np.ones(n, dtype=bool),
        )
        repo.save_pose_block(
            s, sess.id, frames, pose_id="CT01", phase="calibration-translation",
            intended=np.zeros(6), t_start_s=0.0, t_end_s=0.6,
        )  # fmt: skip
        sid = sess.id
    db.dispose()
    gen = api_for(Settings(database_url=db_url, sim_speed=1.0))
    api = next(gen)
    try:
        got = api.get(f"/api/v1/sessions/{sid}").json()
        assert got["status"] == "interrupted" and "kept" in got["failure_reason"]
        text = api.get(f"/api/v1/sessions/{sid}/frames.csv").text.strip().splitlines()
        assert len(text) == 1 + n
        assert text[2].split(",")[1:4] == ["3.000000", "4.000000", "5.000000"]
        events = list(_events(api, sid))
        assert [e for e, _ in events] == ["status"] and events[0][1]["status"] == "interrupted"
        # The phantom is free again after recovery.
        dev_id, ph_id = 1, 1
        r = api.post(
            "/api/v1/sessions", "operator",
            json={"device_id": dev_id, "phantom_id": ph_id, "protocol": "daily-quick"},
        )  # fmt: skip
        assert r.status_code == 202, r.text
        assert api.post(f"/api/v1/sessions/{r.json()['id']}/abort", "operator").status_code == 200
    finally:
        gen.close()
