"""How long a protocol takes on the phantom, before it runs.

Per pose the trajectory runner moves, waits until settled, waits the settle margin, then
dwells (``app/hardware/runner.py``). A move takes the longest strut travel at the strut
speed plus an acceleration allowance, the model of the reference hexapod (the simulator's
``strut_speed_mm_s`` and ``accel_time_s``); the first move starts from home. The figure is
real time: a simulated phantom run faster than real time divides it by its speed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.core.kinematics import PhantomGeometry, inverse_kinematics
from app.core.protocols import Protocol

#: The reference hexapod's strut speed and per-move acceleration allowance.
STRUT_SPEED_MM_S = 8.0
ACCEL_TIME_S = 0.3


@dataclass(frozen=True)
class DurationEstimate:
    n_poses: int
    dwell_s: float
    settle_s: float
    move_s: float

    @property
    def total_s(self) -> float:
        return self.dwell_s + self.settle_s + self.move_s

    def to_dict(self) -> dict[str, float | int]:
        return {"n_poses": self.n_poses, "dwell_s": self.dwell_s, "settle_s": self.settle_s,
                "move_s": self.move_s, "expected_duration_s": self.total_s}  # fmt: skip


def expected_duration(
    protocol: Protocol,
    geometry: PhantomGeometry | None = None,
    strut_speed_mm_s: float = STRUT_SPEED_MM_S,
    accel_time_s: float = ACCEL_TIME_S,
) -> DurationEstimate:
    """Dwell + settle margins + moves (home → first pose → … → last pose), in seconds."""
    if not strut_speed_mm_s > 0 or not accel_time_s >= 0:
        raise ValueError("strut_speed_mm_s must be positive and accel_time_s not negative")
    geometry = geometry or PhantomGeometry()
    poses = np.vstack([np.zeros((1, 6)), protocol.intended])
    lengths = inverse_kinematics(geometry, poses)  # (n + 1, 6)
    travel = np.max(np.abs(np.diff(lengths, axis=0)), axis=1)
    move_s = float(np.sum(travel / strut_speed_mm_s + accel_time_s))
    dwell_s = float(sum(protocol.dwell_of(p) for p in protocol.poses))
    settle_s = float(protocol.settle_margin_s * len(protocol.poses))
    return DurationEstimate(len(protocol.poses), dwell_s, settle_s, move_s)
