"""The trends API: typed answer with baseline, control limits and drift flags; CSV export;
metric names; hostile parameters."""

from __future__ import annotations

import csv
import datetime as dt
import io

from app.api.routes.trends import MAX_BATCH_METRICS, TrendBatchOut, TrendMetricsOut, TrendOut
from app.storage import repository as repo
from tests.api.conftest import Api
from tests.db_factories import add_device, fake_document

T0 = dt.datetime(2026, 1, 5, 7, 30, tzinfo=dt.UTC)
# As tests/storage/test_trend_drift.py: the CUSUM first signals at index 26.
SERIES = [0.30, 0.32] * 10 + [0.33] * 12


def _history(api: Api, lights: str = "on") -> tuple[int, list[int]]:
    ids = []
    with api.db.transaction() as s:
        dev = add_device(s).id
        for i, v in enumerate(SERIES):
            sess = repo.create_session(
                s, device_id=dev, profile_name="srs", profile_version=1, source="import",
                status="completed", created_at=T0 + dt.timedelta(days=i),
                conditions={"room_lights": lights},
            )  # fmt: skip
            repo.save_result(s, sess.id, fake_document([0.1, v, 0.1, 0.05, 0.05, 0.05]))
            ids.append(sess.id)
    return dev, ids


def test_trend_answer_is_typed_and_flags_the_drift(api: Api) -> None:
    dev, ids = _history(api)
    r = api.get(f"/api/v1/devices/{dev}/trends?metric=max_rmse.si_mm", "viewer")
    assert r.status_code == 200, r.text
    t = TrendOut.model_validate(r.json())
    assert t.baseline.session_ids == ids[:20] and t.control_limits is not None
    assert [p.drift for p in t.points].index(True) == 26
    assert t.first_drift_session_id == ids[26]
    chosen = "&".join(f"baseline_sessions={i}" for i in ids[:4])
    r = api.get(f"/api/v1/devices/{dev}/trends?metric=max_rmse.si_mm&{chosen}")
    assert r.json()["baseline"]["session_ids"] == ids[:4]
    schema = api.get("/api/v1/openapi.json").json()
    assert "TrendOut" in schema["components"]["schemas"]


def test_trend_parameters_are_checked(api: Api) -> None:
    dev, ids = _history(api)
    base = f"/api/v1/devices/{dev}/trends?metric=max_rmse.si_mm"
    for q in ("&baseline_n=1", "&baseline_n=abc", "&baseline_n=100000", "&baseline_sessions=0"):
        r = api.get(base + q)
        assert r.status_code == 422, (q, r.text)
        assert set(r.json()) >= {"detail", "code"}
    r = api.get(base + f"&baseline_n=5&baseline_sessions={ids[0]}")
    assert r.status_code == 422 and "not both" in r.json()["detail"]
    r = api.get(base + "&baseline_sessions=99999")
    assert r.status_code == 422 and "99999" in r.json()["detail"]
    assert api.get("/api/v1/devices/999/trends.csv").status_code == 404
    assert api.get("/api/v1/devices/999/trend-metrics").status_code == 404


def test_csv_export_streams_the_same_flags_and_neutralises_formulas(api: Api) -> None:
    dev, ids = _history(api, lights='=HYPERLINK("http://x")')
    r = api.get(f"/api/v1/devices/{dev}/trends.csv?metric=max_rmse.si_mm", "viewer")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert "attachment" in r.headers["content-disposition"]
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert [int(x["session_id"]) for x in rows] == ids
    assert [x["drift"] for x in rows].index("true") == 26
    assert float(rows[0]["value_mm"]) == 0.30
    assert all(x["room_lights"].startswith("'=") for x in rows)


def test_metric_names(api: Api) -> None:
    dev, _ = _history(api)
    m = TrendMetricsOut.model_validate(api.get(f"/api/v1/devices/{dev}/trend-metrics").json())
    assert "max_rmse.si_mm" in m.metrics and "E-iso-none" in m.pose_ids


def test_a_batch_answers_each_metric_as_the_single_route_does(api: Api) -> None:
    dev, ids = _history(api)
    metrics = ["max_rmse.si_mm", "max_rmse.lr_mm", "max_rmse.si_mm"]
    q = "&".join(f"metric={m}" for m in metrics) + "&baseline_n=20&from=2026-01-01T00:00:00Z"
    r = api.get(f"/api/v1/devices/{dev}/trends/batch?{q}", "viewer")
    assert r.status_code == 200, r.text
    batch = TrendBatchOut.model_validate(r.json())
    assert batch.device_id == dev and [t.metric for t in batch.trends] == metrics
    for m, got in zip(metrics, r.json()["trends"], strict=True):
        one = api.get(f"/api/v1/devices/{dev}/trends?metric={m}&baseline_n=20"
                      "&from=2026-01-01T00:00:00Z")  # fmt: skip
        assert got == one.json()
    si = batch.trends[0]
    assert [p.session_id for p in si.points] == ids
    assert [p.drift for p in si.points].index(True) == 26 and si.first_drift_session_id == ids[26]
    assert [p.value for p in batch.trends[1].points] == [0.1] * len(SERIES)
    assert "TrendBatchOut" in api.get("/api/v1/openapi.json").json()["components"]["schemas"]


def test_a_batch_refuses_what_the_single_route_refuses_and_too_many_metrics(api: Api) -> None:
    dev, ids = _history(api)
    base = f"/api/v1/devices/{dev}/trends/batch"
    too_many = "&".join(["metric=max_rmse.si_mm"] * (MAX_BATCH_METRICS + 1))
    for q in (
        "",
        "?metric=",
        f"?{too_many}",
        "?metric=" + "x" * 201,
        "?metric=max_rmse.si_mm&baseline_n=1",
        "?metric=max_rmse.si_mm&metric=a%00b",
    ):
        r = api.get(base + q)
        assert r.status_code == 422, (q[:80], r.text[:200])
        assert set(r.json()) >= {"detail", "code"}
    # One metric the device lacks refuses the whole batch, with the single route's answer.
    bad = "max_rmse.nope_mm"
    one = api.get(f"/api/v1/devices/{dev}/trends?metric={bad}")
    r = api.get(f"{base}?metric=max_rmse.si_mm&metric={bad}")
    assert one.status_code >= 400 and (r.status_code, r.json()) == (one.status_code, one.json())
    r = api.get(f"{base}?metric=max_rmse.si_mm&baseline_sessions=99999")
    assert r.status_code == 422 and "99999" in r.json()["detail"]
    r = api.get("/api/v1/devices/999/trends/batch?metric=max_rmse.si_mm")
    assert r.status_code == 404 and r.json()["code"]
    assert ids
