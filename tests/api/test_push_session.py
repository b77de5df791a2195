"""A ``push:`` device records, into a real session, the frames a program posts over HTTP.

A live server runs a short protocol on the simulated phantom (real time: a pushing tracker
is real hardware to the service) while a thread plays the tracker-side program: it watches
the phantom's true motion through a simulated tracker with known extrinsics, stamps the
frames on its own clock and posts them in batches. Every pushed frame must be accounted
for, bit-exact: set aside (pushed before the session), recorded, or still queued.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from scipy.spatial.transform import Rotation
from sqlalchemy import select

from app.api import create_app
from app.core.simulator import TrackerSimulator
from app.settings import Settings
from app.storage import repository as repo
from app.storage.models import AuditEvent
from tests.api.conftest import Api, live_api_for

#: The tracker's own clock starts far from the server's clocks.
DEVICE_T0_S = 1000.0
PERIOD_S = 0.02

POSES: list[dict[str, Any]] = [
    {"pose_id": "T0", "phase": "calibration-translation"},
    {"pose_id": "T1", "phase": "calibration-translation", "lr_mm": 3.0},
    {"pose_id": "T2", "phase": "calibration-translation", "si_mm": 3.0},
    {"pose_id": "T3", "phase": "calibration-translation", "ap_mm": 3.0},
    {"pose_id": "R1", "phase": "calibration-rotation", "pitch_deg": 2.0},
    {"pose_id": "R2", "phase": "calibration-rotation", "roll_deg": 2.0},
    {"pose_id": "R3", "phase": "calibration-rotation", "yaw_deg": 2.0},
    {"pose_id": "E0", "phase": "evaluation"},
    {"pose_id": "E1", "phase": "evaluation", "lr_mm": 2.0},
]


@pytest.fixture
def live(db_url: str) -> Iterator[tuple[Api, FastAPI]]:
    """The app with its worker behind uvicorn, and the app (to watch the worker's phantom)."""
    app = create_app(Settings(database_url=db_url))
    for api in live_api_for(app):
        yield api, app


def _null(v: float) -> float | None:
    return None if math.isnan(v) else float(v)


def _batch(t_dev: np.ndarray, frames: Any) -> dict[str, Any]:
    rows = []
    for i, t in enumerate(t_dev):
        p, q = frames.position_mm[i], frames.quat_wxyz[i]
        rows.append(
            {"t_s": float(t), "valid": int(frames.valid[i]),
             "x_mm": _null(p[0]), "y_mm": _null(p[1]), "z_mm": _null(p[2]),
             "qw": _null(q[0]), "qx": _null(q[1]), "qy": _null(q[2]), "qz": _null(q[3])}
        )  # fmt: skip
    return {"schema": "trackqa.push/1", "device": "test-tracker", "frames": rows}


class Pusher(threading.Thread):
    """The tracker-side program: observes the phantom's real motion, posts every 20 ms."""

    def __init__(self, api: Api, app: FastAPI, device_id: int, session_id: int) -> None:
        super().__init__(daemon=True)
        self.api, self.app, self.device_id, self.session_id = api, app, device_id, session_id
        self.tracker = TrackerSimulator("polaris-like", seed=11)
        self.stop = threading.Event()
        self.sent_t: list[np.ndarray] = []
        self.sent_xyz: list[np.ndarray] = []
        self.sent_valid: list[np.ndarray] = []
        self.true_t: list[np.ndarray] = []  # the server clock time each frame was taken
        self.error: BaseException | None = None

    def post(self, t_dev: np.ndarray, frames: Any, client: httpx.Client | None = None) -> None:
        r = (client or self.api.client).post(
            f"/api/v1/devices/{self.device_id}/frames",
            headers=self.api.h("operator"),
            json=_batch(t_dev, frames),
        )
        assert r.status_code == 202, r.text
        self.sent_t.append(t_dev)
        self.sent_xyz.append(frames.position_mm)
        self.sent_valid.append(frames.valid)

    def run(self) -> None:
        with httpx.Client(base_url=self.api.client.base_url, timeout=60.0) as client:
            self._run(client)

    def _run(self, client: httpx.Client) -> None:
        try:
            sim = None
            while sim is None and not self.stop.is_set():
                job = self.app.state.worker._jobs.get(self.session_id)
                runner = getattr(job, "runner", None)
                sim = getattr(getattr(runner, "phantom", None), "simulator", None)
                time.sleep(0.005)
            t0, k = time.monotonic(), 0  # the worker runs a push: session on RealClock
            while not self.stop.wait(PERIOD_S):
                k_last = math.floor((time.monotonic() - t0) / PERIOD_S)
                if k_last < k:
                    continue
                t_run = t0 + np.arange(k, k_last + 1) * PERIOD_S
                frames = self.tracker.observe(t_run, sim.true_pose_at(t_run))  # type: ignore[union-attr]
                self.post(DEVICE_T0_S + np.arange(k, k_last + 1) * PERIOD_S, frames, client)
                self.true_t.append(t_run)
                k = k_last + 1
        except BaseException as exc:  # reported by the test
            self.error = exc


def test_pushed_frames_are_recorded_into_a_session_and_analysed(
    live: tuple[Api, FastAPI],
) -> None:
    api, app = live
    assert app.state.push_hub is app.state.worker.push_hub
    device = {"name": "pushed", "kind": "ir", "tracker_source": "push:"}
    dev = api.post("/api/v1/devices", "physicist", json=device).json()["id"]
    ph = api.post("/api/v1/phantoms", "physicist", json={"name": "hexa", "port_url": "sim://"})
    body = {"name": "push-check", "dwell_s": 0.4, "settle_margin_s": 0.2, "poses": POSES}
    assert api.post("/api/v1/protocols", "physicist", json=body).status_code == 201

    # Frames pushed before the session: never part of it, but counted.
    pusher = Pusher(api, app, dev, session_id=-1)
    early_t = 900.0 + np.arange(6) * PERIOD_S
    early = pusher.tracker.observe(np.zeros(6), np.zeros((6, 6)))
    pusher.post(early_t, early)

    start = {"device_id": dev, "phantom_id": ph.json()["id"], "protocol": "push-check"}
    r = api.post("/api/v1/sessions", "operator", json=start)
    assert r.status_code == 202, r.text
    sid = r.json()["id"]
    pusher.session_id = sid
    pusher.start()
    try:
        with api.client.stream("GET", f"/api/v1/sessions/{sid}/events", headers=api.h()) as s:
            for line in s.iter_lines():
                if line.startswith("data: ") and '"analyzing"' in line:
                    break
                if line.startswith("data: ") and any(
                    f'"{x}"' in line for x in ("failed", "aborted", "completed")
                ):
                    break
    finally:
        pusher.stop.set()
        pusher.join(30)
    assert pusher.error is None, repr(pusher.error)
    assert app.state.worker.wait(sid, 60)
    sess = api.get(f"/api/v1/sessions/{sid}").json()
    assert sess["status"] == "completed", sess

    with api.db.session() as s:
        poses, frames = repo.load_raw(s, sid)
        detail = s.scalars(
            select(AuditEvent.detail).where(
                AuditEvent.action == "session.push", AuditEvent.entity_id == str(sid)
            )
        ).one()
    assert poses.pose_id == tuple(p["pose_id"] for p in POSES)
    left = app.state.push_hub.read(dev)  # pushed after the session's last read
    sent_t = np.concatenate(pusher.sent_t)
    n_aside = detail["n_set_aside"]
    assert n_aside >= len(early_t) and detail["set_aside_t_s"][0] == early_t[0]
    # every frame pushed is accounted for, in order, bit-exact: aside + recorded + queued
    assert n_aside + len(frames) + len(left) == len(sent_t)
    assert detail["n_frames_read"] == len(frames) > len(POSES) * 0.4 / PERIOD_S
    np.testing.assert_array_equal(frames.device_frame, sent_t[n_aside : n_aside + len(frames)])
    np.testing.assert_array_equal(left.t_s, sent_t[n_aside + len(frames) :])
    sent_xyz = np.concatenate(pusher.sent_xyz)[n_aside : n_aside + len(frames)]
    np.testing.assert_array_equal(frames.position_mm, sent_xyz)
    np.testing.assert_array_equal(
        frames.valid, np.concatenate(pusher.sent_valid)[n_aside : n_aside + len(frames)]
    )
    # one offset onto the server clock: spacing kept, strictly increasing, causal
    assert np.all(np.diff(frames.t_s) > 0)
    np.testing.assert_allclose(frames.t_s - frames.device_frame, detail["offset_s"], atol=1e-9)
    true_t = np.concatenate(pusher.true_t)[n_aside - len(early_t) :][: len(frames)]
    lag_s = frames.t_s - true_t
    assert np.all(lag_s > -1e-3)  # no frame is placed before it was taken
    assert frames.host_time_s is not None and np.all(np.diff(frames.host_time_s) >= 0)

    # the analysis ran on them and found the pushing tracker's hidden extrinsics
    doc = api.get(f"/api/v1/sessions/{sid}/result", "viewer").json()
    truth = pusher.tracker.extrinsics.to_dict()
    cal = doc["calibration"]
    np.testing.assert_allclose(cal["delta_AM_mm"], truth["delta_AM_mm"], atol=0.2)
    dR = Rotation.from_matrix(cal["R_HA"]) * Rotation.from_matrix(truth["R_HA"]).inv()
    assert np.degrees(dR.magnitude()) < 1.5
