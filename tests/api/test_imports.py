"""Imports with Idempotency-Key, results equal to the CLI's, exports, reanalysis, trends."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main as cli_main
from app.importers.csvfiles import parse_frames_csv, parse_poses_csv
from tests.api.conftest import Api
from tests.recordings import simulate_recording


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """A simulated daily-quick session (polaris-like) and the CLI's analysis of it."""
    out = tmp_path_factory.mktemp("recorded")
    simulate_recording(out, seed=11)
    return {"dir": out, "truth": json.loads((out / "truth.json").read_text())}


def _cli_json(capsys: pytest.CaptureFixture[str], d: Path, *extra: str) -> dict[str, object]:
    capsys.readouterr()
    assert cli_main(["analyze", str(d / "poses.csv"), str(d / "frames.csv"), "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out)


def _device(api: Api, name: str = "polaris-A") -> int:
    r = api.post("/api/v1/devices", "physicist", json={"name": name, "kind": "ir"})
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def _upload(api: Api, device_id: int, d: Path, key: str | None = None, **fields: str):
    files = {
        "poses": ("poses.csv", (d / "poses.csv").read_bytes(), "text/csv"),
        "frames": ("frames.csv", (d / "frames.csv").read_bytes(), "text/csv"),
    }
    headers = {"Idempotency-Key": key} if key else {}
    return api.post(
        f"/api/v1/devices/{device_id}/imports", "operator", files=files, data=fields,
        headers=headers,
    )  # fmt: skip


def test_import_idempotent_result_equals_cli(
    api: Api, recorded: dict[str, object], capsys: pytest.CaptureFixture[str]
) -> None:
    d = Path(str(recorded["dir"]))
    dev = _device(api)
    r = _upload(api, dev, d, key="qa-2026-12-14-A", conditions='{"room_lights": "off"}')
    assert r.status_code == 201, r.text
    first = r.json()
    assert first["status"] == "completed" and first["source"] == "import"
    assert first["conditions"] == {"room_lights": "off"}

    retry = _upload(api, dev, d, key="qa-2026-12-14-A", conditions='{"room_lights": "off"}')
    assert retry.status_code == 200, retry.text
    assert retry.json()["id"] == first["id"]
    listed = api.get(f"/api/v1/sessions?device_id={dev}", "viewer").json()
    assert listed["total"] == 1

    doc = api.get(f"/api/v1/sessions/{first['id']}/result", "viewer").json()
    assert doc == _cli_json(capsys, d)
    assert first["verdict"] == doc["verdict"]["status"]
    # The polaris-like preset is far inside the SRS tolerances (method notes, Table I).
    assert doc["verdict"]["status"] == "ok"
    assert max(doc["evaluation"]["max_rmse"][a] for a in ("lr_mm", "si_mm", "ap_mm")) < 0.5

    # Without a key, the same upload is a new session.
    again = _upload(api, dev, d)
    assert again.status_code == 201 and again.json()["id"] != first["id"]


def test_exports_round_trip_bit_exactly(api: Api, recorded: dict[str, object]) -> None:
    d = Path(str(recorded["dir"]))
    dev = _device(api)
    sid = _upload(api, dev, d).json()["id"]
    frames_text = api.get(f"/api/v1/sessions/{sid}/frames.csv", "viewer")
    poses_text = api.get(f"/api/v1/sessions/{sid}/poses.csv", "viewer")
    assert frames_text.status_code == 200 and frames_text.headers["content-type"].startswith(
        "text/csv"
    )
    orig_f = parse_frames_csv((d / "frames.csv").read_bytes())
    back_f = parse_frames_csv(frames_text.content)
    for col in ("t_s", "position_mm", "quat_wxyz", "valid", "device_frame"):
        np.testing.assert_array_equal(getattr(back_f, col), getattr(orig_f, col))
    assert frames_text.text == (d / "frames.csv").read_text()
    orig_p = parse_poses_csv((d / "poses.csv").read_bytes())
    back_p = parse_poses_csv(poses_text.content)
    assert back_p.pose_id == orig_p.pose_id and back_p.phase == orig_p.phase
    for col in ("intended", "achieved", "t_start_s", "t_end_s"):
        np.testing.assert_array_equal(getattr(back_p, col), getattr(orig_p, col))


def test_reanalysis_keeps_the_old_result(
    api: Api, recorded: dict[str, object], capsys: pytest.CaptureFixture[str]
) -> None:
    d = Path(str(recorded["dir"]))
    sid = _upload(api, _device(api), d).json()["id"]
    before = api.get(f"/api/v1/sessions/{sid}/result").json()
    r = api.post(f"/api/v1/sessions/{sid}/reanalyze", "operator", json={"method": "sequential"})
    assert r.status_code == 403
    r = api.post(f"/api/v1/sessions/{sid}/reanalyze", "physicist", json={"method": "sequential"})
    assert r.status_code == 201, r.text
    assert r.json()["method"] == "sequential" and r.json()["is_current"] is True
    history = api.get(f"/api/v1/sessions/{sid}/results").json()
    assert [h["method"] for h in history] == ["joint", "sequential"]
    assert [h["is_current"] for h in history] == [False, True]
    old = api.get(f"/api/v1/sessions/{sid}/results/{history[0]['id']}").json()
    assert old["document"] == before
    now = api.get(f"/api/v1/sessions/{sid}/result").json()
    assert now == _cli_json(capsys, d, "--method", "sequential")
    # Re-analysis against the conventional profile: its limits appear in the document.
    r = api.post(f"/api/v1/sessions/{sid}/reanalyze", "physicist", json={"profile": "conventional"})
    assert r.status_code == 201, r.text
    assert r.json()["document"]["verdict"]["profile"] == "conventional"
    assert len(api.get(f"/api/v1/sessions/{sid}/results").json()) == 3


def test_import_errors_are_precise(api: Api, recorded: dict[str, object]) -> None:
    d = Path(str(recorded["dir"]))
    dev = _device(api)
    bad = (d / "frames.csv").read_text().splitlines()
    bad[5] = bad[5].replace(",", ",abc,", 1)
    files = {
        "poses": ("poses.csv", (d / "poses.csv").read_bytes()),
        "frames": ("my-frames.csv", ("\n".join(bad) + "\n").encode()),
    }
    r = api.post(f"/api/v1/devices/{dev}/imports", "operator", files=files)
    assert r.status_code == 422, r.text
    assert r.json()["detail"].startswith("my-frames.csv:6:"), r.json()
    hostile = {**files, "frames": ("../../etc/my-frames.csv", files["frames"][1])}
    r = api.post(f"/api/v1/devices/{dev}/imports", "operator", files=hostile)
    assert r.status_code == 422 and r.json()["detail"].startswith("my-frames.csv:6:"), r.text
    r = api.post(f"/api/v1/devices/{dev}/imports", "operator", files=files, data={"format": "jpeg"})
    assert r.status_code == 422 and "unknown format" in r.json()["detail"]
    r = api.post(f"/api/v1/devices/{dev}/imports", "viewer", files=files)
    assert r.status_code == 403
    r = api.post("/api/v1/devices/999/imports", "operator", files=files)
    assert r.status_code == 404
    assert api.get("/api/v1/sessions").json()["total"] == 0


def test_trends_carry_levels_and_verdicts(api: Api, recorded: dict[str, object]) -> None:
    d = Path(str(recorded["dir"]))
    dev = _device(api)
    ids = [
        _upload(api, dev, d, conditions=json.dumps({"room_lights": lights})).json()["id"]
        for lights in ("on", "off")
    ]
    doc = api.get(f"/api/v1/sessions/{ids[0]}/result").json()
    r = api.get(f"/api/v1/devices/{dev}/trends?metric=max_rmse.si_mm", "viewer")
    assert r.status_code == 200, r.text
    t = r.json()
    assert [p["session_id"] for p in t["points"]] == ids
    assert t["points"][0]["value"] == doc["evaluation"]["max_rmse"]["si_mm"]
    assert [p["conditions"]["room_lights"] for p in t["points"]] == ["on", "off"]
    assert t["tolerance"] == doc["profile"]["translation_tolerance_mm"]
    assert t["action"] == doc["profile"]["translation_action_mm"]
    assert all(p["verdict"] == doc["verdict"]["status"] for p in t["points"])
    r = api.get(f"/api/v1/devices/{dev}/trends?metric=max_rmse.yaw_deg&from=2999-01-01T00:00:00Z")
    assert r.status_code == 200 and r.json()["points"] == []
    r = api.get(f"/api/v1/devices/{dev}/trends?metric=bogus.metric")
    assert r.status_code == 422 and "unknown metric" in r.json()["detail"]


def test_failed_analysis_keeps_the_raw_data(api: Api, recorded: dict[str, object]) -> None:
    d = Path(str(recorded["dir"]))
    dev = _device(api)
    rows = (d / "poses.csv").read_text().splitlines()
    # Two calibration translations are too few to calibrate.
    kept = [rows[0], rows[1], rows[2]] + [r for r in rows[1:] if r.startswith("E-")]
    files = {
        "poses": ("poses.csv", ("\n".join(kept) + "\n").encode()),
        "frames": ("frames.csv", (d / "frames.csv").read_bytes()),
    }
    r = api.post(f"/api/v1/devices/{dev}/imports", "operator", files=files)
    assert r.status_code == 422 and r.json()["code"] == "analysis_failed", r.text
    sessions = api.get(f"/api/v1/sessions?device_id={dev}").json()["items"]
    assert len(sessions) == 1 and sessions[0]["status"] == "failed"
    assert sessions[0]["failure_reason"]
    poses = api.get(f"/api/v1/sessions/{sessions[0]['id']}/poses.csv").text.splitlines()
    assert len(poses) == len(kept)
    # A device with sessions cannot be deleted, only deactivated.
    r = api.delete(f"/api/v1/devices/{dev}", "physicist")
    assert r.status_code == 409 and r.json()["code"] == "in_use", r.text
    assert api.patch(f"/api/v1/devices/{dev}", "physicist", json={"active": False}).is_success


def test_server_faults_are_json_without_traceback(api: Api) -> None:
    app = api.client.app  # type: ignore[attr-defined]

    @app.get("/api/v1/test-fault")
    def fault() -> None:
        raise RuntimeError("secret internal detail /etc/passwd")

    r = api.client.get("/api/v1/test-fault")
    assert r.status_code == 500
    assert r.json() == {
        "detail": "internal server error; the details are in the server log",
        "code": "internal_error",
    }
    assert "secret" not in r.text and "Traceback" not in r.text


def test_generic_csv_import_matches_the_project_format(
    api: Api, recorded: dict[str, object], capsys: pytest.CaptureFixture[str]
) -> None:
    """The same recording as a vendor-style table (cm, semicolons, own column names)."""
    d = Path(str(recorded["dir"]))
    f = parse_frames_csv((d / "frames.csv").read_bytes())
    lines = ["Time;PX;PY;PZ;Q0;Q1;Q2;Q3;State"]
    for i in range(len(f)):
        p = f.position_mm[i] / 10.0
        q = f.quat_wxyz[i]
        state = "ok" if f.valid[i] else "missing"
        cells = [repr(float(f.t_s[i])), *(repr(float(v)) for v in p), *(repr(float(v)) for v in q)]
        lines.append(";".join([*cells, state]))
    files = {
        "poses": ("poses.csv", (d / "poses.csv").read_bytes()),
        "frames": ("vendor.csv", ("\n".join(lines) + "\n").encode()),
    }
    columns = "t=Time,x=PX,y=PY,z=PZ,qw=Q0,qx=Q1,qy=Q2,qz=Q3,valid=State,unit=cm"
    dev = _device(api)
    r = api.post(
        f"/api/v1/devices/{dev}/imports", "operator", files=files,
        data={"format": "csv", "columns": columns},
    )  # fmt: skip
    assert r.status_code == 201, r.text
    doc = api.get(f"/api/v1/sessions/{r.json()['id']}/result").json()
    cli = _cli_json(capsys, d)
    assert doc["verdict"]["status"] == cli["verdict"]["status"]
    for axis, v in cli["evaluation"]["max_rmse"].items():
        assert doc["evaluation"]["max_rmse"][axis] == pytest.approx(v, rel=1e-6, abs=1e-9)
    np.testing.assert_allclose(doc["calibration"]["R_HA"], cli["calibration"]["R_HA"], atol=1e-9)
    r = api.post(
        f"/api/v1/devices/{dev}/imports", "operator", files=files,
        data={"format": "csv", "columns": "t=Nope"},
    )  # fmt: skip
    assert r.status_code == 422 and r.json()["detail"].startswith("vendor.csv")


@pytest.fixture(scope="module")
def acquired(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``trackqa acquire``: paper-2016 from the simulated phantom behind its socket, driven
    by the serial driver, with the polaris-like tracker watching it (virtual time)."""
    out = tmp_path_factory.mktemp("acquired")
    assert cli_main(["acquire", "--phantom", "sim://?seed=3", "--tracker", "sim:polaris-like",
                     "--protocol", "paper-2016", "--out", str(out), "--speed", "max",
                     "--seed", "8", "--quiet"]) == 0  # fmt: skip
    return out


def test_acquired_files_import_with_their_move_times(
    api: Api, acquired: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.storage import repository as repo

    file_poses = parse_poses_csv((acquired / "poses.csv").read_bytes())
    assert file_poses.move_times() is not None
    dev = _device(api)
    r = _upload(api, dev, acquired)
    assert r.status_code == 201 and r.json()["status"] == "completed", r.text
    sid = r.json()["id"]
    doc = api.get(f"/api/v1/sessions/{sid}/result", "viewer").json()
    # the import analyses exactly as the files do
    assert doc == _cli_json(capsys, acquired)
    timing = doc["timing"]
    assert timing["reliable"] and abs(timing["estimated_offset_s"]) < 0.05, timing
    assert timing["applied"] is False and timing["time_offset_s"] == 0.0
    assert {p["dwell_end"] for p in doc["evaluation"]["poses"]} == {"fixed"}

    # stored in the pose blocks as a live session's are, and given back bit-exactly
    with api.db.session() as s:
        stored, _ = repo.load_raw(s, sid)
    assert stored.extra["dwell_end"] == file_poses.extra["dwell_end"]
    for key in ("t_move_s", "t_settled_s"):
        np.testing.assert_array_equal(stored.extra[key], file_poses.extra[key])
    exported = api.get(f"/api/v1/sessions/{sid}/poses.csv", "viewer").text
    assert exported == (acquired / "poses.csv").read_text()

    # the same files without the columns: the phantom's lag reads as a clock offset again
    old = acquired / "old"
    old.mkdir(exist_ok=True)
    lines = (acquired / "poses.csv").read_text().splitlines()
    assert lines[0].endswith(",dwell_end,t_move_s,t_settled_s")
    (old / "poses.csv").write_text("\n".join(ln.rsplit(",", 3)[0] for ln in lines) + "\n")
    (old / "frames.csv").write_bytes((acquired / "frames.csv").read_bytes())
    r = _upload(api, dev, old)
    assert r.status_code == 201, r.text
    lagged = api.get(f"/api/v1/sessions/{r.json()['id']}/result", "viewer").json()["timing"]
    assert lagged["applied"] and lagged["time_offset_s"] < -0.1, lagged


def test_import_refuses_hostile_move_times(api: Api, acquired: Path) -> None:
    lines = (acquired / "poses.csv").read_text().splitlines()
    cells = lines[5].split(",")
    cells[-1] = "inf"  # pose 5's t_settled_s, on line 6 of the file
    bad = "\n".join([*lines[:5], ",".join(cells), *lines[6:]]) + "\n"
    dev = _device(api)
    r = api.post(
        f"/api/v1/devices/{dev}/imports", "operator",
        files={"poses": ("poses.csv", bad.encode(), "text/csv"),
               "frames": ("frames.csv", (acquired / "frames.csv").read_bytes(), "text/csv")},
    )  # fmt: skip
    assert r.status_code == 422, r.text
    assert r.json() == {
        "detail": "poses.csv:6: t_settled_s is inf; move times must be finite",
        "code": "bad_file",
    }
    assert api.get(f"/api/v1/sessions?device_id={dev}", "viewer").json()["total"] == 0
