"""The NDI Combined API subset, byte for byte: CRC vectors, a golden BX frame read by
ndicapi and by trackqa's own parser, and the emulator's answers to hostile commands."""

from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import threading
from collections.abc import Iterator

import pytest

from app.core.clock import SimClock
from app.hardware.phantom.simulator import PhantomSimulator
from app.hardware.trackers import ndi_protocol as ndi
from app.hardware.trackers.ndi_sim import NDIEmulator, parse_faults

pytestmark = pytest.mark.timeout(60)

#: A BX reply (option 0x0801) with two handles, laid out field by field from the API's
#: description: handle 1 valid, handle 2 missing and out of volume, frame 0x00ABCDEF.
GOLDEN_BODY = bytes.fromhex(
    "02"  # two handles
    "01" "01"  # handle 1, valid
    "0000003f" "0000003f" "000000bf" "0000003f"  # q0 qx qy qz = 0.5 0.5 -0.5 0.5 (float32)
    "00004841" "00407ac3" "0080bbc4"  # x y z = 12.5 -250.25 -1500 mm
    "0000003e"  # RMS error 0.125 mm
    "31000000"  # port status: occupied, initialised, enabled
    "efcdab00"  # frame number
    "02" "02"  # handle 2, missing
    "71000000"  # port status 0x71: ... and out of volume (0x40)
    "efcdab00"
    "0000"  # system status
)  # fmt: skip
GOLDEN_BX = bytes.fromhex("c4a5" "3700" "3b23") + GOLDEN_BODY + bytes.fromhex("a8d0")  # fmt: skip


def test_crc_vectors_of_the_api_guide() -> None:
    assert ndi.encode_command("INIT") == b"INIT:E3A5\r"
    assert ndi.encode_command("VER", "0") == b"VER:065EE\r"
    assert ndi.encode_reply("OKAY") == b"OKAYA896\r"
    assert f"{ndi.crc16(b'RESET'):04X}" == "BE6F"  # the reply to a serial break
    # the CRC of data followed by its own CRC (little-endian) is zero
    assert ndi.crc16(GOLDEN_BX[:6]) == 0
    assert ndi.crc16(GOLDEN_BX) == 0


def test_golden_bx_frame_is_what_the_encoder_writes_and_the_parser_reads() -> None:
    h1 = ndi.HandleFrame(
        1, 1, 0x31, 0xABCDEF, (0.5, 0.5, -0.5, 0.5), (12.5, -250.25, -1500.0), 0.125
    )
    h2 = ndi.HandleFrame(2, 2, 0x71, 0xABCDEF)
    assert ndi.encode_bx([h1, h2]) == GOLDEN_BX
    reply = ndi.parse_bx(GOLDEN_BX)
    assert reply.handles == (h1, h2) and reply.system_status == 0


_CLIENT = r"""
import json, sys
import ndicapy
dev = ndicapy.ndiOpenNetwork("127.0.0.1", int(sys.argv[1]))
out = {}
ndicapy.ndiCommand(dev, "INIT:")
out["init_error"] = ndicapy.ndiGetError(dev)
for cmd in ("BX:0801", "TX:0801"):
    ndicapy.ndiCommand(dev, cmd)
    get = (ndicapy.ndiGetBXTransform, ndicapy.ndiGetBXPortStatus, ndicapy.ndiGetBXFrame)
    if cmd.startswith("TX"):
        get = (ndicapy.ndiGetTXTransform, ndicapy.ndiGetTXPortStatus, ndicapy.ndiGetTXFrame)
    out[cmd] = {
        "error": ndicapy.ndiGetError(dev),
        "handles": [
            [get[0](dev, bytes([h])), int(get[1](dev, bytes([h]))), int(get[2](dev, bytes([h])))]
            for h in (1, 2)
        ],
    }
print(json.dumps(out))
ndicapy.ndiCloseNetwork(dev)
"""


@pytest.fixture
def golden_server() -> Iterator[int]:
    """A TCP peer that answers INIT with OKAY, BX with the golden frame and TX with the
    same handles as text; ndicapi runs in a child process, since it holds the GIL."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    h1 = ndi.HandleFrame(
        1, 1, 0x31, 0xABCDEF, (0.5, 0.5, -0.5, 0.5), (12.5, -250.25, -1500.0), 0.125
    )
    tx = ndi.encode_reply(ndi.encode_tx_text([h1, ndi.HandleFrame(2, 2, 0x71, 0xABCDEF)]))

    def serve() -> None:
        conn, _ = srv.accept()
        buf = b""
        with conn:
            while True:
                data = conn.recv(4096)
                if not data:
                    return
                buf += data
                while b"\r" in buf:
                    line, _, buf = buf.partition(b"\r")
                    cmd = ndi.parse_command(line + b"\r")
                    reply = {"BX": GOLDEN_BX, "TX": tx}.get(cmd.name, ndi.encode_reply("OKAY"))
                    conn.sendall(reply)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        yield srv.getsockname()[1]
    finally:
        srv.close()


def test_ndicapi_reads_the_golden_frames(golden_server: int) -> None:
    run = subprocess.run(
        [sys.executable, "-c", _CLIENT, str(golden_server)],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out["init_error"] == 0
    bx = out["BX:0801"]
    assert bx["error"] == 0
    assert bx["handles"][0] == [
        [0.5, 0.5, -0.5, 0.5, 12.5, -250.25, -1500.0, 0.125],
        0x31,
        0xABCDEF,
    ]
    assert bx["handles"][1] == ["MISSING", 0x71, 0xABCDEF]
    tx = out["TX:0801"]
    assert tx["error"] == 0
    assert tx["handles"][0] == [
        [0.5, 0.5, -0.5, 0.5, 12.5, -250.25, -1500.0, 0.125],
        0x31,
        0xABCDEF,
    ]
    assert tx["handles"][1] == ["MISSING", 0x71, 0xABCDEF]


@pytest.mark.parametrize(
    ("data", "problem"),
    [
        (GOLDEN_BX[:5], "header of 5 bytes"),
        (b"\xc5" + GOLDEN_BX[1:], "start sequence"),
        (GOLDEN_BX[:4] + b"\x00\x00" + GOLDEN_BX[6:], "header CRC"),
        (GOLDEN_BX[:-1], "its header says"),
        (GOLDEN_BX[:-2] + b"\x00\x00", "body CRC"),
        (GOLDEN_BX + b"\x00", "its header says"),
    ],
)
def test_bx_parser_refuses_damaged_replies(data: bytes, problem: str) -> None:
    with pytest.raises(ndi.NDIProtocolError, match=problem):
        ndi.parse_bx(data)


def _bx(body: bytes) -> bytes:
    head = struct.pack("<HH", ndi.BX_START, len(body))
    return head + struct.pack("<H", ndi.crc16(head)) + body + struct.pack("<H", ndi.crc16(body))


@pytest.mark.parametrize(
    ("body", "problem"),
    [
        (bytes([200]) + b"\x00\x00", "200 handles"),
        (bytes([1, 1, 1]) + b"\x00" * 10, "ends inside a transform"),
        (bytes([1, 1, 9]) + b"\x00" * 40, "status 0x09"),
        (bytes([1, 1, 4, 0, 0, 0xFF]), "bytes after the last handle"),
    ],
)
def test_bx_parser_refuses_lying_bodies(body: bytes, problem: str) -> None:
    with pytest.raises(ndi.NDIProtocolError, match=problem):
        ndi.parse_bx(_bx(body))


def test_tx_text_round_trip_and_refusals() -> None:
    h = ndi.HandleFrame(3, 1, 0x31, 7, (1.0, 0.0, 0.0, 0.0), (-12.34, 5.0, -1999.99), 0.0123)
    text = ndi.encode_tx_text([h, ndi.HandleFrame(4, 4, 0, 7)], system_status=0x0100)
    assert text == (
        "02"
        "03+10000+00000+00000+00000-001234+000500-199999+00123" "0000003100000007\n"
        "04DISABLED" "0000000000000007\n"
        "0100"
    )  # fmt: skip
    back = ndi.parse_tx_text(text)
    assert back.handles[0] == h and back.handles[1].status == ndi.HANDLE_DISABLED
    assert back.system_status == 0x0100
    with pytest.raises(ndi.NDIProtocolError, match="handle line 1"):
        ndi.parse_tx_text(text.replace("+10000", "+1x000"))
    with pytest.raises(ndi.NDIProtocolError, match="says 3"):
        ndi.parse_tx_text("03" + text[2:])
    with pytest.raises(ndi.NDIProtocolError, match="does not fit"):
        ndi.encode_tx_text([ndi.HandleFrame(1, 1, 0, 0, (1, 0, 0, 0), (1e5, 0, 0), 0)])


# --------------------------------------------------------------------------- the emulator


@pytest.fixture
def emulator() -> Iterator[NDIEmulator]:
    clock = SimClock()
    with NDIEmulator(PhantomSimulator(seed=1, clock=clock), seed=2, clock=clock) as emu:
        yield emu


def _ask(emu: NDIEmulator, name: str, params: str = "") -> bytes | None:
    return emu.handle_line(ndi.encode_command(name, params))


def _load_tool(emu: NDIEmulator, rom: bytes = b"NDI" + bytes(61)) -> int:
    handle = int(ndi.parse_reply(_ask(emu, "PHRQ", "*********1****") or b""), 16)
    for addr in range(0, 1024, 64):
        chunk = rom[addr : addr + 64].ljust(64, b"\0")
        assert _ask(emu, "PVWR", f"{handle:02X}{addr:04X}{chunk.hex().upper()}") == b"OKAYA896\r"
    return handle


@pytest.mark.parametrize(
    ("raw", "code"),
    [
        (b"INIT:0000\r", 0x04),  # wrong CRC
        (b"INIT:e3a5\r", 0x04),  # CRC in lower case
        (b"INIT:\r", 0x04),  # no CRC after ':'
        (b"FLY:" + f"{ndi.crc16(b'FLY:'):04X}".encode() + b"\r", 0x01),  # unknown command
        (b"INIT\x00:E3A5\r", 0x01),  # a NUL inside
        (b"init:E3A5\r", 0x01),  # not an upper-case name
        ("VÉR:0\r".encode(), 0x01),  # not ASCII
        (b"PVWR:" + b"A" * 2000 + b"\r", 0x02),  # too long
        (b"BX:0801" + f"{ndi.crc16(b'BX:0801'):04X}".encode() + b"\r", 0x0C),  # not tracking
    ],
)
def test_emulator_answers_bad_commands_with_ndi_errors(
    emulator: NDIEmulator, raw: bytes, code: int
) -> None:
    assert emulator.handle_line(raw) == ndi.encode_error(code)


def test_emulator_answers_both_framings_and_loads_a_tool(emulator: NDIEmulator) -> None:
    assert emulator.handle_line(b"INIT:E3A5\r") == b"OKAYA896\r"
    assert emulator.handle_line(b"INIT \r") == b"OKAYA896\r"  # the sample's space form
    ver = ndi.parse_reply(emulator.handle_line(b"VER:065EE\r") or b"")
    assert "Freeze Tag: trackqa ndi-sim" in ver
    handle = _load_tool(emulator)
    assert _ask(emulator, "PENA", f"{handle:02X}D") == ndi.encode_error(0x0E)  # not initialised
    assert _ask(emulator, "PINIT", f"{handle:02X}") == b"OKAYA896\r"
    assert _ask(emulator, "PENA", f"{handle:02X}D") == b"OKAYA896\r"
    assert _ask(emulator, "PHSR", "04") == ndi.encode_reply(f"01{handle:02X}001")
    assert _ask(emulator, "TSTART") == b"OKAYA896\r"
    first = ndi.parse_bx(_ask(emulator, "BX", "0801") or b"")
    again = ndi.parse_bx(_ask(emulator, "BX", "0801") or b"")
    assert first == again  # no time passed: the same camera frame
    emulator.clock.sleep(1.0)
    later = ndi.parse_bx(_ask(emulator, "BX", "0801") or b"")
    assert later.handles[0].frame - first.handles[0].frame == 60  # 60 Hz on its own clock
    assert later.handles[0].status == ndi.HANDLE_VALID
    assert later.handles[0].port_status == ndi.PORT_TRACKING
    tx = ndi.parse_tx_text(ndi.parse_reply(_ask(emulator, "TX", "0801") or b""))
    assert tx.handles[0].frame == later.handles[0].frame
    assert tx.handles[0].position_mm == pytest.approx(later.handles[0].position_mm, abs=0.006)
    assert _ask(emulator, "BX", "0002") == ndi.encode_error(0x24)  # an option not emulated


def test_emulator_refuses_a_tool_definition_it_cannot_read(emulator: NDIEmulator) -> None:
    handle = _load_tool(emulator, rom=b"not a rom file")
    assert _ask(emulator, "PINIT", f"{handle:02X}") == ndi.encode_error(0x40)
    other = int(ndi.parse_reply(_ask(emulator, "PHRQ", "*********1****") or b""), 16)
    assert _ask(emulator, "PINIT", f"{other:02X}") == ndi.encode_error(0x0D)  # no ROM at all
    assert _ask(emulator, "PVWR", f"{other:02X}0010" + "00" * 64) == ndi.encode_error(0x24)
    assert _ask(emulator, "PVWR", f"{other:02X}0000" + "ZZ" * 64) == ndi.encode_error(0x24)
    assert _ask(emulator, "PINIT", "7F") == ndi.encode_error(0x08)


def test_emulator_faults_out_of_volume_and_reply_faults() -> None:
    clock = SimClock()
    faults = parse_faults("oov@3-4,partial@6,missing@8,crc@2,drop@3")
    with NDIEmulator(
        PhantomSimulator(seed=1, clock=clock), seed=2, clock=clock, faults=faults
    ) as emu:
        handle = _load_tool(emu)
        _ask(emu, "PINIT", f"{handle:02X}")
        _ask(emu, "PENA", f"{handle:02X}D")
        _ask(emu, "TSTART")
        replies: list[bytes | None] = []
        for _ in range(9):
            replies.append(_ask(emu, "BX", "0801"))
            clock.sleep(1 / 60)
        assert replies[2] is None  # the third reply dropped
        with pytest.raises(ndi.NDIProtocolError, match="body CRC"):
            ndi.parse_bx(replies[1] or b"")
        frames = [ndi.parse_bx(r).handles[0] for r in replies if r is not None and r != replies[1]]
        by_k = {h.frame - frames[0].frame + 1: h for h in frames}
        assert by_k[4].port_status & ndi.PORT_OUT_OF_VOLUME and by_k[4].status == ndi.HANDLE_VALID
        assert by_k[6].port_status & ndi.PORT_PARTIALLY_IN_VOLUME
        assert by_k[8].status == ndi.HANDLE_MISSING and by_k[8].position_mm is None
        assert by_k[5].port_status == ndi.PORT_TRACKING
    # without 0x0800 a tool out of volume is reported missing, its port status kept
    with NDIEmulator(None, seed=2, clock=clock, faults="oov@1+") as emu:
        handle = _load_tool(emu)
        _ask(emu, "PINIT", f"{handle:02X}")
        _ask(emu, "PENA", f"{handle:02X}D")
        _ask(emu, "TSTART")
        (hidden,) = ndi.parse_bx(_ask(emu, "BX", "0001") or b"").handles
        (shown,) = ndi.parse_bx(_ask(emu, "BX", "0801") or b"").handles
    assert hidden.status == ndi.HANDLE_MISSING and hidden.port_status & ndi.PORT_OUT_OF_VOLUME
    assert shown.status == ndi.HANDLE_VALID and shown.position_mm is not None


@pytest.mark.parametrize(
    ("spec", "problem"),
    [
        ("oov", "bad fault"),
        ("oov@0", "bad fault"),
        ("oov@5-3", "ends before it starts"),
        ("drop@2:3", "only 'stall'"),
        ("stall@2:700", "0..600"),
        ("boom@1", "bad fault"),
    ],
)
def test_emulator_fault_syntax(spec: str, problem: str) -> None:
    with pytest.raises(ValueError, match=problem):
        parse_faults(spec)
