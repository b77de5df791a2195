"""A simulated hexapod phantom that speaks the serial protocol (docs/serial-protocol.md).

It is the hardware the project is built against: the real :class:`SerialPhantom` driver
talks to it over a TCP socket or a pty, byte for byte as it would to a serial port.

* Motion: struts move together on a smooth (cosine) profile; a move takes
  ``max |Δl| / strut_speed_mm_s + accel_time_s``, divided by ``speed``, on ``clock``.
* Actuator error: each strut lands within a few hundredths of a mm of its command
  (Gaussian, clipped at 3σ); the encoders read the real length to ``encoder_resolution_mm``.
* The true motion is kept as a history, so a simulated tracker can observe the pose the
  platform really had at any instant (:meth:`PhantomSimulator.true_pose_at`).
* Faults on request (:class:`FaultPlan`): a dropped reply, a garbled checksum, a stall,
  a fault code, a disconnection.
* Every byte received is logged (:attr:`PhantomSimulator.received`), so tests can prove
  what the driver did and did not send.
"""

from __future__ import annotations

import contextlib
import os
import re
import select
import socket
import threading
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.core.clock import Clock, RealClock
from app.core.kinematics import PhantomGeometry, forward_kinematics
from app.hardware.phantom import protocol as proto

FIRMWARE = "trackqa-sim fw1.0"


class _Disconnect(Exception):  # noqa: N818
    """Raised inside the simulator to close the connection (an injected disconnection)."""


@dataclass(frozen=True)
class Fault:
    """One injected fault.

    ``kind`` is ``drop`` (no reply), ``garble`` (reply with a wrong checksum) or
    ``disconnect`` (close the connection), counted on received command lines; or ``stall``
    (the move stops half-way and the status stays ``MOVING``) or ``fault`` (the move stops
    half-way and the status turns ``FAULT <code>``), counted on MOVE commands. ``at`` is
    1-based; ``repeat`` makes it apply to every count from ``at`` on.
    """

    kind: str
    at: int
    code: int = 4
    repeat: bool = False

    def hits(self, count: int) -> bool:
        return count >= self.at if self.repeat else count == self.at


_FAULT_RE = re.compile(r"(drop|garble|disconnect|stall|fault)@(\d+)(\+?)(?::(\d+))?")
FAULT_SYNTAX = (
    "KIND@N[+][:CODE] with KIND drop|garble|disconnect (N-th command line) or "
    "stall|fault (N-th MOVE); '+' repeats from N on; CODE is the fault code (default 4)"
)


def parse_faults(spec: str | list[str] | None) -> list[Fault]:
    """Parse ``"drop@3,fault@2:5"`` (or a list of such items) into faults."""
    if not spec:
        return []
    items = spec if isinstance(spec, list) else [spec]
    out: list[Fault] = []
    for item in items:
        for part in filter(None, (p.strip() for p in item.split(","))):
            m = _FAULT_RE.fullmatch(part)
            if not m or int(m.group(2)) < 1:
                raise ValueError(f"bad fault {part!r}: expected {FAULT_SYNTAX}")
            kind, at, rep, code = m.groups()
            if code is not None and kind != "fault":
                raise ValueError(f"bad fault {part!r}: only 'fault' takes a :CODE")
            c = int(code) if code is not None else 4
            if not 1 <= c <= 999:
                raise ValueError(f"bad fault {part!r}: code must be in 1..999")
            out.append(Fault(kind, int(at), c, bool(rep)))
    return out


def _profile(tau: NDArray[np.float64]) -> NDArray[np.float64]:
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(tau, 0.0, 1.0))


class PhantomSimulator:
    """The phantom's controller, actuators and encoders, in software."""

    def __init__(
        self,
        geometry: PhantomGeometry | None = None,
        *,
        speed: float = 1.0,
        clock: Clock | None = None,
        seed: int | None = None,
        faults: list[Fault] | str | None = None,
        strut_speed_mm_s: float = 8.0,
        accel_time_s: float = 0.3,
        actuator_error_mm: float = 0.02,
        encoder_resolution_mm: float = 0.001,
    ) -> None:
        if not speed > 0:
            raise ValueError("speed must be positive")
        self.geometry = geometry or PhantomGeometry()
        self.speed = float(speed)
        self.clock: Clock = clock or RealClock()
        self.faults = parse_faults(faults) if isinstance(faults, str) else list(faults or [])
        self.strut_speed_mm_s = strut_speed_mm_s
        self.accel_time_s = accel_time_s
        self.actuator_error_mm = actuator_error_mm
        self.encoder_resolution_mm = encoder_resolution_mm
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        home = self.geometry.home_lengths_mm()
        t0 = self.clock.now()
        # motion history: segment k runs from _t0[k] to _t1[k], from _L0[k] to _L1[k], and
        # freezes at _tcut[k] (a stop, stall or fault) when that is earlier
        self._t0 = [t0]
        self._t1 = [t0]
        self._tcut = [np.inf]
        self._L0 = [home.copy()]
        self._L1 = [home.copy()]
        self._stalled = False
        self._latched = 0  # fault code latched now (1 = stopped)
        self._pending: tuple[float, int] | None = None  # (time, code) a fault will latch
        self.commands_received = 0
        self.moves_received = 0
        #: changes whenever the motion history does (a move, a stop, a stall)
        self.motion_version = 0
        #: the latest raw lines received, in order (for tests and debugging)
        self.received: deque[bytes] = deque(maxlen=100_000)
        self._servers: list[threading.Thread] = []
        self._shutdown = threading.Event()
        self._sockets: list[socket.socket] = []
        self._fds: list[int] = []

    # -- physics -----------------------------------------------------------------------
    def lengths_at(self, t_s: ArrayLike) -> NDArray[np.float64]:
        """The real strut lengths (n, 6) at times ``t_s`` (n,), from the motion history."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        with self._lock:
            t0, t1, tc = np.array(self._t0), np.array(self._t1), np.array(self._tcut)
            L0, L1 = np.array(self._L0), np.array(self._L1)
        k = np.clip(np.searchsorted(t0, t, side="right") - 1, 0, len(t0) - 1)
        te = np.minimum(t, tc[k])
        dur = t1[k] - t0[k]
        tau = np.where(dur > 0, (te - t0[k]) / np.where(dur > 0, dur, 1.0), 1.0)
        return L0[k] + _profile(tau)[:, None] * (L1[k] - L0[k])

    def true_pose_at(self, t_s: ArrayLike) -> NDArray[np.float64]:
        """The platform's real pose6 (n, 6) at times ``t_s``: what a tracker sees."""
        L = self.lengths_at(t_s)
        uniq, inverse = np.unique(L, axis=0, return_inverse=True)
        return forward_kinematics(self.geometry, uniq)[np.asarray(inverse).reshape(-1)]

    def _now_lengths(self) -> NDArray[np.float64]:
        return self.lengths_at(self.clock.now())[0]

    def _cut(self, t: float) -> None:
        self._tcut[-1] = min(self._tcut[-1], t)
        self.motion_version += 1

    def _state(self, t: float) -> tuple[str, int]:
        if self._pending is not None and t >= self._pending[0]:
            self._latched = self._pending[1]
            self._pending = None
        if self._latched:
            return "fault", self._latched
        if self._stalled:
            return "moving", 0
        if t < min(self._t1[-1], self._tcut[-1]):
            return "moving", 0
        return "idle", 0

    def _start_move(self, target: NDArray[np.float64]) -> None:
        t = self.clock.now()
        start = self._now_lengths()
        self._cut(t)
        # Gaussian actuator error, clipped at 3σ: a real controller's in-position window
        actual = target + np.clip(self._rng.normal(size=6), -3.0, 3.0) * self.actuator_error_mm
        dur = (np.max(np.abs(actual - start)) / self.strut_speed_mm_s + self.accel_time_s) / (
            self.speed
        )
        self._t0.append(t)
        self._t1.append(t + dur)
        self._tcut.append(np.inf)
        self._L0.append(start)
        self._L1.append(actual)
        self._stalled = False
        self.motion_version += 1

    # -- protocol ----------------------------------------------------------------------
    def handle_line(self, raw: bytes) -> bytes | None:
        """Answer one received line; None means no reply (an injected drop)."""
        with self._lock:
            self.received.append(raw)
            self.commands_received += 1
            n = self.commands_received
            for f in self.faults:
                if f.kind == "disconnect" and f.hits(n):
                    raise _Disconnect
            body = self._answer(raw)
            if any(f.kind == "drop" and f.hits(n) for f in self.faults):
                return None
            line = proto.encode_line(body)
            if any(f.kind == "garble" and f.hits(n) for f in self.faults):
                cs = line[-3:-1]
                line = line[:-3] + (b"00" if cs != b"00" else b"FF") + b"\n"
            return line

    def _answer(self, raw: bytes) -> str:
        try:
            body = proto.decode_line(raw)
        except proto.ChecksumError:
            return "ERR 1 checksum mismatch"
        except proto.ProtocolError as exc:
            if len(raw) > proto.MAX_LINE_BYTES:
                return "ERR 5 line too long"
            return f"ERR 2 {_clean(str(exc))}"
        try:
            cmd = proto.parse_command(body)
        except proto.ProtocolError as exc:
            return f"ERR 2 {_clean(str(exc))}"
        t = self.clock.now()
        state, code = self._state(t)
        g = self.geometry
        if cmd.name == "ID":
            return f"ID {FIRMWARE} {g.name}"
        if cmd.name == "STATUS":
            return f"STATUS FAULT {code}" if state == "fault" else f"STATUS {state.upper()}"
        if cmd.name == "READ":
            L = self._now_lengths()
            res = self.encoder_resolution_mm
            enc = np.round(L / res) * res if res > 0 else L
            return "POS " + proto.format_lengths(enc)
        if cmd.name == "STOP":
            self._cut(t)
            self._stalled = False
            self._pending = None
            self._latched = 1
            return "ACK STOP"
        if cmd.name == "RESET":
            self._cut(t)
            self._stalled = False
            self._pending = None
            self._latched = 0
            return "ACK RESET"
        if state == "fault":
            return f"ERR 4 latched fault {code}: send RESET"
        if cmd.name == "HOME":
            self._start_move(g.home_lengths_mm())
            return "ACK HOME"
        # MOVE
        assert cmd.lengths_mm is not None
        L = cmd.lengths_mm
        bad = np.flatnonzero((g.stroke_min_mm > L) | (g.stroke_max_mm < L))
        if bad.size:
            i = int(bad[0])
            return (
                f"ERR 3 strut {i + 1} length {L[i]:.4f} outside stroke "
                f"{g.stroke_min_mm:g}..{g.stroke_max_mm:g}"
            )
        self.moves_received += 1
        m = self.moves_received
        self._start_move(L)
        t0, t1 = self._t0[-1], self._t1[-1]
        for f in self.faults:
            if f.kind == "stall" and f.hits(m):
                self.motion_version += 1
                self._tcut[-1] = t0 + 0.4 * (t1 - t0)
                self._stalled = True
            elif f.kind == "fault" and f.hits(m):
                self.motion_version += 1
                self._tcut[-1] = t0 + 0.5 * (t1 - t0)
                self._pending = (self._tcut[-1], f.code)
        return "ACK MOVE"

    # -- transports --------------------------------------------------------------------
    def serve_tcp(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Serve on a TCP socket in a background thread; returns the bound (host, port)."""
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((host, port))
        srv.listen(1)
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
            conn.settimeout(0.1)
            self._sockets.append(conn)
            try:
                self._serve_stream(conn.recv, conn.sendall)
            finally:
                conn.close()

    def serve_pty(self) -> str:
        """Serve on a new pseudo-terminal; returns the path a driver opens (``/dev/pts/N``)."""
        master, slave = os.openpty()
        tty.setraw(slave)
        tty.setraw(master)
        self._fds += [master, slave]  # keep the slave open so the master never sees EOF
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
        """Answer lines until the peer goes away; True for an injected disconnection."""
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
                nl = buf.find(b"\n")
                if nl < 0 and len(buf) <= proto.MAX_LINE_BYTES:
                    break
                if nl < 0:  # an endless line: answer it as too long and start afresh
                    raw, buf = buf + b"\n", b""
                else:
                    raw, buf = buf[: nl + 1], buf[nl + 1 :]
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

    def __enter__(self) -> PhantomSimulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _clean(text: str) -> str:
    """Make an error text safe to echo in a reply body (printable ASCII, no '*')."""
    s = "".join(c if 0x20 <= ord(c) < 0x7F and c != "*" else "?" for c in text)
    return s[: proto.MAX_LINE_BYTES - 16]
