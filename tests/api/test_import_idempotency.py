"""An Idempotency-Key covers the whole import: files and every option.

A retry with the same key and the same request answers the first session (200); the same
key with other files or any other option is refused with 409 ``idempotency_mismatch``,
and nothing new is stored."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.api.conftest import Api
from tests.recordings import simulate_recording


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("recorded")
    simulate_recording(out, seed=5)
    return out


def _device(api: Api) -> int:
    r = api.post("/api/v1/devices", "physicist", json={"name": "ir-1", "kind": "ir"})
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def _upload(api: Api, dev: int, d: Path, key: str | None, frames: bytes | None = None, **fields):  # type: ignore[no-untyped-def]
    files = {
        "poses": ("poses.csv", (d / "poses.csv").read_bytes(), "text/csv"),
        "frames": ("frames.csv", frames or (d / "frames.csv").read_bytes(), "text/csv"),
    }
    headers = {"Idempotency-Key": key} if key else {}
    return api.post(
        f"/api/v1/devices/{dev}/imports", "operator", files=files, data=fields, headers=headers
    )


def _total(api: Api, dev: int) -> int:
    return int(api.get(f"/api/v1/sessions?device_id={dev}").json()["total"])


def test_identical_retry_answers_the_first_session(api: Api, recorded: Path) -> None:
    dev = _device(api)
    opts = {"profile": "srs", "method": "joint", "conditions": '{"room_lights": "on"}'}
    first = _upload(api, dev, recorded, "k-1", **opts)
    assert first.status_code == 201, first.text
    retry = _upload(api, dev, recorded, "k-1", **opts)
    assert retry.status_code == 200 and retry.headers["Idempotent-Replay"] == "true"
    assert retry.json()["id"] == first.json()["id"]
    assert len(first.json()["analysis_options"]["request_sha256"]) == 64
    assert _total(api, dev) == 1


@pytest.mark.parametrize(
    "change",
    [
        {"profile": "conventional"},
        {"method": "sequential"},
        {"conditions": '{"room_lights": "off"}'},
        {"time_offset_s": "0.5"},
        {"frames": "changed"},
    ],
    ids=lambda c: next(iter(c)),
)
def test_the_same_key_with_another_option_is_a_409(
    api: Api, recorded: Path, change: dict[str, str]
) -> None:
    dev = _device(api)
    opts = {"profile": "srs", "method": "joint", "conditions": '{"room_lights": "on"}'}
    first = _upload(api, dev, recorded, "k-2", **opts)
    assert first.status_code == 201, first.text
    frames = None
    if change.get("frames"):
        text = (recorded / "frames.csv").read_text().splitlines()
        frames = ("\n".join(text[:-1]) + "\n").encode()  # one frame fewer
    else:
        opts |= change
    r = _upload(api, dev, recorded, "k-2", frames=frames, **opts)
    assert r.status_code == 409, r.text
    assert r.json()["code"] == "idempotency_mismatch"
    assert f"session {first.json()['id']}" in r.json()["detail"]
    assert _total(api, dev) == 1
    # A new key (as the import page makes from the changed options) is a new session.
    r = _upload(api, dev, recorded, "k-3", frames=frames, **opts)
    assert r.status_code == 201 and r.json()["id"] != first.json()["id"]


def test_a_failed_analysis_names_its_session_and_the_time_offset_field(
    api: Api, recorded: Path
) -> None:
    dev = _device(api)
    lines = (recorded / "frames.csv").read_text().splitlines()
    header, rows = lines[0], [r.split(",") for r in lines[1:]]
    shifted = [header] + [",".join([repr(float(r[0]) + 50_000.0), *r[1:]]) for r in rows]
    frames = ("\n".join(shifted) + "\n").encode()
    r = _upload(api, dev, recorded, None, frames=frames)
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["code"] == "analysis_failed" and "time_offset_s" in body["detail"]
    failed = api.get(f"/api/v1/sessions/{body['session_id']}").json()
    assert failed["status"] == "failed" and failed["device_id"] == dev
    # The field the message names exists and repairs the import: the offset is added to
    # the frames' times (app.core.timing), so frames 50 000 s late need -50 000 s.
    r = _upload(api, dev, recorded, None, frames=frames, time_offset_s="-50000")
    assert r.status_code == 201, r.text
    assert r.json()["status"] == "completed"
    assert r.json()["analysis_options"]["time_offset_s"] == -50000.0
    doc = api.get(f"/api/v1/sessions/{r.json()['id']}/result").json()
    assert doc["timing"]["source"] == "given"


@pytest.mark.parametrize("bad", ["nan", "inf", "1e9", "abc"])
def test_a_hostile_time_offset_is_refused(api: Api, recorded: Path, bad: str) -> None:
    dev = _device(api)
    r = _upload(api, dev, recorded, None, time_offset_s=bad)
    assert r.status_code == 422 and set(r.json()) >= {"detail", "code"}, r.text
    assert _total(api, dev) == 0
