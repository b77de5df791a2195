"""``ndi://host[:port]?rom=…`` and ``ndi:/dev/ttyUSB0?rom=…``: an NDI Polaris (Vega,
Spectra) through NDI's Combined API, with ``ndicapi`` as the client.

``ndicapi`` frames the commands and checks the replies' CRCs; it runs in a child process
(``ndi_link.py``) because its calls hold the GIL while they wait. What this module adds
to it (docs/importers.md, "NDI trackers"):

* **Frame validity.** A frame is valid only when its handle status is valid and neither
  port-status bit 0x40 (out of volume) nor 0x80 (partially in volume) is set; the reason
  is kept per frame in ``FrameSet.frame_status``. The pose of an out-of-volume frame is
  kept as received.
* **Timing.** ``device_frame`` is the tracker's frame number (unwrapped past 2³²) and
  ``t_s`` is derived from it: ``t_s = t₀ + (frame − frame₀) / 60 Hz`` on the injected
  clock, with ``t₀`` the earliest time the frames' arrivals allow (the least receive time
  less the frames since ``frame₀``, so the fastest delivery sets it, not the first). A
  poll between two camera frames returns the same frame again: it is not a new frame and
  is not recorded. A frame number that goes backwards (the camera restarted) starts a new
  anchor.
* **No shell ping**: a TCP connect to the tracker's own port, with a timeout.
* **Clear errors** for a wrong ROM, a busy port, and a tracker that does not answer (at
  start and while tracking: no frame for ``timeout_s`` ends the stream with an error).

Options: ``rom=FILE`` (repeatable, files in ``rom_dir``), ``tool=`` which ROM is the
phantom's marker (its file name or 1-based position; default the first), ``reply=bx`` or
``tx``, ``timeout_s`` (default 2). Other tools are tracked by the camera but not recorded.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import select
import subprocess
import sys
import threading
from collections import deque
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, urlsplit

import numpy as np

from app.core.clock import Clock, RealClock
from app.core.data import FrameSet
from app.core.vocab import FRAME_STATUSES, FrameStatus
from app.hardware.trackers import ndi_link
from app.hardware.trackers import ndi_protocol as ndi
from app.hardware.trackers.base import TrackerError

DEFAULT_PORT = 8765
FRAME_RATE_HZ = 60.0
ENV_HOSTS = "TRACKQA_TRACKER_HOSTS"
ENV_ROM_DIR = "TRACKQA_NDI_ROM_DIR"
MAX_URL_LENGTH = 500
MAX_ROMS = 6
START_TIMEOUT_S = 20.0
#: Frames kept between two reads at most (over an hour at 60 Hz); older ones are dropped
#: and counted in ``overflowed``.
MAX_QUEUED = 250_000
OPTIONS = frozenset({"rom", "tool", "reply", "timeout_s"})
_ROM_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,99}")
_SERIAL_RE = re.compile(
    r"/dev/tty[A-Za-z0-9_.\-]{1,64}|/dev/pts/[0-9]{1,6}|/dev/serial/by-(?:id|path)/"
    r"[A-Za-z0-9_.:+\-]{1,200}|COM[1-9][0-9]{0,2}"
)
_CODE = {s: i for i, s in enumerate(FRAME_STATUSES)}


@dataclass(frozen=True)
class NDISpec:
    """An ``ndi:`` URL, checked: where the tracker is and which tools to load."""

    url: str
    host: str | None
    port: int | None
    device: str | None
    roms: tuple[str, ...]
    tool_index: int
    reply: str
    timeout_s: float

    @property
    def where(self) -> str:
        return (
            f"the NDI tracker at {self.host}:{self.port}"
            if self.host
            else (f"the NDI tracker on {self.device}")
        )


def parse_ndi_url(url: str, allowed_hosts: Collection[str] | None = None) -> NDISpec:
    """Check an ``ndi:`` URL without opening anything; ``allowed_hosts`` (None: no check)
    are the hosts a network tracker may be on, as for network phantoms."""
    if not isinstance(url, str) or not url.startswith("ndi:"):
        raise TrackerError("expected ndi://HOST:PORT?rom=FILE.rom or ndi:/dev/ttyUSB0?rom=FILE.rom")
    if len(url) > MAX_URL_LENGTH:
        raise TrackerError(f"the ndi: URL is longer than {MAX_URL_LENGTH} characters")
    bad = next((c for c in url if not ("\x21" <= c <= "\x7e")), None)
    if bad is not None:
        raise TrackerError(f"the ndi: URL contains U+{ord(bad):04X}; only printable ASCII")
    if ".." in url or "#" in url or "%" in url:
        raise TrackerError("the ndi: URL may not contain '..', '#' or '%'")
    parts = urlsplit(url)
    host = port = device = None
    if url.startswith("ndi://"):
        if "@" in parts.netloc:
            raise TrackerError("ndi:// takes no user name or password")
        if parts.path not in ("", "/"):
            raise TrackerError("ndi://HOST:PORT takes no path; the options follow '?'")
        try:
            host, given = parts.hostname, parts.port
        except ValueError:
            given = -1
        if given is not None and not 1 <= given <= 65535:
            raise TrackerError("ndi://: the port must be a number in 1..65535")
        port = DEFAULT_PORT if given is None else given
        if not host:
            raise TrackerError("ndi://HOST:PORT needs a host")
        if allowed_hosts is not None:
            from app.hardware.phantom.urls import PhantomUrlError, _host_allowed

            try:
                ok = _host_allowed(host, port, allowed_hosts)
            except PhantomUrlError as exc:
                raise TrackerError(str(exc)) from None
            if not ok:
                listed = ", ".join(allowed_hosts) if allowed_hosts else "none are listed"
                raise TrackerError(
                    f"tracker host {host[:60]!r} is not in {ENV_HOSTS} ({listed}); an "
                    "administrator lists the hosts network trackers may reach"
                )
    else:
        device = parts.path
        if not _SERIAL_RE.fullmatch(device):
            raise TrackerError(
                f"{device[:60]!r} is not a serial device; use ndi:/dev/ttyUSB0, "
                "ndi:/dev/serial/by-id/..., ndi:COM3 or ndi://HOST:PORT"
            )
    roms: list[str] = []
    tool = reply = timeout = None
    for key, value in parse_qsl(parts.query, keep_blank_values=True, strict_parsing=False):
        if key not in OPTIONS:
            raise TrackerError(
                f"ndi: option {key[:30]!r} is unknown (known: {', '.join(sorted(OPTIONS))})"
            )
        if key == "rom":
            if not _ROM_RE.fullmatch(value) or not value.lower().endswith(".rom"):
                raise TrackerError(
                    f"ndi: rom={value[:60]!r}: give a tool definition file name ending in "
                    ".rom, without a directory"
                )
            roms.append(value)
        elif (key == "tool" and tool is not None) or (key == "reply" and reply is not None):
            raise TrackerError(f"ndi: option {key} given twice")
        elif key == "tool":
            tool = value
        elif key == "reply":
            reply = value
        else:
            timeout = value
    if not roms:
        raise TrackerError("ndi: give the tool's ROM file, e.g. ?rom=probe.rom")
    if len(roms) > MAX_ROMS:
        raise TrackerError(f"ndi: at most {MAX_ROMS} ROM files")
    index = 0
    if tool is not None:
        if tool.isdigit() and 1 <= int(tool) <= len(roms):
            index = int(tool) - 1
        elif tool in roms:
            index = roms.index(tool)
        else:
            raise TrackerError(
                f"ndi: tool={tool[:60]!r} is neither one of the rom= files nor 1..{len(roms)}"
            )
    if reply not in (None, "bx", "tx"):
        raise TrackerError("ndi: reply must be bx (binary) or tx (text)")
    timeout_s = 2.0
    if timeout is not None:
        try:
            timeout_s = float(timeout)
        except ValueError:
            timeout_s = math.nan
        if not 0.2 <= timeout_s <= 60:
            raise TrackerError("ndi: timeout_s must be a number of seconds in 0.2..60")
    return NDISpec(url, host, port, device, tuple(roms), index, (reply or "bx").upper(), timeout_s)


def rom_dir_from_environment() -> Path:
    return Path(os.environ.get(ENV_ROM_DIR) or ".")


def read_rom(rom_dir: Path, name: str) -> bytes:
    """A tool definition file's bytes (at most the 1024 a Polaris SROM holds)."""
    path = rom_dir / name
    try:
        with open(path, "rb") as f:
            data = f.read(ndi.ROM_BYTES + 1)
    except FileNotFoundError:
        raise TrackerError(f"ROM file {name} is not in {rom_dir}") from None
    except OSError as exc:
        raise TrackerError(f"cannot read ROM file {name}: {exc.strerror}") from None
    if len(data) > ndi.ROM_BYTES:
        raise TrackerError(f"ROM file {name} is larger than the {ndi.ROM_BYTES} bytes of an SROM")
    if not data:
        raise TrackerError(f"ROM file {name} is empty")
    return data


def frame_status(status: int, port: int) -> FrameStatus:
    """Why a frame is (in)valid, from its handle status and port-status bits."""
    if status == ndi.HANDLE_DISABLED:
        return FrameStatus.DISABLED
    if port & ndi.PORT_OUT_OF_VOLUME:
        return FrameStatus.OUT_OF_VOLUME
    if port & ndi.PORT_PARTIALLY_IN_VOLUME:
        return FrameStatus.PARTIALLY_IN_VOLUME
    if status != ndi.HANDLE_VALID:
        return FrameStatus.MISSING
    return FrameStatus.OK


class NDISource:
    """Frames of one tool of an NDI tracker (see the module docstring)."""

    def __init__(
        self,
        spec: NDISpec,
        clock: Clock | None = None,
        *,
        rom_dir: Path | None = None,
        frame_rate_hz: float = FRAME_RATE_HZ,
        start_timeout_s: float = START_TIMEOUT_S,
    ) -> None:
        self.spec = spec
        #: how long INIT, the ROMs and TSTART may take before the tracker is named silent
        self.start_timeout_s = start_timeout_s
        self.clock: Clock = clock or RealClock()
        self.rom_dir = rom_dir if rom_dir is not None else rom_dir_from_environment()
        self.period_s = 1.0 / frame_rate_hz
        self.version = ""
        self.bad_crc = 0
        self.overflowed = 0
        self.restarts = 0
        self.n_frames = 0
        #: camera frames between two recorded ones that no poll fetched (the host's
        #: shortfall, not the tracker's: the frame numbers say they were made)
        self.missed = 0
        self._roms = [read_rom(self.rom_dir, name) for name in spec.roms]
        self._proc: subprocess.Popen[bytes] | None = None
        self._queue: deque[tuple[Any, ...]] = deque(maxlen=MAX_QUEUED)
        self._lock = threading.Lock()
        self._error: str | None = None
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._closing = False
        self._anchor: tuple[float, int] | None = None
        self._last_raw: int | None = None
        self._unwrapped = 0

    @property
    def emulated(self) -> bool:
        """Whether the tracker said it is trackqa's emulator (``VER``): simulated data."""
        from app.hardware.trackers.ndi_sim import EMULATOR_MARK

        return EMULATOR_MARK in self.version

    def start(self) -> None:
        if self._proc is not None:
            return
        speed = getattr(self.clock, "speed", 1.0)
        cfg = {
            "transport": "tcp" if self.spec.host else "serial",
            "host": self.spec.host,
            "port": self.spec.port,
            "device": self.spec.device,
            "where": self.spec.where,
            "connect_s": min(self.spec.timeout_s * 2, 10.0),
            "roms": [r.hex() for r in self._roms],
            "rom_names": list(self.spec.roms),
            "tool_index": self.spec.tool_index,
            "reply": self.spec.reply,
            "option": "0801",
            "period_s": self.period_s / speed if math.isfinite(speed) else 0.0,
        }
        self._proc = subprocess.Popen(
            [sys.executable, "-I", ndi_link.__file__],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            bufsize=0,
        )
        assert self._proc.stdin is not None
        self._proc.stdin.write(json.dumps(cfg).encode() + b"\n")
        self._proc.stdin.flush()
        self._thread = threading.Thread(target=self._reader, daemon=True, name="ndi-reader")
        self._thread.start()
        if not self._ready.wait(self.start_timeout_s) and self._error is None:
            self._fail(
                f"{self.spec.where} did not finish starting within {self.start_timeout_s:g} s "
                "(INIT, the ROMs, TSTART): is it an NDI tracker, and is it answering?"
            )
        if self._error is not None:
            message = self._error
            self.close()
            raise TrackerError(message)

    # -- the reader thread -------------------------------------------------------------
    def _fail(self, message: str) -> None:
        with self._lock:
            if self._error is None:
                self._error = message
        self._kill()
        self._ready.set()

    def _kill(self) -> None:
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.kill()

    def _reader(self) -> None:
        proc = self._proc
        assert proc is not None and proc.stdout is not None
        fd = proc.stdout.fileno()
        buf = bytearray()
        head = ndi_link.HEAD
        while True:
            timeout = self.spec.timeout_s if self._ready.is_set() else self.start_timeout_s
            r, _, _ = select.select([fd], [], [], timeout)
            if not r:
                if not self._ready.is_set():
                    continue  # start() names a tracker that never finished starting
                if not self._closing:
                    self._fail(
                        f"{self.spec.where} stopped answering: no frame for "
                        f"{self.spec.timeout_s:g} s"
                    )
                return
            chunk = os.read(fd, 65536)
            if not chunk:
                if not self._closing:
                    code = proc.wait()
                    self._fail(
                        f"the NDI client for {self.spec.where} ended unexpectedly (exit {code})"
                    )
                return
            buf += chunk
            now = self.clock.now()
            while len(buf) >= head.size:
                kind, n = head.unpack_from(buf)
                if n > ndi_link.MAX_MESSAGE_BYTES:
                    self._fail("the NDI client sent a message too large to be one")
                    return
                if len(buf) < head.size + n:
                    break
                payload = bytes(buf[head.size : head.size + n])
                del buf[: head.size + n]
                if kind == b"F":
                    self._frame(now, payload)
                elif kind == b"R":
                    info = json.loads(payload)
                    self.version = str(info.get("version", ""))
                    self._ready.set()
                elif kind == b"W":
                    self.bad_crc += 1
                elif kind == b"E":
                    info = json.loads(payload)
                    self._fail(str(info.get("message", "the NDI client failed")))
                    return

    def _frame(self, now: float, payload: bytes) -> None:
        _rx, status, port, raw, *values = ndi_link.FRAME.unpack(payload)
        step = 0 if self._last_raw is None else (raw - self._last_raw) % (1 << 32)
        if self._last_raw is not None and step == 0:
            return  # the same camera frame again
        if self._last_raw is not None and step >= 1 << 31:  # backwards: the camera restarted
            self.restarts += 1
            self._anchor = None
            step = 1
        if self._last_raw is None:
            self._unwrapped = raw  # the camera's own number; later ones count on from it
        self._last_raw = raw
        self.missed += step - 1 if step > 1 else 0
        self._unwrapped += step
        # t₀ is the earliest time the frame numbers allow: the least (receive time − frames
        # since the anchor × period) so far, lowered by at most half a period a frame so
        # that t_s keeps increasing; one late first frame does not offset the session.
        if self._anchor is None:
            self._anchor = (now, self._unwrapped)
        since = (self._unwrapped - self._anchor[1]) * self.period_s
        if now - since < self._anchor[0]:
            self._anchor = (
                max(now - since, self._anchor[0] - 0.5 * self.period_s),
                self._anchor[1],
            )
        t = self._anchor[0] + since
        code = _CODE[frame_status(status, port)]
        with self._lock:
            if len(self._queue) == self._queue.maxlen:
                self.overflowed += 1
            self._queue.append((t, now, float(self._unwrapped), code, *values[:7]))
            self.n_frames += 1

    # -- the TrackerSource interface ---------------------------------------------------
    def read(self) -> FrameSet:
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
            error = self._error
        if not items:
            if error is not None:
                raise TrackerError(error)
            empty = np.zeros(0)
            return FrameSet(
                t_s=empty, position_mm=np.zeros((0, 3)), quat_wxyz=np.zeros((0, 4)),
                valid=np.zeros(0, dtype=bool), host_time_s=empty.copy(),
                device_frame=empty.copy(), frame_status=empty.copy(),
            )  # fmt: skip
        a = np.array(items, dtype=float)
        codes = a[:, 3]
        quat = a[:, 4:8]
        pos = a[:, 8:11]
        norm = np.sqrt(np.einsum("ij,ij->i", quat, quat))
        valid = (codes == 0) & np.isfinite(pos).all(axis=1) & (np.abs(norm - 1.0) < 1e-3)
        return FrameSet(
            t_s=a[:, 0].copy(),
            position_mm=np.ascontiguousarray(pos),
            quat_wxyz=np.ascontiguousarray(quat),
            valid=valid,
            host_time_s=a[:, 1].copy(),
            device_frame=a[:, 2].copy(),
            frame_status=codes.copy(),
        )

    def close(self) -> None:
        self._closing = True
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.stdin is not None:
            with contextlib.suppress(OSError):
                proc.stdin.close()  # the child sends TSTOP and exits
        try:
            proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def stream_detail(self) -> dict[str, Any]:
        """What the stream did besides frames, for the session's audit trail."""
        return {
            "tracker": self.spec.url,
            "version": self.version.splitlines()[:4],
            "emulated": self.emulated,
            "frames": self.n_frames,
            "frames_not_fetched": self.missed,
            "bad_crc_replies": self.bad_crc,
            "restarts": self.restarts,
            "overflowed": self.overflowed,
        }

    def __enter__(self) -> NDISource:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def emulated_hardware(phantom: Any, tracker: Any) -> bool:
    """Whether the phantom and the ``ndi:`` tracker both say they are trackqa's simulators
    (``trackqa ndi-sim`` and the phantom it serves): only then may they run on a faster
    clock. The tracker is started to ask it; a later ``start()`` does nothing."""
    from app.hardware.phantom.simulator import FIRMWARE

    if FIRMWARE not in phantom.identify():
        return False
    tracker.start()
    return bool(getattr(tracker, "emulated", False))
