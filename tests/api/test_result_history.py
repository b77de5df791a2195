"""A session's result history: who analysed it, when, how, why, and which result is shown."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.api.conftest import Api
from tests.recordings import simulate_recording


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("recorded")
    simulate_recording(out, seed=8)
    return out


def _imported(api: Api, d: Path) -> int:
    dev = api.post("/api/v1/devices", "physicist", json={"name": "ir", "kind": "ir"}).json()["id"]
    files = {
        "poses": ("poses.csv", (d / "poses.csv").read_bytes()),
        "frames": ("frames.csv", (d / "frames.csv").read_bytes()),
    }
    r = api.post(f"/api/v1/devices/{dev}/imports", "operator", files=files)
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


def test_history_lists_each_analysis_with_author_reason_and_the_shown_one(
    api: Api, recorded: Path
) -> None:
    sid = _imported(api, recorded)
    body = {
        "method": "sequential", "reference": "achieved", "profile": "conventional",
        "reason": "phantom encoder read-back checked",
    }  # fmt: skip
    r = api.post(f"/api/v1/sessions/{sid}/reanalyze", "physicist", json=body)
    assert r.status_code == 201, r.text
    new_id = r.json()["id"]
    hist = api.get(f"/api/v1/sessions/{sid}/history", "viewer").json()
    assert len(hist) == 2
    first, second = hist
    assert [h["is_current"] for h in hist] == [False, True] and second["id"] == new_id
    assert first["method"] == "joint" and first["reference"] == "intended"
    assert first["profile_name"] == "srs" and first["reason"] is None
    assert second["method"] == "sequential" and second["reference"] == "achieved"
    assert second["profile_name"] == "conventional"
    assert second["reason"] == "phantom encoder read-back checked"
    assert second["created_by_id"] == api.users["physicist"]
    assert second["created_by_name"]
    shown = api.get(f"/api/v1/sessions/{sid}/result").json()
    assert shown["content_sha256"] == second["content_sha256"]


@pytest.mark.parametrize("reason", ["x" * 501, "bad\x00reason", 5])
def test_a_hostile_reason_is_refused(api: Api, recorded: Path, reason: object) -> None:
    sid = _imported(api, recorded)
    r = api.post(f"/api/v1/sessions/{sid}/reanalyze", "physicist", json={"reason": reason})
    assert r.status_code == 422 and set(r.json()) >= {"detail", "code"}, r.text
    assert len(api.get(f"/api/v1/sessions/{sid}/history").json()) == 1
    assert api.get("/api/v1/sessions/999/history").status_code == 404
