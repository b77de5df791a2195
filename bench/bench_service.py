"""Service benchmark: API latency on a large database, and import throughput.

* Latency, p50 and p95, and CPU time per request, through the real app (``create_app``)
  and an HTTP test client, of the device list, one session's result document (a full
  ``paper-2016`` analysis), a year-long and the ten-year trend and the overview, with
  20 devices × 10 years of daily sessions and results in the database (inserted in bulk,
  with their ``result_metrics`` rows; the historical result documents are trimmed to
  their verdict, while their summaries, which the trends read, are complete).
* Import throughput in frames/s: a ``paper-2016`` recording through
  ``POST /devices/{id}/imports`` (CSV parse, storage, analysis), and through
  ``import_session`` directly.
* The drift charts of a year-long and of the ten-year trend (``repo.drift_trend``)
  against the plain year-long trend (``repository.trends``) on the same history, as
  ratios; the ten-year trend's HTTP latency beside the year-long one's.
* The demo backfill of ``trackqa serve --demo`` (3 devices × about 60 days), on SQLite.

``TRACKQA_BENCH_DATABASE_URL`` points it at another (empty) database, e.g. PostgreSQL;
the default is a temporary SQLite file.
"""

from __future__ import annotations

import copy
import datetime as dt
import gc
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

N_DEVICES = 20
N_YEARS = 10
N_REQUESTS = 200
BATCH = 5000


def _percentiles(samples_s: list[float]) -> dict[str, float]:
    ms = np.array(samples_s) * 1000.0
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p95_ms": float(np.percentile(ms, 95)),
        "n": len(ms),
    }


def _daily_summary_template() -> tuple[dict[str, Any], dict[str, Any]]:
    """A real daily-quick result document and its summary, to vary per day."""
    from app.core.protocols import get_protocol
    from app.core.simulator import simulate_session
    from app.qa import TrackingQA
    from app.storage.repository import summarize

    sim = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=1)
    doc = TrackingQA(sim.poses, sim.frames).analyze().to_dict()
    return doc, summarize(doc)


def _bulk_history(
    db: Any,
    today: dt.date,
    *,
    n_devices: int = N_DEVICES,
    n_years: int = N_YEARS,
    full_documents: bool = False,
    copies: bool = False,
) -> tuple[list[int], int]:
    """20 devices × 10 years of daily completed sessions with results, inserted in bulk.

    With ``full_documents`` every result keeps the whole daily-quick document (about 22 kB,
    as a real history has), else only its verdict. Results reference the stored protocol
    and profile versions, as the service stores them; ``copies`` repeats both in every
    row instead, as results did before migration 0009.
    """
    from sqlalchemy import insert, select

    from app.core.protocols import get_protocol
    from app.storage.models import (
        AnalysisResult,
        Device,
        ProfileVersion,
        ProtocolVersion,
        QASession,
    )
    from app.storage.repository import save_result_metrics

    doc, summary = _daily_summary_template()
    profile = doc["profile"]
    protocol_snapshot = get_protocol("daily-quick").to_dict()
    with db.session() as s:
        protocol_ref = s.scalar(
            select(ProtocolVersion.id).where(
                ProtocolVersion.name == "daily-quick", ProtocolVersion.version == 1
            )
        )
        profile_ref = s.scalar(
            select(ProfileVersion.id).where(
                ProfileVersion.name == profile["name"],
                ProfileVersion.version == profile["version"],
            )
        )
    refs = (
        {"protocol_snapshot": protocol_snapshot, "profile_snapshot": profile}
        if copies or protocol_ref is None or profile_ref is None
        else {"protocol_snapshot": None, "profile_snapshot": None,
              "protocol_version_id": protocol_ref, "profile_version_id": profile_ref}
    )  # fmt: skip
    days = n_years * 365
    rng = np.random.default_rng(7)
    keys = list(summary)
    base = np.array([summary[k] for k in keys])
    with db.transaction() as s:
        s.execute(
            insert(Device),
            [
                {"id": i + 1, "name": f"bench device {i + 1:02d}", "kind": "ir",
                 "vendor": "", "model": "", "serial": "", "room": "", "active": True,
                 "tracker_source": "sim:polaris-like", "created_at": dt.datetime.now(dt.UTC)}
                for i in range(n_devices)
            ],
        )  # fmt: skip
    sid = 0
    sessions: list[dict[str, Any]] = []
    results: list[dict[str, Any]] = []

    def flush() -> None:
        with db.transaction() as s:
            s.execute(insert(QASession), sessions)
            s.execute(insert(AnalysisResult), results)
            # What save_result writes beside each result: the rows trends read.
            save_result_metrics(s, {r["id"]: r["summary"] for r in results})
        sessions.clear()
        results.clear()

    for dev in range(1, n_devices + 1):
        factors = rng.lognormal(0.0, 0.15, size=(days, len(keys)))
        for d in range(days):
            sid += 1
            at = dt.datetime.combine(
                today - dt.timedelta(days=days - d), dt.time(7, 30), tzinfo=dt.UTC
            )
            values = dict(zip(keys, (base * factors[d]).tolist(), strict=True))
            status = "ok" if values.get("max_rmse.si_mm", 0) < 0.5 else "tolerance"
            sessions.append(
                {"id": sid, "device_id": dev, "phantom_id": None,
                 "protocol_name": "daily-quick", "protocol_version": 1,
                 "profile_name": "srs", "profile_version": 1, "created_at": at,
                 "started_at": at, "finished_at": at + dt.timedelta(minutes=4),
                 "conditions": {"room_lights": "on"}, "analysis_options": {},
                 "status": "completed", "source": "import",
                 "idempotency_key": f"bench-{d}"}
            )  # fmt: skip
            results.append(
                {"id": sid, "session_id": sid, "created_at": at + dt.timedelta(minutes=4),
                 "software_version": "0.1.0", "method": "joint", "reference": "intended",
                 "document": (
                     {**doc, "verdict": {**doc["verdict"], "status": status}}
                     if full_documents
                     else {"schema": doc["schema"], "verdict": {"status": status}}
                 ),
                 "summary": values, "verdict_status": status, "profile_name": "srs",
                 "profile_version": 1, **refs, "is_current": True}
            )  # fmt: skip
            if len(sessions) >= BATCH:
                flush()
    if sessions:
        flush()
    return list(range(1, n_devices + 1)), sid


def _db_sizes(db: Any, tmp: Path) -> dict[str, float]:
    """The vacuumed SQLite file per result, and the same for one year of the old layout
    (snapshots copied into every result), measured in the same run as the baseline."""
    import sqlite3

    from sqlalchemy.engine import make_url

    from app.storage.engine import Database
    from app.storage.migrations import init_db

    def vacuumed(url: str) -> int:
        path = str(make_url(url).database)
        with sqlite3.connect(path) as conn:
            conn.execute("VACUUM")
        return os.path.getsize(path)

    with db.session() as s:
        from sqlalchemy import func, select

        from app.storage.models import AnalysisResult

        n = int(s.scalar(select(func.count()).select_from(AnalysisResult)) or 0)
    size = vacuumed(db.url)
    old_url = f"sqlite:///{tmp / 'copies.db'}"
    init_db(old_url)
    old = Database(old_url)
    try:
        _, n_old = _bulk_history(old, dt.datetime.now(dt.UTC).date(), n_years=1, copies=True)
    finally:
        old.dispose()
    per_old = vacuumed(old_url) / n_old
    return {"mb": size / 1e6, "bytes_per_result": size / n,
            "copies_bytes_per_result": per_old, "ratio": (size / n) / per_old}  # fmt: skip


def _fix_sequences(db: Any) -> None:
    """After explicit ids, move PostgreSQL's id sequences past them."""
    if db.dialect != "postgresql":
        return
    from sqlalchemy import text

    with db.transaction() as s:
        for table in ("devices", "qa_sessions", "analysis_results"):
            s.execute(
                text(
                    f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), "
                    f"(SELECT MAX(id) FROM {table}))"
                )
            )


def _time(client: Any, url: str, headers: dict[str, str], n: int) -> tuple[list[float], float]:
    """Wall times of ``n`` requests, and the process's CPU seconds per request (client
    and server share the process; on a loaded machine CPU time is the steadier figure)."""
    out = []
    c0 = time.process_time()
    for _ in range(n):
        t0 = time.perf_counter()
        r = client.get(url, headers=headers)
        out.append(time.perf_counter() - t0)
        if r.status_code != 200:
            raise RuntimeError(f"GET {url}: {r.status_code} {r.text[:200]}")
    return out, (time.process_time() - c0) / n


def run() -> dict[str, Any]:
    from fastapi.testclient import TestClient

    from app.api import create_app
    from app.api.tokens import issue_token
    from app.core.protocols import get_protocol
    from app.core.simulator import simulate_session
    from app.importers.csvfiles import frames_csv_text, poses_csv_text
    from app.jobs.worker import import_session
    from app.settings import Settings
    from app.storage.engine import Database
    from app.storage.migrations import init_db
    from app.storage.models import User

    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="trackqa-bench-") as tmp:
        url = os.environ.get("TRACKQA_BENCH_DATABASE_URL") or f"sqlite:///{Path(tmp) / 'b.db'}"
        init_db(url)
        db = Database(url)
        t0 = time.perf_counter()
        device_ids, n_sessions = _bulk_history(db, dt.datetime.now(dt.UTC).date())
        _fix_sequences(db)
        out["bulk_insert"] = {
            "sessions": n_sessions,
            "s": time.perf_counter() - t0,
        }
        if db.dialect == "sqlite":
            out["db_size"] = _db_sizes(db, Path(tmp))

        # One realistic full-size result, and the import throughput without HTTP.
        sim = simulate_session(get_protocol("paper-2016"), "polaris-like", seed=3)
        t0 = time.perf_counter()
        outcome = import_session(db, device_id=device_ids[0], poses=sim.poses, frames=sim.frames)
        direct_s = time.perf_counter() - t0
        if outcome.status != "completed":
            raise RuntimeError(f"bench import did not complete: {outcome}")
        out["import_direct"] = {
            "frames": len(sim.frames),
            "s": direct_s,
            "frames_per_s": len(sim.frames) / direct_s,
        }
        with db.transaction() as s:
            user = User(name="bench", role="admin", active=True)
            s.add(user)
            s.flush()
            secret, _ = issue_token(s, user)
        # The drift charts against the plain trend, same data, same run: a year shown out
        # of ten years of history (the charts read the earlier nine as ids and values).
        from app.storage import repository as repo
        from app.storage.repository import drift_trend

        # As the server does once started (app.api._freeze_startup_objects): what the
        # set-up made stays out of the collector's passes, so they time the request alone.
        gc.collect()
        gc.freeze()
        since = dt.datetime.now(dt.UTC) - dt.timedelta(days=365)
        dev = device_ids[N_DEVICES // 2]
        timed: dict[str, float] = {}
        with db.session() as s:
            for name, fn in (
                ("plain", lambda: repo.trends(s, dev, "max_rmse.si_mm", since=since).to_dict()),
                ("drift", lambda: drift_trend(s, dev, "max_rmse.si_mm", since=since)),
                # The whole history shown: 3,650 points with their flags.
                ("drift_10y", lambda: drift_trend(s, dev, "max_rmse.si_mm")),
            ):
                fn()
                t0, c0 = time.perf_counter(), time.process_time()
                for _ in range(20):
                    fn()
                timed[name] = (time.perf_counter() - t0) / 20
                timed[f"{name}_cpu"] = (time.process_time() - c0) / 20
        out["drift_trend"] = {
            "plain_ms": 1000 * timed["plain"],
            "drift_ms": 1000 * timed["drift"],
            "ratio": timed["drift"] / timed["plain"],
            "drift_10y_ms": 1000 * timed["drift_10y"],
            "ratio_10y": timed["drift_10y"] / timed["plain"],
            "drift_10y_cpu_ms": 1000 * timed["drift_10y_cpu"],
            "ratio_10y_cpu": timed["drift_10y_cpu"] / timed["plain_cpu"],
        }
        db.dispose()

        settings = Settings(database_url=url, start_worker=False, demo=False)
        headers = {"Authorization": f"Bearer {secret}"}
        today = dt.datetime.now(dt.UTC)
        year_ago = (today - dt.timedelta(days=365)).isoformat()
        with TestClient(create_app(settings)) as client:
            dev = device_ids[N_DEVICES // 2]
            trend_url = (
                f"/api/v1/devices/{dev}/trends?metric=max_rmse.si_mm"
                f"&from={year_ago.replace('+00:00', 'Z')}"
            )
            r = client.get(trend_url, headers=headers)
            n_points = len(r.json()["points"])
            if not 360 <= n_points <= 366:
                raise RuntimeError(f"a year-long trend has {n_points} points")
            n_all = len(client.get(trend_url.split("&from=")[0], headers=headers).json()["points"])
            if n_all != N_YEARS * 365:
                raise RuntimeError(f"a ten-year trend has {n_all} points")
            cases = {
                "device list": "/api/v1/devices",
                "session result (paper-2016)": f"/api/v1/sessions/{outcome.session_id}/result",
                f"year-long trend ({n_points} points)": trend_url,
                f"ten-year trend ({n_all} points)": trend_url.split("&from=")[0],
                # The overview page's one data request: every device's card and sparkline.
                f"overview ({N_DEVICES} devices)": "/api/v1/overview",
            }
            for name, path in cases.items():
                _time(client, path, headers, 5)  # warm-up
                samples, cpu_s = _time(client, path, headers, N_REQUESTS)
                out[name] = {**_percentiles(samples), "cpu_ms": 1000 * cpu_s}

            # Import over HTTP: CSV upload, parse, store, analyse.
            files = {
                "poses": ("poses.csv", poses_csv_text(sim.poses).encode(), "text/csv"),
                "frames": ("frames.csv", frames_csv_text(sim.frames).encode(), "text/csv"),
            }
            samples = []
            for _ in range(3):
                t0 = time.perf_counter()
                r = client.post(
                    f"/api/v1/devices/{device_ids[1]}/imports", files=copy.deepcopy(files),
                    headers=headers,
                )  # fmt: skip
                samples.append(time.perf_counter() - t0)
                if r.status_code not in (200, 201, 202):
                    raise RuntimeError(f"import: {r.status_code} {r.text[:300]}")
            best = min(samples)
            out["import_http"] = {
                "frames": len(sim.frames),
                "s": best,
                "frames_per_s": len(sim.frames) / best,
            }

        # The demo backfill `trackqa serve --demo` runs: 3 devices × ~60 days, on SQLite.
        from app.jobs.demo import seed_demo

        demo_url = f"sqlite:///{Path(tmp) / 'demo.db'}"
        init_db(demo_url)
        demo_db = Database(demo_url)
        t0 = time.perf_counter()
        seeded = seed_demo(demo_db)
        out["demo_backfill"] = {
            "sessions": seeded["sessions_created"],
            "s": time.perf_counter() - t0,
        }
        demo_db.dispose()

    print(f"service: {N_DEVICES} devices × {N_YEARS} years = {n_sessions} sessions "
          f"(bulk insert {out['bulk_insert']['s']:.1f} s), {N_REQUESTS} requests each")  # fmt: skip
    for name, v in out.items():
        if "p50_ms" in v:
            print(f"  GET {name:<36} p50 {v['p50_ms']:7.2f} ms   p95 {v['p95_ms']:7.2f} ms"
                  f"   CPU {v['cpu_ms']:7.2f} ms")  # fmt: skip
    for name in ("import_http", "import_direct"):
        v = out[name]
        print(
            f"  {name.replace('_', ' '):<40} {v['frames_per_s']:9.0f} frames/s "
            f"({v['frames']} frames in {v['s']:.2f} s)"
        )
    v = out["drift_trend"]
    print(f"  year-long trend with drift flags         {v['ratio']:.1f} x the plain trend "
          f"({v['drift_ms']:.1f} ms against {v['plain_ms']:.1f} ms)")  # fmt: skip
    print(f"  ten-year trend with drift flags          {v['ratio_10y']:.1f} x the plain "
          f"year-long trend ({v['drift_10y_ms']:.1f} ms); CPU {v['ratio_10y_cpu']:.1f} x "
          f"({v['drift_10y_cpu_ms']:.1f} ms)")  # fmt: skip
    if "db_size" in out:
        v = out["db_size"]
        print(
            f"  database (SQLite, vacuumed)              {v['mb']:.0f} MB, "
            f"{v['bytes_per_result']:.0f} B per result; with copied snapshots "
            f"{v['copies_bytes_per_result']:.0f} B per result: ratio {v['ratio']:.2f}"
        )
    v = out["demo_backfill"]
    print(f"  demo backfill (serve --demo)             {v['sessions']} sessions in {v['s']:.1f} s")
    return out


if __name__ == "__main__":
    run()
