"""An emulated NDI Polaris Vega / Spectra, byte for byte on a TCP socket or a pty.

It answers the command subset of docs/ndi-protocol.md with the real framing
(``ndi_protocol.py``), so the ``ndi://`` source, and ``ndicapi`` under it, can be tested
without a camera:

* every command's CRC is checked (``ERROR04``), an unknown command answers ``ERROR01``;
* tools are loaded as on the device (``PHRQ``, ``PVWR`` in 64-byte chunks, ``PINIT``,
  ``PENA``) and tracked after ``TSTART``; ``BX`` and ``TX`` report every enabled handle;
* the frame number advances at ``frame_rate_hz`` (60 Hz) on the emulator's own clock, and
  a poll between two frames gets the same frame again, as from the camera;
* tool 1 is the marker array on the phantom: it sees the simulated phantom's true motion
  (:meth:`PhantomSimulator.true_pose_at`) through a tracker simulator with the preset's
  noise and hidden extrinsics, ``latency_s`` late; further tools are reference arrays
  that do not move;
* faults on request (:func:`parse_faults`): frames of the phantom's tool missing, out of
  volume or partially in volume; tracking replies with a bad CRC, dropped, stalled, or a
  disconnection;
* a second client while one is connected is accepted and closed at once (busy);
* every line received is logged (:attr:`NDIEmulator.received`).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import select
import socket
import threading
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from app.core.clock import Clock, RealClock
from app.core.kinematics import forward_kinematics
from app.core.simulator import TrackerSimulator, get_preset
from app.hardware.phantom.simulator import PhantomSimulator
from app.hardware.trackers import ndi_protocol as ndi

#: What ``VER`` answers; the ``ndi://`` source tells an emulator by this freeze tag.
FREEZE_TAG = "trackqa ndi-sim 1"
EMULATOR_MARK = "trackqa ndi-sim"
FRAME_RATE_HZ = 60.0
SERIAL_NUMBER = "TQ-000001"
#: Frames of the phantom's tool observed at once, ahead of the camera's clock.
BATCH_FRAMES = 30

#: Frame faults count frames since TSTART; reply faults count tracking replies (BX, TX).
FRAME_FAULTS = ("missing", "oov", "partial")
REPLY_FAULTS = ("crc", "drop", "stall", "disconnect")
_FAULT_RE = re.compile(
    r"(missing|oov|partial|crc|drop|stall|disconnect)@(\d+)(\+|-\d+)?(?::(\d+(?:\.\d+)?))?"
)
FAULT_SYNTAX = (
    "KIND@N[+|-M][:SECONDS] with KIND missing|oov|partial (the phantom's tool in the N-th "
    "frame since TSTART) or crc|drop|stall|disconnect (the N-th BX/TX reply); '+' repeats "
    "from N on, '-M' up to M; SECONDS is a stall's length (default 5)"
)


class _Disconnect(Exception):  # noqa: N818
    """Raised inside the emulator to close the connection (an injected disconnection)."""


@dataclass(frozen=True)
class Fault:
    kind: str
    at: int
    until: float  # last count hit (inclusive); math.inf for "from N on"
    seconds: float = 5.0

    def hits(self, count: int) -> bool:
        return self.at <= count <= self.until


def parse_faults(spec: str | list[str] | None) -> list[Fault]:
    """``"oov@120-240,drop@500"`` (or a list of such items) as faults."""
    if not spec:
        return []
    items = spec if isinstance(spec, list) else [spec]
    out: list[Fault] = []
    for item in items:
        for part in filter(None, (p.strip() for p in item.split(","))):
            m = _FAULT_RE.fullmatch(part)
            if not m or int(m.group(2)) < 1:
                raise ValueError(f"bad fault {part!r}: expected {FAULT_SYNTAX}")
            kind, at_text, span, secs = m.groups()
            at = int(at_text)
            until: float = at
            if span == "+":
                until = math.inf
            elif span:
                until = int(span[1:])
                if until < at:
                    raise ValueError(f"bad fault {part!r}: the range ends before it starts")
            if secs is not None and kind != "stall":
                raise ValueError(f"bad fault {part!r}: only 'stall' takes :SECONDS")
            seconds = float(secs) if secs is not None else 5.0
            if not 0 < seconds <= 600:
                raise ValueError(f"bad fault {part!r}: a stall lasts 0..600 s")
            out.append(Fault(kind, at, until, seconds))
    return out


@dataclass
class _Handle:
    number: int
    rom: bytearray = field(default_factory=lambda: bytearray(ndi.ROM_BYTES))
    chunks: set[int] = field(default_factory=set)
    initialized: bool = False
    enabled: bool = False
    tool: int = 0  # 1-based tool of the emulator, given at PINIT


def rom_is_valid(rom: bytes) -> bool:
    """The emulator's own check of a tool definition: it starts with ``NDI``."""
    return rom[:3] == b"NDI"


class NDIEmulator:
    """The camera's controller, in software; ``phantom`` is a :class:`PhantomSimulator`."""

    def __init__(
        self,
        phantom: object | None = None,
        *,
        preset: str = "polaris-like",
        seed: int | None = None,
        clock: Clock | None = None,
        tools: int = 1,
        faults: list[Fault] | str | None = None,
        latency_s: float = 0.0,
        frame_rate_hz: float = FRAME_RATE_HZ,
        start_frame: int | None = None,
    ) -> None:
        if not 1 <= tools <= 6:
            raise ValueError("the emulator tracks 1 to 6 tools")
        if not 0 <= latency_s <= 1:
            raise ValueError("latency must be 0..1 s")
        self.phantom = phantom
        self.clock: Clock = clock or getattr(phantom, "clock", None) or RealClock()
        base = get_preset(preset)
        self.tracker = TrackerSimulator(replace(base, frame_rate_hz=frame_rate_hz), seed=seed)
        self.preset = base.name
        self.n_tools = tools
        self.faults = parse_faults(faults) if isinstance(faults, str) else list(faults or [])
        self.latency_s = float(latency_s)
        self.frame_rate_hz = float(frame_rate_hz)
        rng = np.random.default_rng(seed)
        self._noise = np.random.default_rng(rng.integers(2**63))
        self.start_frame = int(rng.integers(1, 2**24)) if start_frame is None else start_frame
        self._t0 = self.clock.now()
        self._lock = threading.RLock()
        self._handles: dict[int, _Handle] = {}
        self._tracking = False
        self._tstart_frame = 0
        self._cache: dict[int, tuple[int, ndi.HandleFrame]] = {}
        self.commands_received = 0
        self.tracking_replies = 0
        self.busy_refused = 0
        self.received: deque[bytes] = deque(maxlen=100_000)
        self._servers: list[threading.Thread] = []
        self._shutdown = threading.Event()
        self._sockets: list[socket.socket] = []
        self._fds: list[int] = []
        self._client_active = threading.Event()
        self._client_gone = threading.Event()
        self._batch: (
            tuple[int | None, int, list[tuple[bool, tuple[float, ...], tuple[float, ...]]]] | None
        ) = None
        self._fk_cache: dict[bytes, np.ndarray] = {}

    @property
    def extrinsics(self) -> dict[str, object]:
        """The hidden truth the calibration should recover (for tests and demos)."""
        return self.tracker.extrinsics.to_dict()

    # -- the camera --------------------------------------------------------------------
    def frame_now(self) -> int:
        """The frame number now: it advances at ``frame_rate_hz`` on the emulator's clock."""
        k = math.floor((self.clock.now() - self._t0) * self.frame_rate_hz + 1e-9)
        return self.start_frame + k

    def frame_time(self, frame: int) -> float:
        return self._t0 + (frame - self.start_frame) / self.frame_rate_hz

    def _phantom_frame(self, frame: int) -> tuple[bool, tuple[float, ...], tuple[float, ...]]:
        """What the camera sees of the phantom's tool in ``frame``.

        Frames are observed :data:`BATCH_FRAMES` at a time, ahead, from the phantom's motion
        history as it stands; a new move changes the history and so drops the batch."""
        sim = getattr(self.phantom, "simulator", self.phantom)
        version = getattr(sim, "motion_version", None)
        batch = self._batch
        if (
            batch is None
            or version is None
            or version != batch[0]
            or not batch[1] <= frame < batch[1] + len(batch[2])
        ):
            frames = frame + np.arange(BATCH_FRAMES if version is not None else 1)
            t = self._t0 + (frames - self.start_frame) / self.frame_rate_hz - self.latency_s
            fs = self.tracker.observe(t, self._poses_at(sim, t))
            rows = [
                (bool(v), tuple(float(x) for x in q), tuple(float(x) for x in p))
                for v, q, p in zip(fs.valid, fs.quat_wxyz, fs.position_mm, strict=True)
            ]
            batch = self._batch = (version, frame, rows)
        return batch[2][frame - batch[1]]

    def _poses_at(self, sim: object, t: np.ndarray) -> np.ndarray:
        """The phantom's true pose6 (n, 6) at times ``t``; the forward kinematics is
        solved once per set of strut lengths (they hold still for a whole dwell)."""
        if isinstance(sim, PhantomSimulator):
            lengths = sim.lengths_at(t)
            uniq, inverse = np.unique(lengths, axis=0, return_inverse=True)
            keys = [row.tobytes() for row in uniq]
            todo = [i for i, k in enumerate(keys) if k not in self._fk_cache]
            if todo:
                if len(self._fk_cache) > 4096:
                    self._fk_cache.clear()
                solved = forward_kinematics(sim.geometry, uniq[todo])
                self._fk_cache.update(zip((keys[i] for i in todo), solved, strict=True))
            poses = np.array([self._fk_cache[k] for k in keys])
            return poses[np.asarray(inverse).reshape(-1)]
        true_pose_at = getattr(sim, "true_pose_at", None)
        if true_pose_at is not None:
            return np.asarray(true_pose_at(t), dtype=float).reshape(-1, 6)
        return np.zeros((len(t), 6))

    def _static_frame(self, tool: int) -> tuple[bool, tuple[float, ...], tuple[float, ...]]:
        base = np.array([150.0 * (tool - 1), -80.0, -1800.0])
        pos = base + self._noise.normal(size=3) * 0.03
        return True, (1.0, 0.0, 0.0, 0.0), tuple(float(p) for p in pos)

    def _handle_frame(self, h: _Handle, frame: int, option: int) -> ndi.HandleFrame:
        if not h.enabled:
            return ndi.HandleFrame(h.number, ndi.HANDLE_DISABLED, 0, frame)
        cached = self._cache.get(h.number)
        if cached is None or cached[0] != frame:
            if h.tool == 1:
                ok, quat, pos = self._phantom_frame(frame)
            else:
                ok, quat, pos = self._static_frame(h.tool)
            port = ndi.PORT_TRACKING
            k = frame - self._tstart_frame + 1
            if h.tool == 1:
                for f in self.faults:
                    if not f.hits(k):
                        continue
                    if f.kind == "missing":
                        ok = False
                    elif f.kind == "oov":
                        port |= ndi.PORT_OUT_OF_VOLUME
                    elif f.kind == "partial":
                        port |= ndi.PORT_PARTIALLY_IN_VOLUME
            status = ndi.HANDLE_VALID if ok else ndi.HANDLE_MISSING
            rms = float(abs(self._noise.normal()) * 0.05 + 0.08) if ok else None
            hf = ndi.HandleFrame(
                h.number, status, port, frame,
                quat if ok else None, pos if ok else None, rms,
            )  # fmt: skip
            self._cache[h.number] = (frame, hf)
        else:
            hf = cached[1]
        hidden = not option & ndi.OPTION_NOT_NORMALLY_REPORTED
        if hf.port_status & ndi.PORT_OUT_OF_VOLUME and hidden:
            # outside the volume a tool is reported only when asked for (0x0800)
            hf = replace(hf, status=ndi.HANDLE_MISSING, quat_wxyz=None, position_mm=None)
        return hf

    def _tracking_reply(self, option: int) -> list[ndi.HandleFrame]:
        frame = self.frame_now()
        return [
            self._handle_frame(h, frame, option)
            for h in sorted(self._handles.values(), key=lambda h: h.number)
            if h.initialized
        ]

    # -- the protocol ------------------------------------------------------------------
    def handle_line(self, raw: bytes) -> bytes | None:
        """Answer one received command line; None means no reply (an injected drop)."""
        with self._lock:
            self.received.append(raw)
            self.commands_received += 1
            try:
                cmd = ndi.parse_command(raw)
            except ndi.CommandError as exc:
                return ndi.encode_error(exc.code)
            if cmd.name in ("BX", "TX") and self._tracking:
                self.tracking_replies += 1
                n = self.tracking_replies
                hit = {f.kind: f for f in self.faults if f.kind in REPLY_FAULTS and f.hits(n)}
                if "disconnect" in hit:
                    raise _Disconnect
                if "drop" in hit:
                    return None
                stall = hit.get("stall")
            else:
                hit, stall = {}, None
            reply = self._answer(cmd)
        if stall is not None:
            self.clock.sleep(stall.seconds)
        if "crc" in hit:
            reply = reply[:-3] + bytes([reply[-3] ^ 0x01]) + reply[-2:]
        return reply

    def _answer(self, cmd: ndi.Command) -> bytes:
        name, p = cmd.name, cmd.params
        ok = ndi.encode_reply("OKAY")
        if name == "INIT":
            self._handles.clear()
            self._tracking = False
            self._cache.clear()
            return ok
        if name == "COMM":
            if not re.fullmatch(r"[0-7A][01][0-2][01][01]", p):
                return ndi.encode_error(0x24)
            return ok
        if name == "VER":
            return ndi.encode_reply(self._version(p))
        if name == "GETINFO":
            return self._getinfo(p)
        if name == "BEEP":
            return ndi.encode_reply("1")
        if name == "PHSR":
            return self._phsr(p)
        if name == "PHRQ":
            if len(p) != 14:
                return ndi.encode_error(0x07)
            free = next((k for k in range(1, 0xFF) if k not in self._handles), None)
            if free is None or len(self._handles) >= 12:
                return ndi.encode_error(0x2D)
            self._handles[free] = _Handle(free)
            return ndi.encode_reply(f"{free:02X}")
        if name in ("PHF", "PVWR", "PINIT", "PENA", "PDIS"):
            return self._port_command(name, p)
        if name == "TSTART":  # with no tool loaded too: BX then lists none
            self._tracking = True
            self._tstart_frame = self.frame_now()
            return ok
        if name == "TSTOP":
            self._tracking = False
            return ok
        if name in ("BX", "TX"):
            if not self._tracking:
                return ndi.encode_error(0x0C)
            try:
                option = int(p or "0001", 16)
            except ValueError:
                return ndi.encode_error(0x24)
            if not option & ndi.OPTION_TRANSFORMS or option & ~0x0801:
                return ndi.encode_error(0x24)  # only the options documented are emulated
            handles = self._tracking_reply(option)
            if name == "BX":
                return ndi.encode_bx(handles)
            return ndi.encode_reply(ndi.encode_tx_text(handles))
        return ndi.encode_error(0x01)

    def _version(self, p: str) -> str:
        if p not in ("0", "4", "5"):
            return "ERROR24"
        return (
            "Polaris Vega Control Firmware\n"
            f"NDI S/N: {SERIAL_NUMBER}\n"
            f"Freeze Tag: {FREEZE_TAG}\n"
            "Freeze Date: 2024-01-01\n"
            f"Emulated by {EMULATOR_MARK}: not an NDI product\n"
        )

    def _getinfo(self, p: str) -> bytes:
        values = {
            "Features.Firmware.Version": FREEZE_TAG,
            "Param.Tracking.Frame Frequency": f"{self.frame_rate_hz:g}",
            "Config.Serial Number": SERIAL_NUMBER,
        }
        if p not in values:
            return ndi.encode_error(0x24)
        return ndi.encode_reply(f"{p}={values[p]};0;R;;;")

    def _phsr(self, p: str) -> bytes:
        option = p or "00"
        sel: Callable[[_Handle], bool]
        if option == "00":
            sel = lambda h: True  # noqa: E731
        elif option == "01":
            sel = lambda h: False  # noqa: E731  (none waits to be freed)
        elif option == "02":
            sel = lambda h: not h.initialized  # noqa: E731
        elif option == "03":
            sel = lambda h: h.initialized and not h.enabled  # noqa: E731
        elif option == "04":
            sel = lambda h: h.enabled  # noqa: E731
        else:
            return ndi.encode_error(0x24)
        hs = [h for h in sorted(self._handles.values(), key=lambda h: h.number) if sel(h)]
        return ndi.encode_reply(f"{len(hs):02X}" + "".join(f"{h.number:02X}001" for h in hs))

    def _port_command(self, name: str, p: str) -> bytes:
        try:
            number = int(p[:2], 16)
        except ValueError:
            return ndi.encode_error(0x08)
        h = self._handles.get(number)
        if h is None:
            return ndi.encode_error(0x08)
        ok = ndi.encode_reply("OKAY")
        if name == "PHF":
            if self._tracking:
                return ndi.encode_error(0x0C)
            del self._handles[number]
            return ok
        if name == "PVWR":
            if self._tracking:
                return ndi.encode_error(0x0C)
            addr_text, data = p[2:6], p[6:]
            try:
                addr = int(addr_text, 16)
                chunk = bytes.fromhex(data)
            except ValueError:
                return ndi.encode_error(0x24)
            if addr % ndi.ROM_CHUNK_BYTES or addr >= ndi.ROM_BYTES or len(chunk) != 64:
                return ndi.encode_error(0x24)
            h.rom[addr : addr + 64] = chunk
            h.chunks.add(addr)
            return ok
        if name == "PINIT":
            if not h.chunks:
                return ndi.encode_error(0x0D)
            if not rom_is_valid(bytes(h.rom)):
                return ndi.encode_error(0x40)
            h.initialized = True
            h.tool = 1 + sum(1 for o in self._handles.values() if o.tool and o is not h)
            if h.tool > self.n_tools:
                h.tool = self.n_tools + 1  # a tool no array stands for: never seen
            return ok
        if name == "PENA":
            if not h.initialized:
                return ndi.encode_error(0x0E)
            if p[2:] not in ("S", "D", "B"):
                return ndi.encode_error(0x24)
            h.enabled = h.tool <= self.n_tools
            return ok
        h.enabled = False  # PDIS
        return ok

    # -- transports --------------------------------------------------------------------
    def serve_tcp(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Serve on a TCP socket in a background thread; returns the bound (host, port)."""
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((host, port))
        srv.listen(4)
        srv.settimeout(0.1)
        self._sockets.append(srv)
        th = threading.Thread(target=self._accept_loop, args=(srv,), daemon=True)
        th.start()
        self._servers.append(th)
        h, p = srv.getsockname()[:2]
        return h, p

    def _accept_loop(self, srv: socket.socket) -> None:
        while not self._shutdown.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            # one client at a time, as on the camera (a client that just left may still
            # be on its way out)
            if self._client_active.is_set() and not self._client_gone.wait(0.5):
                self.busy_refused += 1
                conn.close()
                continue
            self._client_gone.clear()
            self._client_active.set()
            conn.settimeout(0.1)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sockets.append(conn)
            th = threading.Thread(target=self._serve_conn, args=(conn,), daemon=True)
            th.start()

    def _serve_conn(self, conn: socket.socket) -> None:
        try:
            self._serve_stream(conn.recv, conn.sendall)
        finally:
            with contextlib.suppress(OSError):
                conn.close()
            with self._lock:
                self._tracking = False
            self._client_active.clear()
            self._client_gone.set()

    def serve_pty(self) -> str:
        """Serve on a new pseudo-terminal; returns the path a client opens."""
        master, slave = os.openpty()
        tty.setraw(slave)
        tty.setraw(master)
        self._fds += [master, slave]
        path = os.ttyname(slave)

        def recv(n: int) -> bytes:
            r, _, _ = select.select([master], [], [], 0.1)
            if not r:
                raise TimeoutError
            return os.read(master, n)

        def send(data: bytes) -> None:
            os.write(master, data)

        def loop() -> None:
            if self._serve_stream(recv, send):
                os.close(master)  # an injected disconnection: the port goes away
                self._fds.remove(master)

        th = threading.Thread(target=loop, daemon=True)
        th.start()
        self._servers.append(th)
        return path

    def _serve_stream(self, recv: Callable[[int], bytes], send: Callable[[bytes], None]) -> bool:
        """Answer commands until the peer goes away; True for an injected disconnection."""
        buf = b""
        while not self._shutdown.is_set():
            try:
                chunk = recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return False
            if not chunk:
                return False
            buf += chunk
            while True:
                buf = buf.lstrip(b"\n")
                cr = buf.find(b"\r")
                if cr < 0 and len(buf) <= ndi.MAX_COMMAND_BYTES:
                    break
                if cr < 0:  # an endless line: answer it as too long and start afresh
                    raw, buf = buf + b"\r", b""
                else:
                    raw, buf = buf[: cr + 1], buf[cr + 1 :]
                try:
                    reply = self.handle_line(raw)
                except _Disconnect:
                    return True
                if reply is not None:
                    try:
                        send(reply)
                    except OSError:
                        return False
        return False

    def close(self) -> None:
        """Stop serving and release every socket and pty."""
        self._shutdown.set()
        for s in self._sockets:
            with contextlib.suppress(OSError):
                s.close()
        for th in self._servers:
            th.join(timeout=2.0)
        for fd in self._fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        self._sockets.clear()
        self._fds.clear()

    def __enter__(self) -> NDIEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
