"""The phantom's ASCII line protocol (docs/serial-protocol.md): framing, checksums, parsing.

Every line is ``BODY*XX\\n`` where ``XX`` is the XOR of the body's bytes in upper-case hex.
Parsing is strict on both sides: anything that is not exactly one of the documented
messages raises :class:`ProtocolError` with a one-line reason, so a hostile or noisy line
can never turn into a wrong strut length.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from app.hardware.phantom.base import PhantomError

#: Longest line either side accepts, terminator included.
MAX_LINE_BYTES = 128
#: Lengths on the wire: mm with up to four decimals (0.1 µm), below 10 m.
MAX_WIRE_LENGTH_MM = 9999.9999

COMMANDS = ("ID", "MOVE", "STATUS", "READ", "HOME", "STOP", "RESET")
#: ``ERR <code>`` replies.
ERROR_CODES: dict[int, str] = {
    1: "checksum mismatch",
    2: "malformed command",
    3: "out of range",
    4: "latched: stopped or faulted, send RESET",
    5: "line too long",
}

#: Longest excerpt of a received line quoted in an error: enough to recognise a protocol
#: word, too short to relay another service's banner (an HTTP reply, an SSH greeting).
EXCERPT_CHARS = 16
#: ``ERR`` replies passed their checksum: their reason text may be quoted a little longer.
MAX_QUOTED_MESSAGE = 60

_BODY_RE = re.compile(r"[\x20-\x7e]{1," + str(MAX_LINE_BYTES - 4) + "}")
_NUMBER_RE = re.compile(r"[+-]?\d{1,4}(?:\.\d{1,6})?")
_INT_RE = re.compile(r"\d{1,3}")


def excerpt(data: bytes | str, limit: int = EXCERPT_CHARS) -> str:
    """A short, printable, quoted excerpt of what the other end sent, for error messages.

    Non-printable characters become ``?`` and anything past ``limit`` characters is cut
    (marked ``...``), so a failure reason never relays a remote reply at length.
    """
    text = data.decode("ascii", "replace") if isinstance(data, bytes) else data
    cut = len(text) > limit
    shown = "".join(c if " " <= c <= "~" and c not in "'\\" else "?" for c in text[:limit])
    return f"'{shown}...'" if cut else f"'{shown}'"


class ProtocolError(PhantomError):
    """A line that does not follow the protocol."""


class ChecksumError(ProtocolError):
    """A line whose checksum does not match its body (line noise: worth a retry)."""


def checksum(body: str) -> str:
    x = 0
    for b in body.encode("ascii"):
        x ^= b
    return f"{x:02X}"


def encode_line(body: str) -> bytes:
    if not _BODY_RE.fullmatch(body) or "*" in body:
        raise ProtocolError(f"cannot send {body!r}: bodies are printable ASCII without '*'")
    return f"{body}*{checksum(body)}\n".encode("ascii")


def decode_line(raw: bytes) -> str:
    """The body of one received line; raises on truncation, bad bytes or a bad checksum."""
    if len(raw) > MAX_LINE_BYTES:
        raise ProtocolError(f"line too long ({len(raw)} bytes, at most {MAX_LINE_BYTES})")
    if not raw.endswith(b"\n"):
        raise ProtocolError(f"truncated line {excerpt(raw)}: no newline")
    line = raw[:-1]
    if line.endswith(b"\r"):
        line = line[:-1]
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        raise ProtocolError(f"non-ASCII bytes in line {excerpt(raw)}") from None
    body, sep, cs = text.rpartition("*")
    if not sep or len(cs) != 2 or not re.fullmatch(r"[0-9A-Fa-f]{2}", cs):
        raise ProtocolError(
            f"line {excerpt(text)} has no checksum suffix (a star and two hex digits)"
        )
    if not _BODY_RE.fullmatch(body) or "*" in body:
        raise ProtocolError(f"line {excerpt(text)}: body must be printable ASCII without '*'")
    if checksum(body) != cs.upper():
        raise ChecksumError(f"checksum mismatch in {excerpt(text)}: expected {checksum(body)}")
    return body


def format_lengths(lengths_mm: NDArray[np.float64]) -> str:
    v = np.asarray(lengths_mm, dtype=float).reshape(-1)
    if v.shape != (6,) or not np.all(np.isfinite(v)) or np.any(np.abs(v) > MAX_WIRE_LENGTH_MM):
        raise ProtocolError(f"cannot send strut lengths {v!r}: need six finite values < 10 m")
    return " ".join(f"{x:.4f}" for x in v)


def parse_lengths(fields: list[str], what: str) -> NDArray[np.float64]:
    """Six strut lengths from text fields; rejects nan, inf, exponents and junk."""
    if len(fields) != 6:
        raise ProtocolError(f"{what}: expected 6 strut lengths, got {len(fields)}")
    for i, f in enumerate(fields):
        if not _NUMBER_RE.fullmatch(f):
            raise ProtocolError(f"{what}: strut {i + 1} length {f[:20]!r} is not a number")
    v = np.array([float(f) for f in fields])
    if np.any(v <= 0):
        i = int(np.flatnonzero(v <= 0)[0])
        raise ProtocolError(f"{what}: strut {i + 1} length {fields[i]} must be positive")
    return v


# -- replies (phantom → host) ---------------------------------------------------------------
@dataclass(frozen=True)
class Ack:
    command: str


@dataclass(frozen=True)
class StatusReply:
    state: str  # idle | moving | fault
    fault_code: int = 0


@dataclass(frozen=True)
class PositionReply:
    lengths_mm: NDArray[np.float64]


@dataclass(frozen=True)
class IdentReply:
    text: str


@dataclass(frozen=True)
class ErrorReply:
    code: int
    message: str


Reply = Ack | StatusReply | PositionReply | IdentReply | ErrorReply


def parse_reply(body: str) -> Reply:
    """Parse one reply body strictly."""
    word, _, rest = body.partition(" ")
    fields = rest.split(" ") if rest else []
    if word == "ACK":
        if len(fields) != 1 or fields[0] not in ("MOVE", "HOME", "STOP", "RESET"):
            raise ProtocolError(f"malformed ACK reply {excerpt(body)}")
        return Ack(fields[0])
    if word == "STATUS":
        if fields == ["IDLE"]:
            return StatusReply("idle")
        if fields == ["MOVING"]:
            return StatusReply("moving")
        if len(fields) == 2 and fields[0] == "FAULT" and _INT_RE.fullmatch(fields[1]):
            code = int(fields[1])
            if code >= 1:
                return StatusReply("fault", code)
        raise ProtocolError(f"malformed STATUS reply {excerpt(body)}")
    if word == "POS":
        return PositionReply(parse_lengths(fields, "POS reply"))
    if word == "ID":
        if not rest.strip():
            raise ProtocolError("empty ID reply")
        return IdentReply(rest[:MAX_QUOTED_MESSAGE])
    if word == "ERR":
        if not fields or not _INT_RE.fullmatch(fields[0]):
            raise ProtocolError(f"malformed ERR reply {excerpt(body)}")
        return ErrorReply(int(fields[0]), " ".join(fields[1:])[:MAX_QUOTED_MESSAGE])
    raise ProtocolError(f"unknown reply {excerpt(body)}")


# -- commands (host → phantom) --------------------------------------------------------------
@dataclass(frozen=True)
class Command:
    name: str
    lengths_mm: NDArray[np.float64] | None = None


def format_command(name: str, lengths_mm: NDArray[np.float64] | None = None) -> str:
    if name not in COMMANDS:
        raise ProtocolError(f"unknown command {name!r}")
    if name == "MOVE":
        if lengths_mm is None:
            raise ProtocolError("MOVE needs six strut lengths")
        return f"MOVE {format_lengths(lengths_mm)}"
    return name


def parse_command(body: str) -> Command:
    word, _, rest = body.partition(" ")
    if word not in COMMANDS:
        raise ProtocolError(f"unknown command {word[:12]!r}")
    if word == "MOVE":
        return Command("MOVE", parse_lengths(rest.split(" ") if rest else [], "MOVE"))
    if rest:
        raise ProtocolError(f"{word} takes no arguments")
    return Command(word)
