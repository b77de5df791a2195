"""The ``ndi://`` source against the emulator: frames per second it sustains, and the
host-side latency it adds per frame, each against a baseline measured in the same run.

1. Throughput, one tool over TCP: ``trackqa ndi-sim`` in its own process with its clock
   50 times fast (3,000 camera frames a second, more than any host fetches), read by the
   source for a few seconds: distinct frames recorded per wall second. Baseline: a bare
   client in this process sending ``BX:0801`` over a plain socket and reading each reply
   by its length, for as long: replies per second. Then the same source at real speed
   (60 Hz): the share of the camera's frames it recorded.
2. Latency: the emulator in this process notes when it first sends each frame; the time
   from there until the frame is in the source (ndicapi in its child process, the pipe,
   the parser), less the same for the bare client, is what the source adds per frame.
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from app.core.clock import RealClock, ScaledClock
from app.core.data import FrameSet
from app.hardware.trackers import ndi_protocol as ndi
from app.hardware.trackers.ndi import NDISource, parse_ndi_url
from app.hardware.trackers.ndi_sim import NDIEmulator

SECONDS = 5.0
FAST = 50.0
ROM = b"NDI\x00" + bytes(100)
CLI = [sys.executable, "-c", "import sys; from app.cli import main; sys.exit(main())"]


def _bare_client(host: str, port: int, seconds: float) -> tuple[int, list[tuple[int, float]]]:
    """A minimal NDI client on a plain socket: INIT, a tool, TSTART, then BX round trips."""
    s = socket.create_connection((host, port))
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def text(cmd: bytes) -> bytes:
        s.sendall(cmd)
        buf = b""
        while not buf.endswith(b"\r"):
            buf += s.recv(4096)
        return buf

    handle = int(ndi.parse_reply(text(ndi.encode_command("PHRQ", "*********1****"))), 16)
    for addr in range(0, 1024, 64):
        chunk = ROM.ljust(1024, b"\0")[addr : addr + 64].hex().upper()
        text(ndi.encode_command("PVWR", f"{handle:02X}{addr:04X}{chunk}"))
    text(ndi.encode_command("PINIT", f"{handle:02X}"))
    text(ndi.encode_command("PENA", f"{handle:02X}D"))
    text(ndi.encode_command("TSTART"))
    bx = ndi.encode_command("BX", "0801")
    n, seen, arrivals = 0, -1, []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        s.sendall(bx)
        buf = s.recv(4096)
        while len(buf) < 6 or len(buf) < ndi.bx_length(buf[:6]):
            buf += s.recv(4096)
        t = time.monotonic()
        frame = ndi.parse_bx(buf).handles[0].frame
        n += 1
        if frame != seen:
            arrivals.append((frame, t))
            seen = frame
    s.close()
    return n, arrivals


def _read_for(src: NDISource, seconds: float) -> FrameSet:
    parts = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        time.sleep(0.05)
        parts.append(src.read())
    return FrameSet.concatenate(parts)


def _throughput(rom_dir: Path) -> None:
    proc = subprocess.Popen(
        [*CLI, "ndi-sim", "--listen", "tcp://127.0.0.1:0", "--speed", str(FAST), "--seed", "1"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        url = proc.stdout.readline().strip()
        host, port = url.removeprefix("ndi://").split(":")
        n_bare, _ = _bare_client(host, int(port), SECONDS)
        time.sleep(0.3)
        src = NDISource(
            parse_ndi_url(f"{url}?rom=probe.rom", None), clock=ScaledClock(FAST), rom_dir=rom_dir
        )
        src.start()
        try:
            t0 = time.monotonic()
            frames = _read_for(src, SECONDS)
            dt = time.monotonic() - t0
        finally:
            src.close()
    finally:
        proc.terminate()
        proc.wait(10)
    fps, bare = len(frames) / dt, n_bare / SECONDS
    print(f"   one tool over TCP: the source records {fps:,.0f} frames/s; a bare socket client "
          f"makes {bare:,.0f} BX round trips/s (ratio {fps / bare:.2f})")  # fmt: skip


def _real_time(rom_dir: Path) -> tuple[float, float]:
    with NDIEmulator(None, seed=1) as emu:
        host, port = emu.serve_tcp()
        sent: dict[int, float] = {}
        answer = emu.handle_line

        def noting(raw: bytes) -> bytes | None:
            reply = answer(raw)
            if reply is not None and raw.startswith(b"BX"):
                frame = ndi.parse_bx(reply).handles[0].frame
                sent.setdefault(frame, time.monotonic())
            return reply

        emu.handle_line = noting  # type: ignore[method-assign]
        _, arrivals = _bare_client(host, port, SECONDS)
        bare = np.array([t - sent[f] for f, t in arrivals if f in sent])
        sent.clear()
        time.sleep(0.3)
        src = NDISource(
            parse_ndi_url(f"ndi://{host}:{port}?rom=probe.rom", None),
            clock=RealClock(), rom_dir=rom_dir,
        )  # fmt: skip
        src.start()
        try:
            frames = _read_for(src, SECONDS)
        finally:
            src.close()
    assert frames.device_frame is not None and frames.host_time_s is not None
    span = frames.device_frame[-1] - frames.device_frame[0] + 1
    pairs = zip(frames.device_frame.astype(np.int64) & 0xFFFFFFFF, frames.host_time_s, strict=True)
    got = np.array([h - sent[int(f)] for f, h in pairs if int(f) in sent])
    print(
        f"   at 60 Hz in real time the source recorded {len(frames) / span:.1%} of the "
        f"camera's {span:.0f} frames"
    )
    added = np.median(got) - np.median(bare)
    p95 = np.percentile(got, 95)
    print(f"   latency from the camera's reply to the frame in the source: median "
          f"{np.median(got) * 1e3:.2f} ms, 95th percentile {p95 * 1e3:.2f} ms; bare client "
          f"{np.median(bare) * 1e3:.2f} ms; added per frame {added * 1e3:.2f} ms")  # fmt: skip
    return float(np.median(got)), float(np.median(bare))


def run() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        rom_dir = Path(tmp)
        (rom_dir / "probe.rom").write_bytes(ROM)
        with contextlib.suppress(KeyboardInterrupt):
            _throughput(rom_dir)
            _real_time(rom_dir)
