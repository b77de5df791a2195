"""Injectable clocks, so a 30-minute protocol can run in seconds against simulated hardware.

Every component that waits takes a clock. Real hardware runs on :class:`RealClock`.
:class:`SimClock` is virtual time that jumps forward on ``sleep``; :class:`ScaledClock`
really waits ``dt / speed`` while reporting ``dt`` of virtual time, so that live
progress stays visible in a demo.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float: ...

    def sleep(self, dt_s: float) -> None: ...


class RealClock:
    def now(self) -> float:
        return time.monotonic()

    def sleep(self, dt_s: float) -> None:
        if dt_s > 0:
            time.sleep(dt_s)


class SimClock:
    """Virtual time, starting at ``start_s``; ``sleep`` returns at once."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._t

    def sleep(self, dt_s: float) -> None:
        if dt_s > 0:
            with self._lock:
                self._t += dt_s


class ScaledClock:
    """Virtual time running ``speed`` times faster than the wall clock."""

    def __init__(self, speed: float, start_s: float = 0.0) -> None:
        if not speed > 0:
            raise ValueError("speed must be positive")
        self.speed = float(speed)
        self._origin_real = time.monotonic()
        self._origin_virtual = float(start_s)

    def now(self) -> float:
        return self._origin_virtual + (time.monotonic() - self._origin_real) * self.speed

    def sleep(self, dt_s: float) -> None:
        if dt_s > 0:
            time.sleep(dt_s / self.speed)
