"""Concurrency benchmark: ``trackqa serve`` with 1 and 4 workers, SQLite and PostgreSQL.

For each engine and worker count, a real ``trackqa serve`` process (its own socket, real
HTTP) is loaded by 1, 10 and 50 concurrent keep-alive clients on three reads: the device
list, one session's result document and a year-long trend. Meanwhile one simulated
session records; at the end its frames are checked for gaps (``device_frame`` must count
up without a hole). Printed per cell: req/s, p50/p95/p99 and errors, and the p50 as a
ratio to the same read with one client on one worker (the baseline of the same run).

The load comes from one asyncio process on the same machine, so on a small machine the
client competes with the server for the cores: read the figures as a lower bound.

``TRACKQA_BENCH_S`` (default 3) sets the seconds per cell; ``TRACKQA_BENCH_ENGINES``
(default ``sqlite,postgresql``) and ``TRACKQA_BENCH_WORKERS`` (default ``1,4``) narrow it.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

DURATION_S = float(os.environ.get("TRACKQA_BENCH_S", "3"))
ENGINES = os.environ.get("TRACKQA_BENCH_ENGINES", "sqlite,postgresql").split(",")
WORKERS = [int(w) for w in os.environ.get("TRACKQA_BENCH_WORKERS", "1,4").split(",")]
CLIENTS = (1, 10, 50)


def _seed(url: str) -> dict[str, Any]:
    """10 devices; one with a year of daily results; one real analysed session."""
    from sqlalchemy import insert

    from app.core.analysis import TrackingQA
    from app.core.protocols import get_protocol
    from app.core.simulator import simulate_session
    from app.jobs.worker import import_session
    from app.storage.db import Database, init_db
    from app.storage.models import AnalysisResult, Device, Phantom, QASession
    from app.storage.repository import summarize
    from tests.api.conftest import make_tokens

    init_db(url)
    db = Database(url)
    try:
        tokens, _ = make_tokens(db)
        with db.transaction() as s:
            devices = [
                Device(name=f"bench {i}", kind="ir", tracker_source="sim:polaris-like")
                for i in range(10)
            ]
            s.add_all(devices)
            s.add(Phantom(name="bench hexapod", port_url="sim://"))
            s.flush()
            device_ids = [d.id for d in devices]
            phantom_id = s.query(Phantom.id).scalar()
        sim = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=1)
        out = import_session(db, device_id=device_ids[0], poses=sim.poses, frames=sim.frames)
        doc = TrackingQA(sim.poses, sim.frames).results().to_dict()
        summary = summarize(doc)
        keys = list(summary)
        base = np.array([summary[k] for k in keys])
        rng = np.random.default_rng(7)
        today = dt.datetime.now(dt.UTC).date()
        with db.transaction() as s:
            for d in range(365):
                at = dt.datetime.combine(today - dt.timedelta(days=365 - d), dt.time(7, 30),
                                         tzinfo=dt.UTC)  # fmt: skip
                sess = s.execute(
                    insert(QASession).returning(QASession.id),
                    [{"device_id": device_ids[1], "protocol_name": "daily-quick",
                      "protocol_version": 1, "profile_name": "srs", "profile_version": 1,
                      "created_at": at, "started_at": at, "finished_at": at,
                      "conditions": {}, "analysis_options": {}, "status": "completed",
                      "source": "import"}],
                ).scalar_one()  # fmt: skip
                values = dict(zip(keys, (base * rng.lognormal(0, 0.15, len(keys))).tolist(),
                                  strict=True))  # fmt: skip
                s.add(
                    AnalysisResult(
                        session_id=sess, created_at=at, software_version="0.1.0",
                        method="joint", reference="intended",
                        document={"schema": doc["schema"], "verdict": {"status": "ok"}},
                        summary=values, verdict_status="ok", profile_name="srs",
                        profile_version=1, profile_snapshot=doc["profile"], is_current=True,
                    )
                )  # fmt: skip
        return {
            "tokens": tokens,
            "device_ids": device_ids,
            "phantom_id": phantom_id,
            "result_session": out.session_id,
        }
    finally:
        db.dispose()


async def _load(base: str, path: str, headers: dict[str, str], clients: int) -> dict[str, Any]:
    import httpx

    lat: list[float] = []
    errors = 0
    stop_at = time.perf_counter() + DURATION_S

    async def client() -> None:
        nonlocal errors
        async with httpx.AsyncClient(base_url=base, timeout=30, headers=headers) as c:
            while time.perf_counter() < stop_at:
                t0 = time.perf_counter()
                try:
                    r = await c.get(path)
                    ok = r.status_code == 200
                except httpx.HTTPError:
                    ok = False
                lat.append(time.perf_counter() - t0)
                errors += 0 if ok else 1

    t0 = time.perf_counter()
    await asyncio.gather(*(client() for _ in range(clients)))
    elapsed = time.perf_counter() - t0
    ms = np.array(lat) * 1e3
    return {
        "rps": len(lat) / elapsed,
        "p50": float(np.percentile(ms, 50)),
        "p95": float(np.percentile(ms, 95)),
        "p99": float(np.percentile(ms, 99)),
        "errors": errors,
    }


def _frames_complete(url: str, session_id: int) -> tuple[int, bool]:
    from app.storage import repository as repo
    from app.storage.db import Database

    db = Database(url)
    try:
        with db.session() as s:
            _, frames = repo.load_raw(s, session_id)
    finally:
        db.dispose()
    n = len(frames)
    ok = frames.device_frame is not None and bool(np.array_equal(frames.device_frame, np.arange(n)))
    return n, ok


def _engine_url(engine: str, tmp: Path) -> tuple[str, Any]:
    if engine == "sqlite":
        return f"sqlite:///{tmp / 'bench.db'}", None
    from tests.pgserver import start_postgres

    server = start_postgres()
    server.admin_execute("CREATE DATABASE trackqa_bench")
    return server.url("trackqa_bench"), server


def _measure(
    engine: str, workers: int, url: str, seeded: dict[str, Any], baseline: dict[str, float]
) -> list[dict[str, Any]]:
    import httpx

    from tests.live_servers import ServerProcess

    h = {"Authorization": f"Bearer {seeded['tokens']['admin']}"}
    paths = {
        "device list": "/api/v1/devices",
        "session result": f"/api/v1/sessions/{seeded['result_session']}/result",
        "year trend": f"/api/v1/devices/{seeded['device_ids'][1]}/trends?metric=max_rmse.si_mm",
    }
    rows = []
    with (
        ServerProcess(url, sim_speed=4.0, workers=workers) as srv,
        httpx.Client(base_url=srv.base_url, headers=h, timeout=60) as c,
    ):
        live = c.post("/api/v1/sessions", json={
            "device_id": seeded["device_ids"][2], "phantom_id": seeded["phantom_id"],
            "protocol": "daily-quick",
        })  # fmt: skip
        live.raise_for_status()
        live_id = live.json()["id"]
        for name, path in paths.items():
            for clients in CLIENTS:
                cell = asyncio.run(_load(srv.base_url, path, h, clients))
                key = f"{engine}:{name}"
                if clients == 1:
                    baseline.setdefault(key, cell["p50"])
                ratio = cell["p50"] / baseline[key]
                rows.append({"engine": engine, "workers": workers, "read": name,
                             "clients": clients, **cell, "p50_ratio": ratio})  # fmt: skip
                print(
                    f"  {engine:<10} w={workers} {name:<15} c={clients:<3}"
                    f" {cell['rps']:7.1f} req/s  p50 {cell['p50']:6.1f}"
                    f"  p95 {cell['p95']:6.1f}  p99 {cell['p99']:6.1f} ms"
                    f"  errors {cell['errors']}  (p50 x{ratio:.1f} of 1 client, 1st config)",
                    flush=True,
                )
        c.post(f"/api/v1/sessions/{live_id}/abort")
    n, ok = _frames_complete(url, live_id)
    print(f"  {engine} w={workers}: the live session kept {n} frames, "
          f"{'without a gap' if ok else 'WITH GAPS'}", flush=True)  # fmt: skip
    return rows


def run() -> dict[str, Any]:
    table: list[dict[str, Any]] = []
    baseline: dict[str, float] = {}
    for engine in ENGINES:
        with tempfile.TemporaryDirectory() as tmp:
            url, pg = _engine_url(engine, Path(tmp))
            try:
                seeded = _seed(url)
                for workers in WORKERS:
                    table += _measure(engine, workers, url, seeded, baseline)
            finally:
                if pg is not None:
                    from tests.pgserver import stop_postgres

                    stop_postgres(pg)
    return {"cells": table}
