"""Demo data: a simulated phantom, three simulated trackers and two months of daily QA.

``seed_demo(db)`` is what ``trackqa serve --demo`` runs in a background thread once the
server answers. It is idempotent and resumable: the catalogue rows are found by name, and
each backfilled day carries the idempotency key ``demo-YYYY-MM-DD`` of its device, so a
second run (or a run after an interrupted one) adds only what is missing.

The history is simulated with the core's tracker simulator and analysed with
``TrackingQA`` exactly like an import, so every trend point has raw data behind it
(exportable, re-analysable). To give the trends something to show:

* the IR tracker is stable, and room lights make no difference to it;
* the HD surface system (a quiet unit) has an SI scale that slowly drifts, so its SI RMSE
  at ±5 mm creeps towards and over the SRS tolerance in the last weeks;
* the earlier-generation surface system is noisier and judged with the ``conventional``
  profile; lights-off days are a little noisier for both surface systems.

QA runs daily except Sundays, at about 07:30 UTC.
"""

from __future__ import annotations

import datetime as dt
import logging
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from sqlalchemy import select

from app.core.protocols import get_protocol
from app.core.simulator import TRACKER_PRESETS, Extrinsics, TrackerPreset, simulate_session
from app.jobs.analysis import run_analysis
from app.storage import repository as repo
from app.storage.engine import Database
from app.storage.models import Device, Phantom, QASession
from app.storage.vocab import SessionSource, SessionStatus

log = logging.getLogger(__name__)

DEMO_PHANTOM = {"name": "Simulated hexapod", "driver": "hexapod", "port_url": "sim://"}
DEMO_PROTOCOL = "daily-quick"


@dataclass(frozen=True)
class DemoDevice:
    name: str
    preset: str
    kind: str
    vendor: str
    model: str
    room: str
    profile: str
    #: SI scale error added linearly over the backfill (0 at the start)
    si_scale_drift: float = 0.0
    #: noise multiplier on lights-off days
    lights_off_noise: float = 1.0
    #: noise multiplier of this unit against its preset (a well-tuned unit is quieter)
    noise_scale: float = 1.0


DEMO_DEVICES: tuple[DemoDevice, ...] = (
    DemoDevice("Polaris-like IR (simulated)", "polaris-like", "ir", "Simulated",
               "IR marker tracker", "Demo bunker 1", "srs"),
    DemoDevice("HD surface (simulated)", "hd-surface-like", "surface", "Simulated",
               "HD surface imaging", "Demo bunker 2", "srs", si_scale_drift=0.07,
               lights_off_noise=1.15, noise_scale=0.7),
    DemoDevice("Legacy surface (simulated)", "legacy-surface-like", "surface", "Simulated",
               "Earlier-generation surface imaging", "Demo bunker 3", "conventional",
               lights_off_noise=1.25),
)  # fmt: skip


def _ensure_catalogue(db: Database) -> tuple[int, list[tuple[int, DemoDevice]]]:
    with db.transaction() as s:
        repo.ensure_builtins(s)
        phantom = s.scalars(select(Phantom).where(Phantom.name == DEMO_PHANTOM["name"])).first()
        if phantom is None:
            phantom = Phantom(**DEMO_PHANTOM, active=True)
            s.add(phantom)
            s.flush()
            repo.audit(s, "phantom.create", "phantom", phantom.id, detail={"demo": True})
        devices = []
        for spec in DEMO_DEVICES:
            dev = s.scalars(select(Device).where(Device.name == spec.name)).first()
            if dev is None:
                dev = Device(
                    name=spec.name,
                    kind=spec.kind,
                    vendor=spec.vendor,
                    model=spec.model,
                    serial=f"SIM-{spec.preset.upper()}",
                    room=spec.room,
                    active=True,
                    tracker_source=f"sim:{spec.preset}",
                    qa_frequency_days=1,
                )
                s.add(dev)
                s.flush()
                repo.audit(s, "device.create", "device", dev.id, detail={"demo": True})
            devices.append((dev.id, spec))
        return phantom.id, devices


def _preset_for_day(spec: DemoDevice, frac: float, lights_off: bool) -> TrackerPreset:
    base = TRACKER_PRESETS[spec.preset]
    k = spec.noise_scale * (spec.lights_off_noise if lights_off else 1.0)
    scale = list(base.scale_error)
    scale[1] += spec.si_scale_drift * frac
    return replace(
        base,
        name=f"{base.name}-demo",
        position_noise_mm=tuple(float(v) * k for v in base.position_noise_mm),  # type: ignore[arg-type]
        scale_error=(scale[0], scale[1], scale[2]),
    )


def seed_demo(
    db: Database,
    *,
    days: int = 60,
    today: dt.date | None = None,
    seed: int = 2016,
) -> dict[str, Any]:
    """Register the demo catalogue and backfill ``days`` of daily QA; returns a summary."""
    t0 = time.perf_counter()
    phantom_id, devices = _ensure_catalogue(db)
    protocol = get_protocol(DEMO_PROTOCOL)
    today = today or dt.datetime.now(dt.UTC).date()
    dates = [today - dt.timedelta(days=d) for d in range(days, 0, -1)]
    dates = [d for d in dates if d.weekday() != 6]  # no QA on Sundays
    created = 0
    for index, (device_id, spec) in enumerate(devices):
        with db.session() as s:
            have = set(
                s.scalars(
                    select(QASession.idempotency_key).where(
                        QASession.device_id == device_id,
                        QASession.idempotency_key.like("demo-%"),
                    )
                )
            )
        rng = np.random.default_rng([seed, index])
        extrinsics = Extrinsics.random(spec.kind, rng)
        for k, day in enumerate(dates):
            day_seed = int(rng.integers(2**31))  # drawn for every day: reruns stay identical
            lights_off = bool(rng.random() < 0.2)
            minute = int(rng.integers(0, 40))
            key = f"demo-{day.isoformat()}"
            if key in have:
                continue
            frac = k / max(1, len(dates) - 1)
            sim = simulate_session(
                protocol, _preset_for_day(spec, frac, lights_off), seed=day_seed,
                extrinsics=extrinsics,
            )  # fmt: skip
            start = dt.datetime.combine(day, dt.time(7, 10 + minute), tzinfo=dt.UTC)
            _store_day(db, device_id, phantom_id, spec, sim, start, lights_off, key)
            created += 1
    elapsed = time.perf_counter() - t0
    log.info("demo data: %d sessions backfilled in %.1f s", created, elapsed)
    return {
        "phantom_id": phantom_id,
        "device_ids": [d for d, _ in devices],
        "sessions_created": created,
        "elapsed_s": elapsed,
    }


def _store_day(
    db: Database,
    device_id: int,
    phantom_id: int,
    spec: DemoDevice,
    sim: Any,
    start: dt.datetime,
    lights_off: bool,
    key: str,
) -> None:
    options = {"reference": "achieved"}  # as a live acquisition is analysed
    document = run_analysis(sim.poses, sim.frames, profile=spec.profile, options=options)
    duration = dt.timedelta(seconds=float(sim.frames.t_s[-1] - sim.frames.t_s[0]))
    with db.transaction() as s:
        profile = repo.resolve_profile(s, spec.profile)
        sess = repo.create_session(
            s,
            device_id=device_id,
            phantom_id=phantom_id,
            protocol_name=DEMO_PROTOCOL,
            protocol_version=1,
            profile_name=profile.name,
            profile_version=profile.version,
            conditions={
                "room_lights": "off" if lights_off else "on",
                "notes": "simulated demo history",
            },
            analysis_options=options,
            source=SessionSource.ACQUISITION,
            status=SessionStatus.COMPLETED,
            idempotency_key=key,
            created_at=start,
        )
        sess.started_at = start
        sess.finished_at = start + duration
        repo.save_raw(s, sess.id, sim.poses, sim.frames)
        repo.save_result(
            s,
            sess.id,
            document,
            method="joint",
            protocol_snapshot=get_protocol(DEMO_PROTOCOL).to_dict(),
            created_at=start + duration,
        )
