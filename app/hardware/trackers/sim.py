"""``sim:<preset>``: a simulated tracker watching the phantom's real motion.

Frames come at the preset's rate on the injected clock. Each frame observes the pose the
platform really had at that instant: for the simulated phantom, its simulator's motion
history (actuator errors, moves and all), never the command. Against a real phantom it
falls back to the encoder read-back at each ``read()``; without a phantom it sees home.

The source is pull-based: ``read()`` makes every frame due between the previous read and
``clock.now()``, so it needs no thread and runs at any clock speed.
"""

from __future__ import annotations

import math
import threading
from dataclasses import replace

import numpy as np

from app.core.clock import Clock, RealClock
from app.core.data import FrameSet
from app.core.simulator import TrackerPreset, TrackerSimulator
from app.hardware.trackers.base import TrackerError


class SimTrackerSource:
    def __init__(
        self,
        preset: str | TrackerPreset,
        phantom: object | None = None,
        clock: Clock | None = None,
        seed: int | None = None,
    ) -> None:
        try:
            self.tracker = TrackerSimulator(preset, seed=seed)
        except ValueError as exc:
            raise TrackerError(str(exc)) from None
        self.preset = self.tracker.preset.name
        self.phantom = phantom
        self.simulator = getattr(phantom, "simulator", None)
        if clock is None:
            clock = getattr(self.simulator, "clock", None) or RealClock()
        self.clock: Clock = clock
        self.period_s = 1.0 / self.tracker.frame_rate_hz
        self._t0: float | None = None
        self._next_k = 0
        self._lock = threading.Lock()

    @property
    def extrinsics(self) -> dict[str, object]:
        """The hidden truth the calibration should recover (for tests and demos)."""
        return self.tracker.extrinsics.to_dict()

    def start(self) -> None:
        with self._lock:
            self._t0 = self.clock.now()
            self._next_k = 0

    def read(self) -> FrameSet:
        with self._lock:
            if self._t0 is None:
                raise TrackerError("sim tracker: read() before start()")
            now = self.clock.now()
            k_last = math.floor((now - self._t0) / self.period_s + 1e-9)
            if k_last < self._next_k:
                return FrameSet.empty()
            k = np.arange(self._next_k, k_last + 1)
            self._next_k = k_last + 1
            t = self._t0 + k * self.period_s
            poses = self._poses_at(t)
            frames = self.tracker.observe(t, poses)
            return replace(frames, host_time_s=np.full(len(k), now), device_frame=k.astype(float))

    def _poses_at(self, t: np.ndarray) -> np.ndarray:
        if self.simulator is not None:
            return self.simulator.true_pose_at(t)
        if self.phantom is not None:
            pose = np.asarray(self.phantom.achieved_pose(), dtype=np.float64)  # type: ignore[attr-defined]
            return np.broadcast_to(pose, (len(t), 6)).copy()
        return np.zeros((len(t), 6))

    def close(self) -> None:
        pass
