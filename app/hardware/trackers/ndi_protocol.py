"""The subset of NDI's Combined API that trackqa speaks, as bytes (docs/ndi-protocol.md).

Pure functions, no I/O: the emulator (``ndi_sim.py``) answers with them, and the tests use
them as a parser independent of ``ndicapi`` (the client the ``ndi://`` source runs on).

* A command is ``NAME:PARAMS`` followed by its CRC-16/ARC as four upper-case hex digits
  and a carriage return (``INIT:E3A5\\r``), or the space form ``NAME PARAMS\\r`` with no
  CRC, as NDI's sample application sends it.
* A text reply is ``TEXT`` followed by its CRC and ``\\r`` (``OKAYA896\\r``); an error is
  ``ERRORnn`` (two hex digits) with its CRC.
* A ``BX`` reply is binary, little-endian: the start sequence ``0xA5C4``, the body length
  and a CRC of those four bytes, then the body (the handle count; per handle its number,
  its status, the quaternion, position and RMS error as float32 unless it is missing or
  disabled, the port status and the frame number as uint32; the system status as uint16)
  and the body's CRC.
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass

CR = b"\r"

#: Handle status bytes of a BX reply.
HANDLE_VALID = 0x01
HANDLE_MISSING = 0x02
HANDLE_DISABLED = 0x04
HANDLE_STATUSES = {HANDLE_VALID: "valid", HANDLE_MISSING: "missing", HANDLE_DISABLED: "disabled"}

#: Port status bits (32-bit field of BX, 8 hex digits of TX).
PORT_OCCUPIED = 0x01
PORT_INITIALIZED = 0x10
PORT_ENABLED = 0x20
PORT_OUT_OF_VOLUME = 0x40
PORT_PARTIALLY_IN_VOLUME = 0x80
#: What a tracked, enabled tool inside the volume reports.
PORT_TRACKING = PORT_OCCUPIED | PORT_INITIALIZED | PORT_ENABLED

#: Reply options of BX and TX.
OPTION_TRANSFORMS = 0x0001
OPTION_NOT_NORMALLY_REPORTED = 0x0800

#: Error codes the emulator answers (``ERRORnn``), with NDI's meaning.
ERRORS: dict[int, str] = {
    0x01: "invalid command",
    0x02: "command too long",
    0x03: "command too short",
    0x04: "invalid CRC calculated for command",
    0x07: "incorrect number of command parameters",
    0x08: "invalid port handle selected",
    0x0C: "command is invalid while in the current mode",
    0x0D: "no tool assigned to the selected port handle",
    0x0E: "selected port handle not initialized",
    0x24: "command parameter out of range",
    0x2D: "all handles have been allocated",
    0x40: "tool definition file error: the CRC failed or the file format is invalid",
}

#: The longest command line the emulator reads (a PVWR line is 144 bytes).
MAX_COMMAND_BYTES = 1024
#: Handles a BX reply may list; a reply announcing more is refused.
MAX_HANDLES = 24
ROM_BYTES = 1024
ROM_CHUNK_BYTES = 64


class NDIProtocolError(ValueError):
    """Bytes that are not what the protocol allows (the message says where and why)."""


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_TABLE = _crc_table()


def crc16(data: bytes, crc: int = 0) -> int:
    """CRC-16/ARC (polynomial 0x8005 reflected, initial value 0), as NDI devices use it.

    Appending a CRC to its data little-endian makes the CRC of the whole zero, so the CRC
    of a BX reply from its first byte equals the CRC of its body alone."""
    for b in data:
        crc = (crc >> 8) ^ _TABLE[(crc ^ b) & 0xFF]
    return crc


# --------------------------------------------------------------------------- commands


@dataclass(frozen=True)
class Command:
    name: str
    params: str
    had_crc: bool


def encode_command(name: str, params: str = "", *, crc: bool = True) -> bytes:
    """``NAME:PARAMS`` + CRC + CR, or the space form ``NAME PARAMS`` + CR."""
    if crc:
        body = f"{name}:{params}".encode("ascii")
        return body + f"{crc16(body):04X}".encode("ascii") + CR
    return f"{name} {params}".encode("ascii") + CR


_NAME_RE = re.compile(rb"[A-Z0-9]{1,16}")


def parse_command(raw: bytes) -> Command:
    """One received line (ending in CR) as a command.

    Raises ``CommandError`` with the NDI error code to answer: 0x04 for a wrong CRC, 0x01
    for a line that is not a command, 0x02 for one that is too long."""
    if len(raw) > MAX_COMMAND_BYTES:
        raise CommandError(0x02, f"command of {len(raw)} bytes")
    if not raw.endswith(CR):
        raise CommandError(0x01, "command not ended by a carriage return")
    line = raw[:-1]
    if any(b < 0x20 or b > 0x7E for b in line):
        raise CommandError(0x01, "command holds a byte that is not printable ASCII")
    m = _NAME_RE.match(line)
    if m is None:
        raise CommandError(0x01, "no command name")
    name = m.group().decode("ascii")
    rest = line[m.end() :]
    if not rest:
        return Command(name, "", had_crc=False)
    sep, body = rest[:1], rest[1:]
    if sep == b" ":
        return Command(name, body.decode("ascii"), had_crc=False)
    if sep != b":":
        raise CommandError(0x01, f"{name!r} followed by {sep!r}, not ':' or ' '")
    if len(body) < 4:
        raise CommandError(0x04, f"{name}: no CRC after ':'")
    params, given = body[:-4], body[-4:]
    expected = f"{crc16(line[:-4]):04X}".encode("ascii")
    if given != expected:
        raise CommandError(0x04, f"{name}: CRC {given!r}, expected {expected!r}")
    return Command(name, params.decode("ascii"), had_crc=True)


class CommandError(NDIProtocolError):
    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


# --------------------------------------------------------------------------- text replies


def encode_reply(text: str) -> bytes:
    """A text reply: ``TEXT`` + its CRC + CR."""
    body = text.encode("ascii")
    return body + f"{crc16(body):04X}".encode("ascii") + CR


def encode_error(code: int) -> bytes:
    return encode_reply(f"ERROR{code:02X}")


def parse_reply(raw: bytes) -> str:
    """A text reply's text, its CRC checked."""
    if not raw.endswith(CR) or len(raw) < 5:
        raise NDIProtocolError(f"reply of {len(raw)} bytes is not TEXT+CRC+CR")
    body, given = raw[:-5], raw[-5:-1]
    expected = f"{crc16(body):04X}".encode("ascii")
    if given != expected:
        raise NDIProtocolError(f"reply CRC {given!r}, expected {expected!r}")
    try:
        return body.decode("ascii")
    except UnicodeDecodeError:
        raise NDIProtocolError("reply text is not ASCII") from None


# --------------------------------------------------------------------------- tracking replies


@dataclass(frozen=True)
class HandleFrame:
    """One handle of a BX or TX reply: ``quat_wxyz``, ``position_mm`` and ``rms_mm`` are
    None when the handle is missing or disabled."""

    handle: int
    status: int
    port_status: int
    frame: int
    quat_wxyz: tuple[float, ...] | None = None
    position_mm: tuple[float, ...] | None = None
    rms_mm: float | None = None


@dataclass(frozen=True)
class TrackingReply:
    handles: tuple[HandleFrame, ...]
    system_status: int


_BX_HEADER = struct.Struct("<HHH")
_BX_POSE = struct.Struct("<8f")
_BX_TAIL = struct.Struct("<II")
BX_START = 0xA5C4


def encode_bx(handles: Sequence[HandleFrame], system_status: int = 0) -> bytes:
    """A BX reply (options 0x0001 and 0x0801 have the same layout)."""
    parts = [bytes([len(handles)])]
    for h in handles:
        parts.append(bytes([h.handle, h.status]))
        if h.status == HANDLE_DISABLED:
            continue
        if h.status == HANDLE_VALID:
            assert h.quat_wxyz is not None and h.position_mm is not None
            parts.append(_BX_POSE.pack(*h.quat_wxyz, *h.position_mm, h.rms_mm or 0.0))
        parts.append(_BX_TAIL.pack(h.port_status, h.frame & 0xFFFFFFFF))
    parts.append(struct.pack("<H", system_status))
    body = b"".join(parts)
    head = struct.pack("<HH", BX_START, len(body))
    return head + struct.pack("<H", crc16(head)) + body + struct.pack("<H", crc16(body))


def bx_length(head: bytes) -> int:
    """The total length of a BX reply from its first six bytes (its header checked)."""
    if len(head) < _BX_HEADER.size:
        raise NDIProtocolError(f"BX header of {len(head)} bytes, expected 6")
    start, n, crc = _BX_HEADER.unpack_from(head)
    if start != BX_START:
        raise NDIProtocolError(f"BX start sequence {start:#06x}, expected {BX_START:#06x}")
    if crc != crc16(head[:4]):
        raise NDIProtocolError(f"BX header CRC {crc:#06x}, expected {crc16(head[:4]):#06x}")
    return _BX_HEADER.size + n + 2


def parse_bx(data: bytes) -> TrackingReply:
    """A whole BX reply, every length and both CRCs checked."""
    total = bx_length(data)
    if len(data) != total:
        raise NDIProtocolError(f"BX reply of {len(data)} bytes, its header says {total}")
    body = data[_BX_HEADER.size : -2]
    (crc,) = struct.unpack_from("<H", data, total - 2)
    if crc != crc16(body):
        raise NDIProtocolError(f"BX body CRC {crc:#06x}, expected {crc16(body):#06x}")
    if not body:
        raise NDIProtocolError("BX body is empty")
    count, i = body[0], 1
    if count > MAX_HANDLES:
        raise NDIProtocolError(f"BX reply lists {count} handles, more than {MAX_HANDLES}")
    out: list[HandleFrame] = []

    def need(k: int, what: str) -> None:
        if i + k > len(body) - 2:
            raise NDIProtocolError(f"BX body ends inside {what} (handle {len(out) + 1})")

    for _ in range(count):
        need(2, "a handle's number and status")
        handle, status = body[i], body[i + 1]
        i += 2
        if status not in HANDLE_STATUSES:
            raise NDIProtocolError(f"BX handle {handle:#04x} has status {status:#04x}")
        if status == HANDLE_DISABLED:
            out.append(HandleFrame(handle, status, 0, 0))
            continue
        quat = pos = rms = None
        if status == HANDLE_VALID:
            need(_BX_POSE.size, "a transform")
            v = _BX_POSE.unpack_from(body, i)
            i += _BX_POSE.size
            quat, pos, rms = (v[0], v[1], v[2], v[3]), (v[4], v[5], v[6]), v[7]
        need(_BX_TAIL.size, "the port status and frame number")
        port, frame = _BX_TAIL.unpack_from(body, i)
        i += _BX_TAIL.size
        out.append(HandleFrame(handle, status, port, frame, quat, pos, rms))
    if i != len(body) - 2:
        raise NDIProtocolError(f"BX body has {len(body) - 2 - i} bytes after the last handle")
    (system,) = struct.unpack_from("<H", body, i)
    return TrackingReply(tuple(out), system)


def _fixed(value: float, digits: int, decimals: int) -> str:
    """A TX number: sign and ``digits`` digits with ``decimals`` implied decimals."""
    scaled = round(value * 10**decimals)
    limit = 10**digits - 1
    if not math.isfinite(value) or abs(scaled) > limit:
        raise NDIProtocolError(f"{value!r} does not fit a TX field of {digits} digits")
    return f"{'-' if scaled < 0 else '+'}{abs(scaled):0{digits}d}"


def encode_tx_text(handles: Sequence[HandleFrame], system_status: int = 0) -> str:
    """A TX reply's text (option 0x0001): one line per handle, then the system status."""
    lines = [f"{len(handles):02X}"]
    for h in handles:
        head = f"{h.handle:02X}"
        if h.status == HANDLE_VALID:
            assert h.quat_wxyz is not None and h.position_mm is not None
            pose = "".join(_fixed(q, 5, 4) for q in h.quat_wxyz)
            pose += "".join(_fixed(p, 6, 2) for p in h.position_mm)
            pose += _fixed(h.rms_mm or 0.0, 5, 4)
        else:
            pose = "MISSING" if h.status == HANDLE_MISSING else "DISABLED"
        lines.append(f"{head}{pose}{h.port_status:08X}{h.frame & 0xFFFFFFFF:08X}")
    return lines[0] + "".join(f"{line}\n" for line in lines[1:]) + f"{system_status:04X}"


_TX_NUM = re.compile(r"[+-]\d+")


def parse_tx_text(text: str) -> TrackingReply:
    """The text of a TX reply (option 0x0001), every field checked."""
    if len(text) < 6:
        raise NDIProtocolError(f"TX reply of {len(text)} characters")
    try:
        count = int(text[:2], 16)
    except ValueError:
        raise NDIProtocolError(f"TX handle count {text[:2]!r} is not hex") from None
    lines = text[2:].split("\n")
    if len(lines) != count + 1:
        raise NDIProtocolError(f"TX reply has {len(lines) - 1} handle lines, says {count}")
    out: list[HandleFrame] = []
    for k, line in enumerate(lines[:-1], 1):
        try:
            handle = int(line[:2], 16)
            rest = line[2:]
            if rest.startswith(("MISSING", "DISABLED")):
                word = "MISSING" if rest.startswith("MISSING") else "DISABLED"
                tail = rest[len(word) :]
                status = HANDLE_MISSING if word == "MISSING" else HANDLE_DISABLED
                quat = pos = rms = None
            else:
                fields = [rest[0:6], rest[6:12], rest[12:18], rest[18:24]]
                fields += [rest[24:31], rest[31:38], rest[38:45], rest[45:51]]
                if not all(_TX_NUM.fullmatch(f) for f in fields):
                    raise ValueError("a number is malformed")
                v = [int(f) for f in fields]
                quat = (v[0] / 1e4, v[1] / 1e4, v[2] / 1e4, v[3] / 1e4)
                pos = (v[4] / 100, v[5] / 100, v[6] / 100)
                rms, tail, status = v[7] / 1e4, rest[51:], HANDLE_VALID
            if len(tail) != 16:
                raise ValueError(f"{len(tail)} characters of port status and frame, not 16")
            port, frame = int(tail[:8], 16), int(tail[8:], 16)
        except (ValueError, IndexError) as exc:
            raise NDIProtocolError(f"TX handle line {k}: {exc}") from None
        out.append(HandleFrame(handle, status, port, frame, quat, pos, rms))
    try:
        system = int(lines[-1], 16)
    except ValueError:
        raise NDIProtocolError(f"TX system status {lines[-1]!r} is not hex") from None
    return TrackingReply(tuple(out), system)
