"""Protocols and tolerance profiles (versioned), HTTP push batches, CORS."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.api.routes.push import PushHub
from app.settings import Settings
from tests.api.conftest import Api, api_for
from tests.recordings import simulate_recording


def test_builtins_are_listed(api: Api) -> None:
    protos = {p["name"]: p for p in api.get("/api/v1/protocols", "viewer").json()}
    assert {"paper-2016", "paper-2016-corners", "daily-quick"} <= set(protos)
    assert protos["paper-2016"]["builtin"] is True
    assert len(protos["paper-2016"]["definition"]["poses"]) == 15 + 6 + 13 * 7
    srs = api.get("/api/v1/profiles/srs", "viewer").json()
    # Version 2 (accuracy and precision judged apart) is current; version 1 stays for the
    # results and sessions judged with it.
    assert srs["version"] == 2 and srs["definition"]["translation_tolerance_mm"] == 0.5
    assert srs["definition"]["metric"] == "accuracy"
    v1 = api.get("/api/v1/profiles/srs/versions/1", "viewer").json()
    assert v1["definition"]["metric"] == "rmse" and v1["builtin"] is True


def test_new_profile_version_is_used_by_reanalysis_and_trends(api: Api, tmp_path: Path) -> None:
    srs = api.get("/api/v1/profiles/srs").json()["definition"]
    # So tight that a daily calibration's own uncertainty is a sizeable share of it: the
    # weak-calibration refusal is switched off to test the verdict itself.
    tighter = {**srs, "translation_tolerance_mm": 0.05, "translation_action_mm": 0.08,
               "max_calibration_uncertainty_fraction": None}  # fmt: skip
    r = api.post("/api/v1/profiles/srs/versions", "operator", json=tighter)
    assert r.status_code == 403
    r = api.post("/api/v1/profiles/srs/versions", "physicist", json=tighter)
    assert r.status_code == 201, r.text
    assert r.json()["version"] == 3 and r.json()["builtin"] is False
    versions = api.get("/api/v1/profiles/srs/versions").json()
    assert [v["version"] for v in versions] == [1, 2, 3]
    assert api.get("/api/v1/profiles/srs/versions/2").json()["definition"] == srs
    assert api.get("/api/v1/profiles/srs").json()["version"] == 3

    # An import judged with the new version fails it; the old version is still there.
    simulate_recording(tmp_path, seed=5)
    dev = api.post("/api/v1/devices", "physicist", json={"name": "d", "kind": "ir"}).json()["id"]
    files = {n: (f"{n}.csv", (tmp_path / f"{n}.csv").read_bytes()) for n in ("poses", "frames")}
    sess = api.post(f"/api/v1/devices/{dev}/imports", "operator", files=files).json()
    assert sess["profile_version"] == 3 and sess["verdict"] == "action"
    doc = api.get(f"/api/v1/sessions/{sess['id']}/result").json()
    assert doc["verdict"]["profile_version"] == 3
    assert any(r["level"] == "action" for r in doc["verdict"]["reasons"])
    trend = api.get(f"/api/v1/devices/{dev}/trends?metric=max_rmse.si_mm").json()
    assert trend["tolerance"] == 0.05 and trend["action"] == 0.08
    old = api.post(
        f"/api/v1/sessions/{sess['id']}/reanalyze", "physicist",
        json={"profile": "srs", "profile_version": 1},
    )  # fmt: skip
    assert old.status_code == 201 and old.json()["verdict_status"] == "ok"


def test_user_protocol_create_and_validation(api: Api) -> None:
    poses = [
        {"pose_id": f"CT{i}", "phase": "calibration-translation", "lr_mm": x, "si_mm": y}
        for i, (x, y) in enumerate([(0, 0), (5, 0), (0, 5), (5, 5), (-5, 0), (0, -5)])
    ]
    poses += [{"pose_id": "CR1", "phase": "calibration-rotation", "pitch_deg": 2.0}]
    poses += [{"pose_id": "E1", "phase": "evaluation", "lr_mm": 1.0}]
    body = {"name": "my-check", "dwell_s": 3.0, "poses": poses}
    r = api.post("/api/v1/protocols", "physicist", json=body)
    assert r.status_code == 201, r.text
    assert r.json()["version"] == 1 and len(r.json()["definition"]["poses"]) == 8
    assert api.post("/api/v1/protocols", "physicist", json=body).status_code == 409
    r = api.post("/api/v1/protocols/my-check/versions", "physicist", json={**body, "dwell_s": 4})
    assert r.status_code == 201 and r.json()["version"] == 2
    bad = [
        ({**body, "name": "b1", "poses": []}, "poses"),
        ({**body, "name": "b2", "dwell_s": -1}, "dwell_s"),
        ({**body, "name": "b3", "poses": [{**poses[0], "lr_mm": 1e6}]}, "translation"),
        ({**body, "name": "b4", "poses": [{**poses[0], "phase": "warmup"}]}, "phase"),
        ({**body, "name": "b5", "poses": [{**poses[0], "colour": "red"}]}, "colour"),
    ]
    for definition, needle in bad:
        r = api.post("/api/v1/protocols", "physicist", json=definition)
        assert r.status_code == 422 and needle in r.json()["detail"], (needle, r.text)
    r = api.client.post(
        "/api/v1/protocols",
        content=json.dumps(body).replace('"dwell_s": 3.0', '"dwell_s": NaN'),
        headers={**api.h("physicist"), "Content-Type": "application/json"},
    )
    assert r.status_code == 422 and "finite" in r.json()["detail"]
    assert api.get("/api/v1/protocols/nope").status_code == 404
    names = {p["name"] for p in api.get("/api/v1/protocols").json()}
    assert "my-check" in names and not names & {"b1", "b2", "b3", "b4", "b5"}


def _batch(t0: float, n: int = 5, **extra: object) -> dict[str, object]:
    frames = [
        {"t_s": t0 + 0.1 * i, "x_mm": 1.0 * i, "y_mm": 2.0, "z_mm": 3.0,
         "qw": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0, **extra}
        for i in range(n)
    ]  # fmt: skip
    return {"schema": "trackqa.push/1", "frames": frames}


def test_push_batches_are_validated_and_queued(api: Api) -> None:
    dev = api.post("/api/v1/devices", "physicist", json={"name": "d", "kind": "ir"}).json()["id"]
    r = api.post(f"/api/v1/devices/{dev}/frames", "viewer", json=_batch(0.0))
    assert r.status_code == 403
    r = api.post(f"/api/v1/devices/{dev}/frames", "operator", json=_batch(0.0))
    assert r.status_code == 202, r.text
    assert r.json() == {"accepted": 5, "invalid": 0, "last_t_s": 0.4, "waiting": 5}
    # A batch that overlaps the previous one is refused, naming the frame.
    r = api.post(f"/api/v1/devices/{dev}/frames", "operator", json=_batch(0.3))
    assert r.status_code == 422 and "frames[0].t_s" in r.json()["detail"]
    r = api.post(f"/api/v1/devices/{dev}/frames", "operator", json=_batch(1.0, qw=2.0))
    assert r.status_code == 422 and "quaternion" in r.json()["detail"]
    r = api.post(f"/api/v1/devices/{dev}/frames", "operator", json=_batch(1.0, valid=0))
    assert r.status_code == 202 and r.json()["invalid"] == 5 and r.json()["waiting"] == 10
    r = api.post("/api/v1/devices/999/frames", "operator", json=_batch(0.0))
    assert r.status_code == 404
    hub: PushHub = api.client.app.state.push_hub  # type: ignore[attr-defined]
    frames = hub.read(dev)
    np.testing.assert_allclose(frames.t_s, np.r_[np.arange(5) * 0.1, 1.0 + np.arange(5) * 0.1])
    np.testing.assert_array_equal(frames.valid, [True] * 5 + [False] * 5)
    assert frames.host_time_s is not None and np.all(frames.host_time_s > 1.7e9)
    assert len(hub.read(dev)) == 0
    # Every accepted batch is audited, the all-invalid one included; refused ones are not.
    assert api.post(f"/api/v1/devices/{dev}/frames", "operator", json=_batch(5.0)).is_success
    pushes = api.get("/api/v1/audit?action=device.push").json()["items"]
    assert [e["detail"]["n_frames"] for e in pushes] == [5, 5, 5]
    assert {e["user_id"] for e in pushes} == {api.users["operator"]}


@pytest.mark.parametrize("origins", ["", "https://qa.hospital.example"])
def test_cors_is_off_by_default(db_url: str, origins: str) -> None:
    gen = api_for(Settings(database_url=db_url, start_worker=False, cors_origins=origins))
    api = next(gen)
    try:
        r = api.client.get("/api/v1/health", headers={"Origin": "https://qa.hospital.example"})
        allowed = r.headers.get("access-control-allow-origin")
        assert allowed == (origins or None)
        r = api.client.get("/api/v1/health", headers={"Origin": "https://evil.example"})
        assert r.headers.get("access-control-allow-origin") is None
    finally:
        gen.close()
