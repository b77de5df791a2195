"""Phantom-side throughput: kinematics, serial round trips, and a whole simulated session.

1. Inverse and forward kinematics over 100,000 poses (poses/s), and the worst IK∘FK error.
2. Driver ↔ simulator round trips over a local ``socket://`` (transactions/s).
3. A full ``paper-2016`` acquisition on virtual time (wall seconds for 112 poses and the
   frames of a 32-minute session), then its analysis.
"""

from __future__ import annotations

import time

import numpy as np

from app.core.clock import SimClock
from app.core.kinematics import PhantomGeometry, forward_kinematics, inverse_kinematics
from app.core.protocols import get_protocol
from app.hardware.phantom import open_phantom
from app.hardware.runner import TrajectoryRunner
from app.hardware.trackers import open_tracker
from app.qa import TrackingQA


def _kinematics() -> None:
    g = PhantomGeometry()
    rng = np.random.default_rng(0)
    n = 100_000
    poses = np.column_stack([rng.uniform(-20, 20, (n, 3)), rng.uniform(-8, 8, (n, 3))])
    t0 = time.perf_counter()
    L = inverse_kinematics(g, poses)
    t1 = time.perf_counter()
    back = forward_kinematics(g, L)
    t2 = time.perf_counter()
    err = np.abs(back - poses).max()
    print(f"   IK {n / (t1 - t0):,.0f} poses/s; FK {n / (t2 - t1):,.0f} poses/s; "
          f"worst round-trip error {err:.2e} (mm or deg)")  # fmt: skip


def _round_trips() -> None:
    ph = open_phantom("sim://", clock=SimClock())
    try:
        n = 2000
        t0 = time.perf_counter()
        for _ in range(n):
            ph.status()
        dt = time.perf_counter() - t0
    finally:
        ph.close()
    print(f"   STATUS round trips over socket://: {n / dt:,.0f}/s ({dt / n * 1e3:.3f} ms each)")


def _session() -> None:
    clock = SimClock()
    ph = open_phantom("sim://?seed=1", clock=clock)
    try:
        tracker = open_tracker("sim:polaris-like", phantom=ph, clock=clock, seed=1)
        t0 = time.perf_counter()
        res = TrajectoryRunner(ph, tracker, get_protocol("paper-2016"), clock=clock).run()
        t1 = time.perf_counter()
    finally:
        ph.close()
    doc = TrackingQA(res.poses, res.frames).analyze(profile="srs").to_dict()
    t2 = time.perf_counter()
    print(f"   paper-2016 acquisition: {res.status}, {len(res.poses)} poses, "
          f"{len(res.frames)} frames, {res.ended_s - res.started_s:.0f} s of session "
          f"in {t1 - t0:.2f} s wall; analysis {t2 - t1:.2f} s, verdict "
          f"{doc['verdict']['status']}")  # fmt: skip


def run() -> None:
    _kinematics()
    _round_trips()
    _session()
