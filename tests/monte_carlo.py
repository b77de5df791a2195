"""The calibration Monte Carlo against the Cramér–Rao prediction, for tests and ``make bench``.

The issue's two noise levels (isotropic, no systematic error, no dropout), the calibration
part of a built-in protocol, and the RMS of the joint calibration's errors over seeded
simulations against the simulator's hidden truth.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from scipy.spatial.transform import Rotation

from app.core.calibration import calibrate
from app.core.protocols import Protocol, get_protocol
from app.core.simulator import TrackerPreset, simulate_session

SURFACE = TrackerPreset(
    name="surface-noise", kind="surface", frame_rate_hz=4.0,
    position_noise_mm=(0.3, 0.3, 0.3), rotation_noise_deg=(0.06, 0.06, 0.06),
)  # fmt: skip
IR = TrackerPreset(
    name="ir-noise", kind="ir", frame_rate_hz=8.0,
    position_noise_mm=(0.05, 0.05, 0.05), rotation_noise_deg=(0.03, 0.03, 0.03),
)  # fmt: skip
SEEDS = range(100)


def calibration_only(name: str) -> Protocol:
    """Built-in protocol ``name`` without its evaluation poses (same dwell)."""
    p = get_protocol(name)
    return Protocol(
        name=p.name, poses=tuple(q for q in p.poses if q.phase != "evaluation"), dwell_s=p.dwell_s
    )


def monte_carlo(
    protocol: Protocol, preset: TrackerPreset, seeds: Iterable[int] = SEEDS
) -> dict[str, float]:
    """RMS norm over the seeds of the joint calibration's errors against the hidden truth."""
    e_hn, e_ha = [], []
    for seed in seeds:
        sim = simulate_session(protocol, preset, seed=seed)
        cal = calibrate(sim.poses, sim.frames, method="joint")
        truth = sim.truth["extrinsics"]
        e_hn.append(cal.delta_HN_mm - np.asarray(truth["delta_HN_mm"]))
        R_err = cal.R_HA * Rotation.from_matrix(truth["R_HA"]).inv()
        e_ha.append(np.degrees(R_err.as_rotvec()))
    rms = lambda e: float(np.sqrt(np.mean(np.sum(np.square(e), axis=1))))  # noqa: E731
    return {"delta_HN_mm": rms(e_hn), "R_HA_deg": rms(e_ha)}
