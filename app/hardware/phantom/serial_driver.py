"""The driver for phantoms speaking the trackqa line protocol (docs/serial-protocol.md).

Ports open with ``serial.serial_for_url``, so ``/dev/ttyUSB0``, ``socket://host:port``,
``loop://`` and a pty path all work. Every command is one request/reply transaction under a
lock (``stop()`` may come from another thread); a reply lost in time or with a bad checksum
is retried, since every command is idempotent. Limits are checked with the inverse
kinematics before a single byte goes out.
"""

from __future__ import annotations

import contextlib
import sys
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import serial
from numpy.typing import ArrayLike, NDArray

from app.core.clock import Clock, RealClock
from app.core.kinematics import (
    KinematicsError,
    PhantomGeometry,
    check_reachable,
    forward_kinematics,
    inverse_kinematics,
)
from app.hardware.phantom import protocol as proto
from app.hardware.phantom.base import (
    KinematicLimitError,
    PhantomDisconnected,
    PhantomError,
    PhantomFault,
    PhantomLimitError,
    PhantomStatus,
    PhantomTimeout,
)

if TYPE_CHECKING:
    from app.hardware.phantom.simulator import PhantomSimulator


# What a lost port raises. On a pty, pyserial's flush() lets termios.error through, which is
# not an OSError.
if sys.platform != "win32":
    import termios

    _PORT_ERRORS: tuple[type[BaseException], ...] = (
        serial.SerialException,
        OSError,
        termios.error,
    )
else:  # pragma: no cover - no termios on Windows
    _PORT_ERRORS = (serial.SerialException, OSError)


class SerialPhantom:
    """A :class:`~app.hardware.phantom.base.Phantom` behind a serial line.

    ``port`` is a URL for ``serial.serial_for_url`` or an already open port object.
    ``reply_timeout_s`` is real time per reply; ``wait_settled`` and its polling run on
    ``clock``, so a simulated clock makes a protocol run in seconds.
    """

    #: the in-process simulator behind a ``sim://`` phantom, else None
    simulator: PhantomSimulator | None = None
    #: called once by ``close()`` (``open_phantom`` uses it to shut its simulator down)
    on_close: Callable[[], None] | None = None

    def __init__(
        self,
        port: str | serial.SerialBase,
        geometry: PhantomGeometry | None = None,
        *,
        clock: Clock | None = None,
        baudrate: int = 115200,
        reply_timeout_s: float = 0.5,
        retries: int = 3,
        settle_tolerance_mm: float = 0.1,
        poll_interval_s: float = 0.05,
    ) -> None:
        self.geometry = geometry or PhantomGeometry()
        self.clock: Clock = clock or RealClock()
        self.reply_timeout_s = reply_timeout_s
        self.retries = retries
        self.settle_tolerance_mm = settle_tolerance_mm
        self.poll_interval_s = poll_interval_s
        self._lock = threading.RLock()
        #: counts of retried transactions, by cause (for diagnostics and tests)
        self.retry_counts = {"timeout": 0, "checksum": 0}
        self._target_L: NDArray[np.float64] = self.geometry.home_lengths_mm()
        self._target_pose: NDArray[np.float64] = np.zeros(6)
        self._last_pose: NDArray[np.float64] = np.zeros(6)
        if isinstance(port, str):
            try:
                self._port = serial.serial_for_url(
                    port, baudrate=baudrate, timeout=reply_timeout_s, write_timeout=2.0
                )
            except (serial.SerialException, OSError, ValueError) as exc:
                raise PhantomDisconnected(f"cannot open phantom port {port!r}: {exc}") from None
            self.url = port
        else:
            self._port = port
            self._port.timeout = reply_timeout_s
            self.url = getattr(port, "port", None) or "<port>"

    # -- transactions ------------------------------------------------------------------
    def _transact(self, body: str) -> proto.Reply:
        """Send one command and return its parsed reply, retrying lost or noisy replies."""
        line = proto.encode_line(body)
        last = ""
        with self._lock:
            for attempt in range(self.retries + 1):
                try:
                    self._port.reset_input_buffer()  # drop a late reply to an earlier try
                    self._port.write(line)
                    self._port.flush()
                    raw = self._port.read_until(b"\n", proto.MAX_LINE_BYTES + 1)
                except _PORT_ERRORS as exc:
                    raise PhantomDisconnected(f"phantom port {self.url} lost: {exc}") from None
                if not raw:
                    last = "timeout"
                elif not raw.endswith(b"\n") and len(raw) <= proto.MAX_LINE_BYTES:
                    last = "timeout"  # a partial line, then silence
                else:
                    try:
                        reply = proto.parse_reply(proto.decode_line(raw))
                    except proto.ChecksumError:
                        last = "checksum"
                    else:
                        if isinstance(reply, proto.ErrorReply) and reply.code == 1:
                            last = "checksum"  # the phantom got our line garbled
                        else:
                            return reply
                if attempt < self.retries:
                    self.retry_counts[last] += 1
            cmd = body.split(" ")[0]
            if last == "timeout":
                raise PhantomTimeout(
                    f"phantom did not answer {cmd} within {self.reply_timeout_s:g} s "
                    f"({self.retries + 1} tries)"
                )
            raise proto.ProtocolError(
                f"phantom replies to {cmd} failed their checksum {self.retries + 1} times"
            )

    def _expect(self, body: str, kind: type) -> proto.Reply:
        reply = self._transact(body)
        if isinstance(reply, proto.ErrorReply):
            cmd = body.split(" ")[0]
            if reply.code == 4:
                raise PhantomFault(
                    self._fault_code_now(), f"phantom refused {cmd}: {reply.message}"
                )
            if reply.code == 3:
                raise PhantomLimitError(f"phantom refused {cmd}: {reply.message}")
            raise PhantomError(f"phantom refused {cmd}: error {reply.code} {reply.message}")
        if not isinstance(reply, kind):
            raise proto.ProtocolError(
                f"unexpected reply to {body.split(' ')[0]}: {type(reply).__name__}"
            )
        return reply

    def _fault_code_now(self) -> int:
        try:
            st = self.status()
        except PhantomError:
            return 0
        return st.fault_code

    # -- the Phantom interface ---------------------------------------------------------
    def identify(self) -> str:
        reply = self._expect("ID", proto.IdentReply)
        assert isinstance(reply, proto.IdentReply)
        return reply.text

    def check_reachable(
        self, poses6: ArrayLike, pose_ids: tuple[str, ...] | list[str] | None = None
    ) -> None:
        try:
            check_reachable(self.geometry, poses6, pose_ids)
        except KinematicLimitError as exc:
            raise PhantomLimitError.wrap(exc) from None

    def move_to(self, pose6: ArrayLike) -> None:
        pose = np.asarray(pose6, dtype=float).reshape(6)
        self.check_reachable(pose[None])  # raises before any byte is sent
        L = inverse_kinematics(self.geometry, pose)
        self._expect(proto.format_command("MOVE", L), proto.Ack)
        self._target_L, self._target_pose = L, pose

    def status(self) -> PhantomStatus:
        reply = self._expect("STATUS", proto.StatusReply)
        assert isinstance(reply, proto.StatusReply)
        return PhantomStatus(reply.state, reply.fault_code)

    def read_lengths(self) -> NDArray[np.float64]:
        """The encoder read-back of the six strut lengths, mm."""
        reply = self._expect("READ", proto.PositionReply)
        assert isinstance(reply, proto.PositionReply)
        return reply.lengths_mm

    def achieved_pose(self) -> NDArray[np.float64]:
        L = self.read_lengths()
        try:
            pose = forward_kinematics(self.geometry, L, initial=self._last_pose)
        except KinematicsError as exc:
            raise PhantomError(f"encoder read-back {np.round(L, 4)} has no pose: {exc}") from None
        self._last_pose = pose
        return pose

    def wait_settled(self, timeout_s: float) -> NDArray[np.float64]:
        """Wait for status idle with every strut within tolerance; return the achieved pose."""
        deadline = self.clock.now() + timeout_s
        while True:
            st = self.status()
            if st.fault:
                raise PhantomFault(st.fault_code)
            if st.idle:
                L = self.read_lengths()
                off = np.abs(L - self._target_L)
                if np.max(off) <= self.settle_tolerance_mm:
                    pose = forward_kinematics(self.geometry, L, initial=self._target_pose)
                    self._last_pose = pose
                    return pose
                s = int(np.argmax(off))
                if self.clock.now() >= deadline:
                    raise PhantomError(
                        f"phantom idle but strut {s + 1} is {off[s]:.3f} mm from its target "
                        f"(tolerance {self.settle_tolerance_mm:g} mm)"
                    )
            elif self.clock.now() >= deadline:
                raise PhantomTimeout(f"phantom still moving after {timeout_s:g} s")
            self.clock.sleep(self.poll_interval_s)

    def home(self) -> None:
        self._expect("HOME", proto.Ack)
        self._target_L, self._target_pose = self.geometry.home_lengths_mm(), np.zeros(6)

    def stop(self) -> None:
        self._expect("STOP", proto.Ack)

    def reset(self) -> None:
        self._expect("RESET", proto.Ack)

    def close(self) -> None:
        # best effort: a hung-up pty raises termios.error, which is no OSError
        with contextlib.suppress(Exception):
            self._port.close()
        if self.on_close is not None:
            self.on_close()
            self.on_close = None

    def __enter__(self) -> SerialPhantom:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
