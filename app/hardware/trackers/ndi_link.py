"""The child process that talks to an NDI tracker through ``ndicapi`` (``ndicapy``).

``ndicapy`` holds the GIL for the whole of every call, including the wait for a reply, and
on TCP it waits for ever (it sets no receive timeout). In the service's process that
would freeze every thread, the phantom's stop included, for as long as a tracker stays
silent. So the ``ndi://`` source (``ndi.py``) runs this module as a child process: a
tracker that stops answering blocks only the child, which the parent kills.

Protocol with the parent. The parent writes one JSON line of settings to stdin and
closes stdin to stop (the child then sends ``TSTOP`` and exits). The child writes
messages to stdout, each a type byte and a little-endian uint32 payload length:

* ``R`` (JSON): ready, with the ``VER`` text and the port handles;
* ``F``: one poll's frame of the selected tool (:data:`FRAME`);
* ``W`` (JSON): something the parent counts (a reply with a bad CRC);
* ``E`` (JSON): an error with its ``kind`` and message, then the child exits.

The child imports only the standard library and ``ndicapy``, so it starts in tens of ms.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import re
import select
import signal
import socket
import struct
import sys
import time
from typing import Any

#: receive time (monotonic s), handle status, 3 spare bytes, port status, frame number,
#: q0 qx qy qz, x y z (mm), RMS error (mm)
FRAME = struct.Struct("<dB3xII8f")
HEAD = struct.Struct("<cI")
MAX_MESSAGE_BYTES = 1 << 16
#: A frame period below which polls are not paced by sleeping.
MIN_SLEEP_PERIOD_S = 0.004
#: The pause between two polls, as a share of the camera's frame period.
POLL_FRACTION = 0.1

#: error kinds the parent turns into words
KINDS = ("connect", "busy", "no_answer", "rom", "protocol", "closed", "internal")


class LinkError(Exception):
    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def _send(out: Any, kind: bytes, payload: bytes) -> None:
    out.write(HEAD.pack(kind, len(payload)) + payload)
    out.flush()


def _send_json(out: Any, kind: bytes, data: dict[str, Any]) -> None:
    _send(out, kind, json.dumps(data).encode("utf-8"))


def _error_text(ndicapy: Any, code: int) -> str:
    return f"{ndicapy.ndiErrorString(code)} (error {code:#04x})"


class Link:
    def __init__(self, cfg: dict[str, Any]) -> None:
        import ndicapy

        self.nd = ndicapy
        self.cfg = cfg
        self.dev: Any = None
        self.lock_fd: int | None = None
        self.where = cfg.get("where", "the tracker")

    def send(self, text: str | None) -> tuple[Any, int]:
        """``ndiCommand`` and its error code (ndicapy raises some errors as OSError)."""
        try:
            reply = self.nd.ndiCommand(self.dev, text)
        except OSError as exc:
            m = re.search(r"0x([0-9A-Fa-f]{1,4})", str(exc))
            return None, int(m.group(1), 16) if m else self.nd.NDI_READ_ERROR
        return reply, int(self.nd.ndiGetError(self.dev))

    def command(self, text: str, what: str) -> str:
        reply, err = self.send(text)
        if err != self.nd.NDI_OKAY:
            raise self._failure(err, what)
        return str(reply or "")

    def _failure(self, err: int, what: str) -> LinkError:
        nd = self.nd
        if err in (nd.NDI_READ_ERROR, nd.NDI_WRITE_ERROR):
            if what == "INIT":
                return LinkError(
                    "busy",
                    f"{self.where} closed the connection before answering INIT: another "
                    "client (NDI Track, a second trackqa) may hold it; the camera serves one "
                    "client at a time",
                )
            return LinkError("closed", f"{self.where} closed the connection during {what}")
        if err == nd.NDI_TIMEOUT:
            return LinkError("no_answer", f"{self.where} did not answer {what}")
        if err == nd.NDI_BAD_CRC:
            return LinkError("protocol", f"{self.where} answered {what} with a bad CRC")
        return LinkError("protocol", f"{self.where} refused {what}: {_error_text(nd, err)}")

    # -- opening -----------------------------------------------------------------------
    def open(self) -> None:
        cfg = self.cfg
        if cfg["transport"] == "tcp":
            host, port = cfg["host"], int(cfg["port"])
            try:  # a TCP connect to the tracker's own port, instead of a shell ping
                socket.create_connection((host, port), timeout=float(cfg["connect_s"])).close()
            except ConnectionRefusedError:
                raise LinkError(
                    "connect", f"{self.where} refused the connection (is the port right?)"
                ) from None
            except TimeoutError:
                raise LinkError("connect", f"{self.where} did not accept a connection") from None
            except OSError as exc:
                raise LinkError("connect", f"cannot reach {self.where}: {exc}") from None
            self.dev = self.nd.ndiOpenNetwork(host, port)
            if not self.dev:
                raise LinkError("connect", f"ndicapi could not connect to {self.where}")
            self.command("INIT:", "INIT")
        else:
            device = cfg["device"]
            try:
                fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            except OSError as exc:
                raise LinkError("connect", f"cannot open {device}: {exc.strerror}") from None
            try:  # the lock pyserial's exclusive=True takes: one program per port
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                raise LinkError(
                    "busy", f"{device} is in use by another program (it holds the port's lock)"
                ) from None
            self.lock_fd = fd
            self.dev = self.nd.ndiOpen(device)
            if not self.dev:
                raise LinkError("connect", f"ndicapi could not open {device}")
            try:
                self.command("INIT:", "INIT")
            except LinkError as exc:
                if exc.kind != "no_answer":
                    raise
                # a camera left at another baud rate: a serial break resets it to 9600
                if self.send(None)[1] != self.nd.NDI_OKAY:
                    raise LinkError(
                        "no_answer",
                        f"nothing answered INIT on {device}, nor a serial break: is the "
                        "camera on and connected?",
                    ) from None
                self.command("INIT:", "INIT")
            self.command(f"COMM:{self.cfg.get('comm', '50000')}", "COMM")

    def load_tools(self) -> list[int]:
        handles = []
        for k, rom_hex in enumerate(self.cfg["roms"], 1):
            name = self.cfg["rom_names"][k - 1]
            reply = self.command("PHRQ:*********1****", "PHRQ")
            try:
                handle = int(reply[:2], 16)
            except ValueError:
                raise LinkError("protocol", f"PHRQ answered {reply[:20]!r}") from None
            rom = bytes.fromhex(rom_hex).ljust(1024, b"\0")
            for addr in range(0, 1024, 64):
                chunk = rom[addr : addr + 64].hex().upper()
                self.command(f"PVWR:{handle:02X}{addr:04X}{chunk}", "PVWR")
            try:
                self.command(f"PINIT:{handle:02X}", "PINIT")
            except LinkError as exc:
                raise LinkError(
                    "rom",
                    f"{self.where} refused the tool definition {name} (port handle "
                    f"{handle:02X}): {exc}. Is it the SROM (.rom) file of this tool?",
                ) from None
            self.command(f"PENA:{handle:02X}D", "PENA")
            handles.append(handle)
        return handles

    # -- tracking ----------------------------------------------------------------------
    def run(self, out: Any) -> None:
        self.open()
        version = self.command("VER:4", "VER")
        handles = self.load_tools()
        self.command("TSTART:", "TSTART")
        handle = handles[int(self.cfg["tool_index"])]
        _send_json(out, b"R", {"version": version, "handles": handles, "handle": handle})
        cmd = f"{self.cfg['reply']}:{self.cfg['option']}"
        c_handle = bytes([handle])
        bx = self.cfg["reply"] == "BX"
        get_transform = self.nd.ndiGetBXTransform if bx else self.nd.ndiGetTXTransform
        get_port = self.nd.ndiGetBXPortStatus if bx else self.nd.ndiGetTXPortStatus
        get_frame = self.nd.ndiGetBXFrame if bx else self.nd.ndiGetTXFrame
        period_s = float(self.cfg["period_s"])
        nan8: tuple[float, ...] = (math.nan,) * 8
        last = -1
        stdin = sys.stdin.fileno()
        while True:
            if select.select([stdin], [], [], 0)[0] and not os.read(stdin, 4096):
                with contextlib.suppress(Exception):
                    self.nd.ndiCommand(self.dev, "TSTOP:")
                return
            _, err = self.send(cmd)
            t = time.monotonic()
            if err == self.nd.NDI_BAD_CRC:
                _send_json(out, b"W", {"kind": "bad_crc"})
                continue
            if err != self.nd.NDI_OKAY:
                raise self._failure(err, cmd)
            xf = get_transform(self.dev, c_handle)
            frame = int(get_frame(self.dev, c_handle)) & 0xFFFFFFFF
            if isinstance(xf, str):
                status, values = (2 if xf == "MISSING" else 4), nan8
            else:
                status, values = 1, tuple(float(v) for v in xf)
            # ndicapi sign-extends each byte of a BX port status: with bit 0x80 set the
            # upper bytes read as ones. The bits trackqa reads are in the low byte.
            port = int(get_port(self.dev, c_handle)) & 0xFFFFFFFF
            if frame != last:
                _send(out, b"F", FRAME.pack(t, status, port, frame, *values))
                last = frame
            # a tenth of a frame between polls, so that a reply late by most of a frame
            # still leaves time to fetch the next; a faster clock than the OS's sleep
            # granularity polls back to back
            if period_s > MIN_SLEEP_PERIOD_S:
                time.sleep(period_s * POLL_FRACTION)

    def close(self) -> None:
        if self.dev is not None:
            with contextlib.suppress(Exception):
                if self.cfg["transport"] == "tcp":
                    self.nd.ndiCloseNetwork(self.dev)
                else:
                    self.nd.ndiClose(self.dev)
            self.dev = None
        if self.lock_fd is not None:
            os.close(self.lock_fd)
            self.lock_fd = None


def _die_with_parent() -> None:
    """On Linux, be killed when the parent dies, even while ndicapy waits in a recv()."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
            if os.getppid() == 1:  # the parent died before the call
                os._exit(1)


def main() -> int:
    _die_with_parent()
    out = sys.stdout.buffer
    line = sys.stdin.buffer.readline(MAX_MESSAGE_BYTES)
    try:
        cfg = json.loads(line)
        link = Link(cfg)
    except Exception as exc:  # a parent bug, said as such
        _send_json(out, b"E", {"kind": "internal", "message": f"bad settings: {exc}"})
        return 2
    try:
        link.run(out)
        return 0
    except LinkError as exc:
        _send_json(out, b"E", {"kind": exc.kind, "message": str(exc)})
        return 1
    except BrokenPipeError:
        return 1
    except Exception as exc:
        with contextlib.suppress(Exception):
            _send_json(out, b"E", {"kind": "internal", "message": f"{type(exc).__name__}: {exc}"})
        return 2
    finally:
        link.close()


if __name__ == "__main__":
    sys.exit(main())
