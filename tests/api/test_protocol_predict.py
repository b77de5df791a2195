"""``GET /api/v1/protocols/{name}/predict``: the Cramér–Rao prediction over HTTP."""

from __future__ import annotations

import pytest

from app.core.design import predict_protocol
from app.core.protocols import get_protocol
from tests.api.conftest import Api


def test_predict_a_builtin_and_a_stored_protocol(api: Api) -> None:
    r = api.get("/api/v1/protocols/paper-2016-crb/predict?tracker=hd-surface-like", "viewer")
    assert r.status_code == 200, r.text
    doc = r.json()
    want = predict_protocol(get_protocol("paper-2016-crb"), "hd-surface-like").to_dict()
    assert doc["calibration"]["delta_HN_mm"] == pytest.approx(want["calibration"]["delta_HN_mm"])
    assert len(doc["evaluation"]["poses"]) == 91
    assert doc["time_s"]["total"] == pytest.approx(want["time_s"]["total"])
    # a stored protocol of the physicist's, with adaptive dwell
    mine = get_protocol("daily-quick").to_dict() | {
        "name": "my-daily", "adaptive_dwell": {"max_dwell_s": 10.0}
    }  # fmt: skip
    for k in ("builtin", "version"):
        mine.pop(k)
    assert api.post("/api/v1/protocols", "physicist", json=mine).status_code == 201
    doc = api.get("/api/v1/protocols/my-daily/predict", "viewer").json()
    assert doc["protocol"]["adaptive_dwell"] is True and doc["tracker"]["preset"] == "polaris-like"
    assert len(doc["evaluation"]["poses"]) == 10


def test_predict_refuses_what_it_cannot_answer(api: Api) -> None:
    r = api.get("/api/v1/protocols/paper-2016/predict?tracker=../../etc", "viewer")
    assert r.status_code == 422 and r.json()["code"] == "validation_error"
    assert "unknown tracker preset" in r.json()["detail"]
    r = api.get("/api/v1/protocols/no-such/predict", "viewer")
    assert r.status_code == 404 and set(r.json()) == {"detail", "code"}
    r = api.get("/api/v1/protocols/paper-2016/predict?profile=no-such", "viewer")
    assert r.status_code == 404
    r = api.get("/api/v1/protocols/paper-2016/predict?version=0", "viewer")
    assert r.status_code == 422 and {"detail", "code"} <= set(r.json())
    r = api.get("/api/v1/protocols/paper-2016/predict?tracker=" + "x" * 500, "viewer")
    assert r.status_code == 422
    assert api.client.get("/api/v1/protocols/paper-2016/predict").status_code == 401
