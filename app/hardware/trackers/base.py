"""The ``TrackerSource`` interface: a stream of timestamped 6DOF frames with a validity flag.

Every source stamps ``t_s`` on the clock it was given, the same clock the trajectory
runner uses for the dwell windows, and keeps provenance beside it: ``host_time_s`` (when
the host received the frame), ``device_frame`` (the device's own timestamp or frame
number, when it has one) and ``frame_status`` (why the device said a frame is valid or not,
when it says so).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from app.core.data import FrameSet


class TrackerError(Exception):
    """A tracker source that cannot be opened, or a stream that broke."""


@runtime_checkable
class TrackerSource(Protocol):
    def start(self) -> None: ...

    def read(self) -> FrameSet:
        """Frames received since the last read, oldest first (non-blocking)."""
        ...

    def close(self) -> None: ...
