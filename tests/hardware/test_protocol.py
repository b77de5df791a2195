"""The line codec, strictly: framing, checksums, and every malformed or hostile reply."""

from __future__ import annotations

import functools
import socket
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from app.hardware.phantom import PhantomError, PhantomTimeout, SerialPhantom
from app.hardware.phantom import protocol as proto


def xor_hex(body: bytes) -> str:
    return f"{functools.reduce(lambda a, b: a ^ b, body, 0):02X}"


def line(body: str, cs: str | None = None) -> bytes:
    return f"{body}*{cs if cs is not None else xor_hex(body.encode())}\n".encode()


def test_checksum_is_the_xor_of_the_body() -> None:
    for body in ("ID", "STATUS", "MOVE 197.3843 197.3843 197.3843 197.3843 197.3843 197.3843"):
        assert proto.checksum(body) == xor_hex(body.encode())
        assert proto.encode_line(body) == line(body)
    assert proto.checksum("STATUS") == "14"  # as in docs/serial-protocol.md


def test_round_trip_of_every_reply() -> None:
    L = np.array([197.1, 198.25, 199.333, 200.4444, 201.5, 202.0])
    assert proto.parse_reply(proto.decode_line(proto.encode_line("ACK MOVE"))) == proto.Ack("MOVE")
    assert proto.parse_reply("STATUS IDLE") == proto.StatusReply("idle")
    assert proto.parse_reply("STATUS MOVING") == proto.StatusReply("moving")
    assert proto.parse_reply("STATUS FAULT 3") == proto.StatusReply("fault", 3)
    assert proto.parse_reply("ERR 3 strut 2 too long") == proto.ErrorReply(3, "strut 2 too long")
    assert proto.parse_reply("ID acme hexapod") == proto.IdentReply("acme hexapod")
    pos = proto.parse_reply(proto.decode_line(proto.encode_line("POS " + proto.format_lengths(L))))
    assert isinstance(pos, proto.PositionReply)
    np.testing.assert_array_equal(pos.lengths_mm, L)


def test_decode_accepts_crlf_and_lower_case_checksum() -> None:
    assert proto.decode_line(line("STATUS IDLE").replace(b"\n", b"\r\n")) == "STATUS IDLE"
    assert proto.decode_line(b"ACK MOVE*" + xor_hex(b"ACK MOVE").lower().encode() + b"\n")


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (b"STATUS IDLE*30", "truncated"),
        (b"STATUS IDLE\n", "has no checksum suffix"),
        (b"STATUS IDLE*3\n", "has no checksum suffix"),
        (b"STATUS IDLE*ZZ\n", "has no checksum suffix"),
        (b"STATUS IDLE*31\n", "checksum mismatch"),
        (b"STATUS \xff*00\n", "non-ASCII"),
        (b"STA\tTUS*00\n", "printable ASCII"),
        (b"*00\n", "printable ASCII"),
        (b"A" * 200 + b"*00\n", "too long"),
    ],
)
def test_decode_rejects_bad_lines(raw: bytes, message: str) -> None:
    with pytest.raises(proto.ProtocolError, match=message):
        proto.decode_line(raw)


def test_checksum_error_is_its_own_type() -> None:
    with pytest.raises(proto.ChecksumError):
        proto.decode_line(b"ACK MOVE*00\n")


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("POS 1 2 3 4 5", "expected 6 strut lengths, got 5"),
        ("POS 1 2 3 4 5 6 7", "got 7"),
        ("POS 1 2 3 nan 5 6", "strut 4 length 'nan' is not a number"),
        ("POS 1 2 3 inf 5 6", "strut 4 length 'inf'"),
        ("POS 1 2 3 4 1e3 6", "strut 5 length '1e3'"),
        ("POS 1 2 3 4 5 12345.0", "strut 6 length '12345.0'"),
        ("POS 1 2 3 4 5 -6", "strut 6 length -6 must be positive"),
        ("POS 1 2 3 4 5 0x10", "strut 6"),
        ("POS 1  2 3 4 5 6", "expected 6 strut lengths, got 7"),
        ("STATUS BUSY", "malformed STATUS"),
        ("STATUS FAULT", "malformed STATUS"),
        ("STATUS FAULT x", "malformed STATUS"),
        ("STATUS FAULT 0", "malformed STATUS"),
        ("STATUS FAULT 12345", "malformed STATUS"),
        ("ACK", "malformed ACK"),
        ("ACK LAUNCH", "malformed ACK"),
        ("ERR", "malformed ERR"),
        ("ERR x boom", "malformed ERR"),
        ("ID ", "empty ID"),
        ("HELLO", "unknown reply"),
        ("'; DROP TABLE sessions; --", "unknown reply"),
    ],
)
def test_parse_reply_rejects_malformed_and_hostile(body: str, message: str) -> None:
    with pytest.raises(proto.ProtocolError, match=message):
        proto.parse_reply(body)


def test_commands_parse_strictly() -> None:
    assert proto.parse_command("STOP") == proto.Command("STOP")
    cmd = proto.parse_command("MOVE 1 2 3 4 5 6.5")
    assert cmd.name == "MOVE" and cmd.lengths_mm is not None
    np.testing.assert_array_equal(cmd.lengths_mm, [1, 2, 3, 4, 5, 6.5])
    for bad, msg in [
        ("JUMP", "unknown command"),
        ("STOP now", "takes no arguments"),
        ("MOVE 1 2 3", "expected 6"),
        ("MOVE 1 2 3 4 5 NaN", "not a number"),
    ]:
        with pytest.raises(proto.ProtocolError, match=msg):
            proto.parse_command(bad)


def test_format_refuses_what_cannot_go_on_the_wire() -> None:
    with pytest.raises(proto.ProtocolError):
        proto.format_lengths(np.array([1, 2, 3, 4, 5, np.nan]))
    with pytest.raises(proto.ProtocolError):
        proto.format_lengths(np.array([1, 2, 3]))
    with pytest.raises(proto.ProtocolError):
        proto.encode_line("STATUS*")


# -- a hostile device on a real socket: the driver must fail clearly, never hang -------------
class ScriptedDevice:
    """A TCP peer that answers every line with the next scripted reply (or nothing)."""

    def __init__(self, replies: list[bytes | None]) -> None:
        self.replies = list(replies)
        self.received: list[bytes] = []
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = self.srv.getsockname()[1]
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        conn, _ = self.srv.accept()
        with conn:
            buf = b""
            while True:
                try:
                    chunk = conn.recv(4096)
                except OSError:
                    return
                if not chunk:
                    return
                buf += chunk
                while b"\n" in buf:
                    raw, buf = buf.split(b"\n", 1)
                    self.received.append(raw + b"\n")
                    reply = self.replies.pop(0) if self.replies else None
                    if reply is not None:
                        conn.sendall(reply)

    def close(self) -> None:
        self.srv.close()


@pytest.fixture
def device_factory(
    close_after: Callable[[Any], Any],
) -> Callable[..., tuple[ScriptedDevice, SerialPhantom]]:
    def make(replies: list[bytes | None], **kw: object) -> tuple[ScriptedDevice, SerialPhantom]:
        dev = close_after(ScriptedDevice(replies))
        url = f"socket://127.0.0.1:{dev.port}"
        return dev, close_after(SerialPhantom(url, reply_timeout_s=0.2, **kw))

    return make


@pytest.mark.timeout(20)
@pytest.mark.parametrize(
    ("reply", "message"),
    [
        (line("POS 197 197 197 nan 197 197"), "strut 4 length 'nan' is not a number"),
        (line("POS 197 197 197"), "expected 6 strut lengths, got 3"),
        (line("STATUS IDLE"), "unexpected reply to READ: StatusReply"),
        (line("ERR 2 what"), "phantom refused READ: error 2 what"),
        (b"POS " + b"9" * 300 + b"\n", "too long"),
        (b"\x00\x01\x02garbage\n", "garbage' has no"),
    ],
)
def test_driver_reports_hostile_replies_precisely(
    device_factory, reply: bytes, message: str
) -> None:
    dev, drv = device_factory([reply])
    with pytest.raises(proto.ProtocolError if "refused" not in message else PhantomError) as e:
        drv.read_lengths()
    assert e.match(message)
    assert dev.received == [line("READ")]  # hostile replies are not retried


@pytest.mark.timeout(20)
def test_driver_retries_checksum_then_gives_up(device_factory) -> None:
    bad = line("POS 197 197 197 197 197 197", cs="00")
    dev, drv = device_factory([bad, bad, bad, bad], retries=3)
    with pytest.raises(proto.ProtocolError, match="failed their checksum 4 times"):
        drv.read_lengths()
    assert len(dev.received) == 4 and drv.retry_counts["checksum"] == 3


@pytest.mark.timeout(20)
def test_driver_retries_a_partial_line_then_recovers(device_factory) -> None:
    good = line("POS 197 197 197 197 197 198.5")
    dev, drv = device_factory([b"POS 197 19", good], retries=2)
    np.testing.assert_array_equal(drv.read_lengths(), [197, 197, 197, 197, 197, 198.5])
    assert drv.retry_counts["timeout"] == 1 and len(dev.received) == 2


@pytest.mark.timeout(20)
def test_driver_times_out_on_a_silent_device(device_factory) -> None:
    dev, drv = device_factory([None, None, None], retries=2)
    with pytest.raises(PhantomTimeout, match=r"did not answer STATUS within 0\.2 s \(3 tries\)"):
        drv.status()
    assert dev.received == [line("STATUS")] * 3
