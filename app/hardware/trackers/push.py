"""``push:``: frames a tracker-side program posts over HTTP, recorded like any other source.

The API (``POST /api/v1/devices/{id}/frames``) validates each batch and appends it to the
device's FIFO in a :class:`PushHub`, stamping ``host_time_s`` with the server's wall clock
at receipt. A :class:`PushSource` is the session's reader of one device's FIFO.

Times. Pushed ``t_s`` is on the tracker's own clock, but the trajectory runner stamps the
dwell windows on its injected clock. The source maps device time onto the runner clock by
one offset, fixed from the first non-empty read after :meth:`PushSource.start`::

    receipt on the runner clock ≈ clock.now() − (wall_clock() − host_time_s[-1])
    offset_s = receipt − device t_s[-1]           (the newest frame of that read)
    t_s      = device t_s + offset_s               (every frame, for the whole session)

so the device's frame spacing is kept exactly and times stay strictly increasing. The
estimate assumes the runner clock runs at wall-clock rate (real hardware runs on
``RealClock``); it includes the network and batching latency of that newest frame, which
``trackqa analyze --time-offset auto`` (cross-correlation, ``app.core.timing``) can refine
offline. Provenance: ``host_time_s`` is the receipt time (Unix seconds) and
``device_frame`` the device's own stamp, i.e. the pushed ``device_frame`` when the batch
carried one, else the pushed device ``t_s`` itself (bit-exact).

Frames pushed before ``start()`` (before the session began) are set aside: ``start()``
drains them, keeps them out of the session, counts them (``n_set_aside``, device time range
in ``set_aside_t_s``) and logs it; the worker writes the same into the session's audit.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from app.core.clock import Clock, RealClock
from app.core.data import FrameSet
from app.hardware.trackers.base import TrackerError

log = logging.getLogger(__name__)

#: Frames kept per device until read (about 30 minutes at 60 Hz).
MAX_BUFFERED_FRAMES = 120_000


class PushHub:
    """Per-device FIFO of pushed frames; thread-safe.

    A batch that would take a device past ``max_frames`` waiting frames is refused whole
    (``OverflowError``), so nothing already accepted is ever dropped. At most one reader
    (a :class:`PushSource`) may hold a device at a time, so no two sessions split a stream.
    """

    def __init__(self, max_frames: int = MAX_BUFFERED_FRAMES) -> None:
        self._lock = threading.Lock()
        self._buffers: dict[int, deque[FrameSet]] = {}
        self._counts: dict[int, int] = {}
        self._last_t: dict[int, float] = {}
        self._readers: set[int] = set()
        self.max_frames = max_frames

    def last_t_s(self, device_id: int) -> float | None:
        with self._lock:
            return self._last_t.get(device_id)

    def append(self, device_id: int, frames: FrameSet) -> int:
        """Queue ``frames``; returns how many frames are waiting. Raises ``OverflowError``."""
        with self._lock:
            waiting = self._counts.get(device_id, 0) + len(frames)
            if waiting > self.max_frames:
                raise OverflowError(
                    f"{waiting} frames would be waiting for device {device_id}, more than "
                    f"{self.max_frames}; nothing is reading them"
                )
            self._buffers.setdefault(device_id, deque()).append(frames)
            self._counts[device_id] = waiting
            self._last_t[device_id] = float(frames.t_s[-1])
            return waiting

    def read(self, device_id: int) -> FrameSet:
        """Every frame pushed for the device since the last read, in order."""
        return FrameSet.concatenate(self.read_batches(device_id))

    def read_batches(self, device_id: int) -> list[FrameSet]:
        """As :meth:`read`, batch by batch (each keeps its own provenance columns)."""
        with self._lock:
            parts = list(self._buffers.pop(device_id, ()))
            self._counts[device_id] = 0
        return parts

    def claim(self, device_id: int) -> None:
        """Become the device's only reader; ``TrackerError`` if another source holds it."""
        with self._lock:
            if device_id in self._readers:
                raise TrackerError(
                    f"device {device_id}'s pushed frames are already being recorded by "
                    "another session"
                )
            self._readers.add(device_id)

    def release(self, device_id: int) -> None:
        with self._lock:
            self._readers.discard(device_id)


def _strictly_increasing(t_s: np.ndarray, after_s: float) -> np.ndarray:
    """``t_s`` (non-decreasing) made strictly increasing and after ``after_s``.

    Adding the offset can round two device times closer than the clock's resolution to the
    same value; only then is each such frame moved up by the smallest representable step.
    """
    t = t_s.copy()
    while True:
        prev = np.concatenate(([after_s], t[:-1]))
        bad = t <= prev
        if not bad.any():
            return t
        t[bad] = np.nextafter(prev[bad], np.inf)


class PushSource:
    """The frames pushed for one device, as a :class:`~app.hardware.trackers.base.TrackerSource`."""

    def __init__(
        self,
        hub: PushHub,
        device_id: int,
        clock: Clock | None = None,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.hub = hub
        self.device_id = int(device_id)
        self.clock: Clock = clock or RealClock()
        self.wall_clock = wall_clock
        self.offset_s: float | None = None
        self.n_set_aside = 0
        self.set_aside_t_s: tuple[float, float] | None = None
        self.n_read = 0
        self._last_t_s = -np.inf
        self._started = False
        self._lock = threading.Lock()

    def start(self) -> None:
        """Claim the device's stream and set aside what was pushed before the session."""
        with self._lock:
            if self._started:
                return
            self.hub.claim(self.device_id)
            self._started = True
            early = self.hub.read(self.device_id)
            self.n_set_aside = len(early)
            if len(early):
                self.set_aside_t_s = (float(early.t_s[0]), float(early.t_s[-1]))
                log.warning(
                    "device %s: %d frame(s) pushed before the session started "
                    "(device t_s %.6f to %.6f) were set aside, not recorded",
                    self.device_id,
                    len(early),
                    *self.set_aside_t_s,
                )

    def read(self) -> FrameSet:
        """Frames pushed since the last read, oldest first, on the runner clock."""
        with self._lock:
            if not self._started:
                raise TrackerError("push source: read() before start()")
            batches = self.hub.read_batches(self.device_id)
            if not batches:
                return FrameSet.empty()
            if any(b.host_time_s is None for b in batches):  # the API always stamps it
                raise TrackerError(f"device {self.device_id}: pushed frames without host_time_s")
            # The device's own stamp, batch by batch: its device_frame when it sent one.
            batches = [
                b if b.device_frame is not None else replace(b, device_frame=b.t_s.copy())
                for b in batches
            ]
            frames = FrameSet.concatenate(batches)
            device_t = frames.t_s
            if self.offset_s is None:
                assert frames.host_time_s is not None
                receipt_s = self.clock.now() - (self.wall_clock() - float(frames.host_time_s[-1]))
                self.offset_s = receipt_s - float(device_t[-1])
            t = _strictly_increasing(device_t + self.offset_s, self._last_t_s)
            self._last_t_s = float(t[-1])
            self.n_read += len(frames)
            return replace(frames, t_s=t)

    def audit_detail(self) -> dict[str, Any]:
        """What the session's audit records about this stream."""
        return {
            "device_id": self.device_id,
            "offset_s": self.offset_s,
            "n_frames_read": self.n_read,
            "n_set_aside": self.n_set_aside,
            "set_aside_t_s": None if self.set_aside_t_s is None else list(self.set_aside_t_s),
        }

    def close(self) -> None:
        with self._lock:
            if self._started:
                self._started = False
                self.hub.release(self.device_id)
