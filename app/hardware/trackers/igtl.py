"""OpenIGTLink tracker source: ``igtl://host:port/<DeviceName>`` through the ``pyigtl`` client.

PLUS Server and 3D Slicer stream tracked tools as OpenIGTLink TRANSFORM messages, one
device name per transform (``ProbeToTracker``, ...). This source connects as a client and
turns every TRANSFORM message of its device into one frame:

* ``t_s`` and ``host_time_s``: the host's receive time on the injected clock (the clock the
  trajectory runner stamps dwell windows with);
* ``device_frame``: the message's own timestamp (seconds since 1970, from its header);
* position: the matrix's translation (mm); orientation: its rotation part.

Validity, decided here and documented in docs/importers.md:

* messages of other devices and of other types (IMAGE, STRING, ...) are **ignored** and
  counted (``ignored``), since a PLUS server sends every tool on one connection;
* a TRANSFORM whose rotation part is not a proper rotation (non-orthonormal, reflected or
  non-finite) is kept as an **invalid** frame (``valid = 0``, NaN orientation), because it
  means the tracker lost the tool;
* so is one whose metadata (OpenIGTLink v3 header) carries a status ``INVALID``, as
  PLUS writes ``<Name>TransformStatus``;
* no message means no frame: a tracker that stops sending produces a gap, which the
  analysis sees as missing frames in the dwell window.

pyigtl keeps only the newest message per device. So that no frame is lost between two
``read()`` calls, the client's incoming-message table is replaced by one that queues every
message as it is stored (with its receive time), in pyigtl's own receiving thread.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any
from urllib.parse import unquote, urlsplit

import numpy as np
from scipy.spatial.transform import Rotation

from app.core.clock import Clock, RealClock
from app.core.data import FrameSet
from app.core.transforms import check_rotation_matrices
from app.hardware.trackers.base import TrackerError

DEFAULT_PORT = 18944
#: Messages kept between two reads at most (over 15 minutes at 100 Hz); older ones are
#: dropped and counted in ``overflowed``, so a reader that stalls cannot exhaust memory.
MAX_QUEUED = 100_000


class _QueueingDict(dict):
    """pyigtl's ``incoming_messages`` that also queues each message with its receive time."""

    def __init__(self, source: IGTLSource) -> None:
        super().__init__()
        self._source = source

    def __setitem__(self, key: str, message: Any) -> None:
        src = self._source
        t = src.clock.now()
        with src._lock:
            if len(src._queue) == src._queue.maxlen:
                src.overflowed += 1  # the deque drops the oldest
            src._queue.append((t, message))
        super().__setitem__(key, message)


class IGTLSource:
    """TRANSFORM messages of one device on an OpenIGTLink server, as frames."""

    def __init__(
        self,
        host: str,
        port: int,
        device_name: str,
        clock: Clock | None = None,
    ) -> None:
        if not device_name:
            raise TrackerError("an OpenIGTLink source needs a device name")
        self.host = host
        self.port = int(port)
        self.device_name = device_name
        self.clock: Clock = clock or RealClock()
        self.ignored = 0
        self.overflowed = 0
        self._queue: deque[tuple[float, Any]] = deque(maxlen=MAX_QUEUED)
        self._lock = threading.Lock()
        self._client: Any = None

    @classmethod
    def from_url(cls, url: str, clock: Clock | None = None) -> IGTLSource:
        """``igtl://host[:port]/DeviceName`` (port 18944 when omitted)."""
        parts = urlsplit(url)
        if parts.scheme != "igtl":
            raise TrackerError(f"{url!r}: expected igtl://host:port/DeviceName")
        try:
            port = parts.port or DEFAULT_PORT
        except ValueError:
            raise TrackerError(f"{url!r}: the port is not a number from 1 to 65535") from None
        if not parts.hostname:
            raise TrackerError(f"{url!r}: no host; expected igtl://host:port/DeviceName")
        device = unquote(parts.path.lstrip("/"))
        if not device or "/" in device:
            raise TrackerError(
                f"{url!r}: give exactly one device name after the port, e.g. "
                f"igtl://{parts.hostname}:{port}/ProbeToTracker"
            )
        if len(device.encode("utf-8")) > 20:
            raise TrackerError(f"{url!r}: OpenIGTLink device names have at most 20 bytes")
        return cls(parts.hostname, port, device, clock=clock)

    @property
    def url(self) -> str:
        return f"igtl://{self.host}:{self.port}/{self.device_name}"

    @property
    def connected(self) -> bool:
        return bool(self._client is not None and self._client.is_connected())

    def start(self) -> None:
        """Start the client; it (re)connects in the background until :meth:`close`."""
        if self._client is not None:
            return
        import pyigtl

        client = pyigtl.OpenIGTLinkClient(host=self.host, port=self.port, start_now=False)
        if not isinstance(getattr(client, "incoming_messages", None), dict):
            raise TrackerError("this pyigtl version has no incoming_messages table to read from")
        with client.lock_incoming_messages:
            client.incoming_messages = _QueueingDict(self)
        self._client = client
        client.start()

    def read(self) -> FrameSet:
        """Frames of this device received since the last read, oldest first (non-blocking)."""
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
        keep = [
            (t, m)
            for t, m in items
            if getattr(m, "message_type", "") == "TRANSFORM" and m.device_name == self.device_name
        ]
        self.ignored += len(items) - len(keep)
        if not keep:
            return FrameSet(
                t_s=np.zeros(0),
                position_mm=np.zeros((0, 3)),
                quat_wxyz=np.zeros((0, 4)),
                valid=np.zeros(0, dtype=bool),
                host_time_s=np.zeros(0),
                device_frame=np.zeros(0),
            )
        return frames_from_messages(keep)

    def close(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            client.stop()

    def __enter__(self) -> IGTLSource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _status_invalid(message: Any) -> bool:
    meta = getattr(message, "metadata", None) or {}
    return any(
        k.lower().endswith("status") and str(v).strip().upper() == "INVALID"
        for k, v in meta.items()
    )


def frames_from_messages(items: list[tuple[float, Any]]) -> FrameSet:
    """Frames from ``(receive time, TransformMessage)`` pairs, vectorised over the batch."""
    n = len(items)
    t = np.array([ti for ti, _ in items], dtype=float)
    mats = np.array([np.asarray(m.matrix, dtype=float) for _, m in items]).reshape(n, 4, 4)
    stamps = np.array([float(m.timestamp) for _, m in items])
    ok, _ = check_rotation_matrices(mats[:, :3, :3])
    status_bad = np.array([_status_invalid(m) for _, m in items], dtype=bool)
    quat = np.full((n, 4), np.nan)
    if ok.any():
        quat[ok] = Rotation.from_matrix(mats[ok, :3, :3]).as_quat()[:, [3, 0, 1, 2]]
    return FrameSet(
        t_s=t,
        position_mm=mats[:, :3, 3].copy(),
        quat_wxyz=quat,
        valid=ok & ~status_bad & np.isfinite(mats[:, :3, 3]).all(axis=1),
        host_time_s=t.copy(),
        device_frame=stamps,
    )
