"""The ``ndi://`` source: ndicapi in its child process against the emulator over a real
socket and a real pty; validity and its reasons, timing from frame numbers, errors."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import serial

from app.core.clock import RealClock, ScaledClock
from app.core.data import FrameSet
from app.core.vocab import FRAME_STATUSES, FrameStatus
from app.hardware.phantom.simulator import PhantomSimulator
from app.hardware.trackers import TrackerError, open_tracker
from app.hardware.trackers.ndi import NDISource, frame_status, parse_ndi_url
from app.hardware.trackers.ndi_sim import NDIEmulator

pytestmark = pytest.mark.timeout(90)
WAIT_S = 20.0  # generous bound for a loaded machine; never a timing assertion
ROM = b"NDI\x00" + bytes(range(200))


@pytest.fixture
def roms(tmp_path: Path) -> Path:
    (tmp_path / "probe.rom").write_bytes(ROM)
    (tmp_path / "ref.rom").write_bytes(b"NDI" + bytes(50))
    (tmp_path / "bad.rom").write_bytes(b"this is not an SROM")
    (tmp_path / "huge.rom").write_bytes(b"NDI" + bytes(2000))
    return tmp_path


def _emulator(close_after: Callable[[Any], Any], **kw: Any) -> tuple[NDIEmulator, str]:
    kw.setdefault("seed", 5)
    emu = close_after(NDIEmulator(kw.pop("phantom", None), **kw))
    host, port = emu.serve_tcp()
    return emu, f"ndi://{host}:{port}"


def _source(url: str, roms: Path, close_after: Callable[[Any], Any], **kw: Any) -> NDISource:
    src = NDISource(parse_ndi_url(url, None), rom_dir=roms, **kw)
    return close_after(src)  # type: ignore[no-any-return]


def _collect(src: NDISource, n: int) -> FrameSet:
    parts: list[FrameSet] = []
    deadline = time.monotonic() + WAIT_S
    while sum(len(p) for p in parts) < n:
        if time.monotonic() > deadline:
            pytest.fail(f"gave up waiting for {n} frames")
        parts.append(src.read())
        time.sleep(0.02)
    return FrameSet.concatenate(parts)


def _assert_frame_clock(frames: FrameSet) -> None:
    """t_s is the frame number's time, 1/60 s a frame, from an origin that only moves
    earlier (the fastest delivery so far), never by the host's delays of one frame."""
    assert frames.device_frame is not None and frames.host_time_s is not None
    assert np.all(np.diff(frames.t_s) > 0)
    origin = frames.t_s - frames.device_frame / 60.0
    assert np.all(np.diff(origin) <= 1e-6)  # (large frame numbers: float rounding)
    assert origin[0] - origin[-1] < 0.1
    # after the first frames, no frame is stamped later than it arrived
    late = frames.t_s[30:] - frames.host_time_s[30:]
    assert late.max() <= 1e-6


def _statuses(frames: FrameSet) -> list[str]:
    assert frames.frame_status is not None
    return [FRAME_STATUSES[int(c)] for c in frames.frame_status]


def test_frames_over_tcp_are_the_emulators_with_timing_from_frame_numbers(
    roms: Path, close_after: Callable[[Any], Any]
) -> None:
    phantom = close_after(PhantomSimulator(seed=3))
    emu, url = _emulator(close_after, phantom=phantom, start_frame=2**32 - 30)
    src = _source(f"{url}?rom=probe.rom", roms, close_after, clock=RealClock())
    src.start()
    assert src.emulated and "Polaris Vega" in src.version
    frames = _collect(src, 90)
    assert frames.device_frame is not None and frames.host_time_s is not None
    # consecutive frame numbers, unwrapped past 2**32 (the camera started 30 frames short)
    steps = np.diff(frames.device_frame)
    assert np.all(steps >= 1) and frames.device_frame[-1] > 2**32
    _assert_frame_clock(frames)
    assert src.missed == int((steps - 1).sum())
    # valid but for the preset's rare dropouts, which the camera reports as missing
    assert set(_statuses(frames)) <= {"ok", "missing"} and frames.valid.mean() > 0.95
    np.testing.assert_array_equal(frames.valid, frames.frame_status == 0)
    # the poses are the simulated tracker's view of the phantom at home: a few hundredths
    # of a mm of noise around one point, unit quaternions
    ok = frames.valid
    assert np.ptp(frames.position_mm[ok], axis=0).max() < 0.5
    np.testing.assert_allclose(np.linalg.norm(frames.quat_wxyz[ok], axis=1), 1.0, atol=1e-6)
    # and they are the emulator's values, as float32 carries them
    truth = emu.tracker.extrinsics.delta_AM_mm
    np.testing.assert_allclose(frames.position_mm[ok].mean(axis=0), truth, atol=0.2)


@pytest.mark.parametrize("reply", ["bx", "tx"])
def test_out_of_volume_and_partial_frames_are_invalid_with_their_reason(
    reply: str, roms: Path, close_after: Callable[[Any], Any]
) -> None:
    _, url = _emulator(close_after, faults="oov@20-29,partial@40-44,missing@50-51")
    src = _source(f"{url}?rom=probe.rom&reply={reply}", roms, close_after)
    src.start()
    frames = _collect(src, 70)
    assert frames.device_frame is not None
    k = (frames.device_frame - frames.device_frame[0] + 1).astype(int)  # frames since TSTART
    status = dict(zip(k.tolist(), _statuses(frames), strict=True))
    valid = dict(zip(k.tolist(), frames.valid.tolist(), strict=True))
    for i in range(20, 30):
        if i in status:
            assert status[i] == "out_of_volume" and not valid[i]
    for i in range(40, 45):
        if i in status:
            assert status[i] == "partially_in_volume" and not valid[i]
    for i in (50, 51):
        if i in status:
            assert status[i] == "missing" and not valid[i]
    oov = frames.frame_status == FRAME_STATUSES.index(FrameStatus.OUT_OF_VOLUME)
    assert oov.any()
    # an out-of-volume frame keeps the pose the tracker sent (but for a rare dropout of
    # the preset, which the camera reports missing, still out of volume)
    assert np.isfinite(frames.position_mm[oov]).all(axis=1).sum() >= oov.sum() - 1
    ok = frames.frame_status == 0
    assert frames.valid[ok].all() and not frames.valid[~ok].any()
    # frames that came before and after the faults are valid
    assert valid.get(10, True) and valid.get(60, True)


def test_the_source_over_a_pty_with_a_scaled_clock(
    roms: Path, close_after: Callable[[Any], Any]
) -> None:
    clock = ScaledClock(4.0)
    emu = close_after(NDIEmulator(None, seed=1, clock=clock))
    path = emu.serve_pty()
    src = close_after(open_tracker(f"ndi:{path}?rom=probe.rom", clock=clock, rom_dir=roms))
    assert isinstance(src, NDISource)
    src.start()
    frames = _collect(src, 120)
    assert frames.valid.mean() > 0.95
    assert frames.device_frame is not None
    _assert_frame_clock(frames)  # on the shared, virtual clock
    # the INIT, COMM to 115200 and the ROM upload arrived as on a serial line
    sent = b"".join(emu.received)
    assert b"INIT:E3A5\r" in sent and b"COMM:50000" in sent and sent.count(b"PVWR:") == 16


def test_two_tools_loaded_and_the_chosen_one_recorded(
    roms: Path, close_after: Callable[[Any], Any]
) -> None:
    phantom = close_after(PhantomSimulator(seed=3))
    emu, url = _emulator(close_after, phantom=phantom, tools=2)
    marker = _source(f"{url}?rom=probe.rom&rom=ref.rom", roms, close_after)
    marker.start()
    on_phantom = _collect(marker, 20)
    marker.close()
    ref = _source(f"{url}?rom=probe.rom&rom=ref.rom&tool=ref.rom", roms, close_after)
    ref.start()
    reference = _collect(ref, 20)
    # both tools were loaded and enabled each time; tool 2 is the emulator's fixed array
    assert b"".join(emu.received).count(b"PENA:") == 4
    truth = emu.tracker.extrinsics.delta_AM_mm
    ok = on_phantom.valid
    np.testing.assert_allclose(on_phantom.position_mm[ok].mean(axis=0), truth, atol=0.2)
    np.testing.assert_allclose(
        reference.position_mm.mean(axis=0), [150.0, -80.0, -1800.0], atol=0.1
    )
    np.testing.assert_allclose(reference.quat_wxyz, np.tile([1.0, 0, 0, 0], (len(reference), 1)))


def test_frame_status_rules() -> None:
    assert frame_status(1, 0x31) == "ok"
    assert frame_status(1, 0x71) == "out_of_volume"
    assert frame_status(1, 0xB1) == "partially_in_volume"
    assert frame_status(2, 0x71) == "out_of_volume"  # reported missing, says why
    assert frame_status(2, 0x31) == "missing"
    assert frame_status(4, 0) == "disabled"


# --------------------------------------------------------------------------- errors


def test_a_rom_the_tracker_refuses_is_named(roms: Path, close_after: Callable[[Any], Any]) -> None:
    _, url = _emulator(close_after)
    src = _source(f"{url}?rom=probe.rom&rom=bad.rom", roms, close_after)
    with pytest.raises(TrackerError, match=r"refused the tool definition bad\.rom.*SROM"):
        src.start()


def test_rom_files_are_checked_before_anything_opens(roms: Path) -> None:
    with pytest.raises(TrackerError, match="larger than the 1024 bytes"):
        NDISource(parse_ndi_url("ndi://127.0.0.1:1?rom=huge.rom", None), rom_dir=roms)
    with pytest.raises(TrackerError, match=r"missing\.rom is not in"):
        NDISource(parse_ndi_url("ndi://127.0.0.1:1?rom=missing.rom", None), rom_dir=roms)


def test_a_busy_tcp_tracker_is_named(roms: Path, close_after: Callable[[Any], Any]) -> None:
    emu, url = _emulator(close_after)
    first = _source(f"{url}?rom=probe.rom", roms, close_after)
    first.start()
    second = _source(f"{url}?rom=probe.rom", roms, close_after)
    with pytest.raises(TrackerError, match="closed the connection before answering INIT"):
        second.start()
    assert emu.busy_refused >= 1
    assert len(_collect(first, 5)) >= 5  # the first client is not disturbed


def test_a_busy_serial_port_is_named(roms: Path, close_after: Callable[[Any], Any]) -> None:
    emu = close_after(NDIEmulator(None, seed=1))
    path = emu.serve_pty()
    holder = close_after(serial.Serial(path, exclusive=True))
    assert holder.is_open
    src = _source(f"ndi:{path}?rom=probe.rom", roms, close_after)
    with pytest.raises(TrackerError, match="in use by another program"):
        src.start()


def test_a_refused_connection_is_named(roms: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nobody listens there
    src = NDISource(parse_ndi_url(f"ndi://127.0.0.1:{port}?rom=probe.rom", None), rom_dir=roms)
    with pytest.raises(TrackerError, match="refused the connection"):
        src.start()


@pytest.fixture
def silent_server() -> Iterator[int]:
    """Accepts a connection and never answers: a device that is not a tracker, or hung."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(2)
    conns: list[socket.socket] = []

    def accept() -> None:
        while True:
            try:
                conns.append(srv.accept()[0])
            except OSError:
                return

    threading.Thread(target=accept, daemon=True).start()
    try:
        yield srv.getsockname()[1]
    finally:
        srv.close()
        for c in conns:
            c.close()


def test_a_tracker_that_does_not_answer_is_named_without_hanging_the_process(
    roms: Path, silent_server: int
) -> None:
    src = NDISource(
        parse_ndi_url(f"ndi://127.0.0.1:{silent_server}?rom=probe.rom", None),
        rom_dir=roms,
        start_timeout_s=1.5,
    )
    ticks = 0

    def tick() -> None:  # this process's threads keep running while the child waits
        nonlocal ticks
        while ticks < 1000:
            ticks += 1
            time.sleep(0.01)

    threading.Thread(target=tick, daemon=True).start()
    t0 = time.monotonic()
    with pytest.raises(TrackerError, match=r"did not finish starting within 1\.5 s"):
        src.start()
    assert time.monotonic() - t0 < 10
    assert ticks > 50


_PARENT = r"""
import sys, threading, time
from pathlib import Path
from app.hardware.trackers.ndi import NDISource, parse_ndi_url
src = NDISource(parse_ndi_url(sys.argv[1], None), rom_dir=Path(sys.argv[2]))
threading.Thread(target=src.start, daemon=True).start()
while src._proc is None:
    time.sleep(0.01)
print(src._proc.pid, flush=True)
time.sleep(60)
"""


def test_the_ndicapi_child_dies_with_its_parent(roms: Path, silent_server: int) -> None:
    """A parent killed while ndicapi waits for a silent tracker leaves no process behind."""
    import os
    import signal
    import subprocess
    import sys

    url = f"ndi://127.0.0.1:{silent_server}?rom=probe.rom"
    parent = subprocess.Popen(
        [sys.executable, "-c", _PARENT, url, str(roms)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        time.sleep(0.5)  # the child is in INIT's recv() by now
        os.kill(child, 0)  # alive
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                return
            with contextlib.suppress(ChildProcessError):
                os.waitpid(child, os.WNOHANG)
            time.sleep(0.05)
        pytest.fail("the ndicapi child outlived its parent")
    finally:
        if parent.poll() is None:
            parent.kill()


# --------------------------------------------------------------------------- faults


def test_a_dropped_reply_ends_the_stream_with_an_error_after_the_frames(
    roms: Path, close_after: Callable[[Any], Any]
) -> None:
    _, url = _emulator(close_after, faults="drop@40")
    src = _source(f"{url}?rom=probe.rom&timeout_s=0.5", roms, close_after)
    src.start()
    parts: list[FrameSet] = []
    deadline = time.monotonic() + WAIT_S
    with pytest.raises(TrackerError, match=r"stopped answering: no frame for 0\.5 s"):
        while time.monotonic() < deadline:
            parts.append(src.read())
            time.sleep(0.05)
    got = FrameSet.concatenate(parts)
    # The frames of the replies before it are kept, each once. How many camera frames those
    # replies spanned depends on how fast the host polled, so only the bounds are fixed.
    assert 1 <= len(got) < 40
    assert got.device_frame is not None
    assert len(np.unique(got.device_frame)) == len(got)


def test_a_bad_crc_costs_one_reply_and_a_short_stall_a_gap(
    roms: Path, close_after: Callable[[Any], Any]
) -> None:
    _, url = _emulator(close_after, faults="crc@10-12,stall@30:0.4")
    src = _source(f"{url}?rom=probe.rom", roms, close_after)
    src.start()
    frames = _collect(src, 80)
    assert src.bad_crc == 3
    assert frames.device_frame is not None
    gap = np.diff(frames.device_frame).max()
    assert gap >= 0.3 * 60  # the stall: frames the camera made while the reply waited
    assert src.missed >= gap - 1


def test_a_disconnect_is_named(roms: Path, close_after: Callable[[Any], Any]) -> None:
    _, url = _emulator(close_after, faults="disconnect@20")
    src = _source(f"{url}?rom=probe.rom", roms, close_after)
    src.start()
    with pytest.raises(TrackerError, match=r"closed the connection|ended unexpectedly"):
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            src.read()
            time.sleep(0.05)


# --------------------------------------------------------------------------- URLs


@pytest.mark.parametrize(
    ("url", "problem"),
    [
        ("ndi://vega:8765", "give the tool's ROM file"),
        ("ndi://vega:99999?rom=a.rom", "port must be"),
        ("ndi://vega:0?rom=a.rom", "port must be"),
        ("ndi://:8765?rom=a.rom", "needs a host"),
        ("ndi://u:p@vega?rom=a.rom", "user name"),
        ("ndi://vega/x?rom=a.rom", "no path"),
        ("ndi://vega?rom=../etc/passwd", r"'\.\.'"),
        ("ndi://vega?rom=/etc/passwd", "without a directory"),
        ("ndi://vega?rom=a.txt", "ending in .rom"),
        ("ndi://vega?rom=a.rom&tool=b.rom", "neither one of the rom="),
        ("ndi://vega?rom=a.rom&tool=2", "neither one of the rom="),
        ("ndi://vega?rom=a.rom&reply=gx", "bx .binary. or tx"),
        ("ndi://vega?rom=a.rom&timeout_s=0", "0.2..60"),
        ("ndi://vega?rom=a.rom&timeout_s=nan", "0.2..60"),
        ("ndi://vega?rom=a.rom&log=/tmp/x", "option 'log' is unknown"),
        ("ndi://vega?rom=a.rom&tool=a.rom&tool=1", "given twice"),
        ("ndi://vega?" + "rom=a.rom&" * 7, "at most 6"),
        ("ndi://vega?rom=a%2Erom", "'%'"),
        ("ndi://vega?rom=é.rom", "U\\+00E9"),
        ("ndi:/etc/passwd?rom=a.rom", "not a serial device"),
        ("ndi:/dev/../etc?rom=a.rom", r"'\.\.'"),
        ("ndi://" + "v" * 600, "longer than"),
    ],
)
def test_bad_urls_are_refused_with_the_reason(url: str, problem: str) -> None:
    with pytest.raises(TrackerError, match=problem):
        parse_ndi_url(url, None)


def test_url_defaults_tools_and_the_host_allow_list() -> None:
    spec = parse_ndi_url("ndi://vega.example.org?rom=probe.rom&rom=ref.rom&tool=ref.rom", None)
    assert (spec.host, spec.port, spec.roms, spec.tool_index) == (
        "vega.example.org", 8765, ("probe.rom", "ref.rom"), 1,
    )  # fmt: skip
    assert spec.reply == "BX" and spec.timeout_s == 2.0
    assert parse_ndi_url("ndi:/dev/ttyUSB0?rom=p.rom&tool=1", None).device == "/dev/ttyUSB0"
    assert parse_ndi_url("ndi://vega:8765?rom=p.rom", ["vega"]).host == "vega"
    assert parse_ndi_url("ndi://10.0.0.5:8765?rom=p.rom", ["10.0.0.5:8765"]).port == 8765
    with pytest.raises(TrackerError, match=r"not in TRACKQA_TRACKER_HOSTS \(none are listed"):
        parse_ndi_url("ndi://vega:8765?rom=p.rom", [])
    with pytest.raises(TrackerError, match="not in TRACKQA_TRACKER_HOSTS"):
        parse_ndi_url("ndi://10.0.0.5:8766?rom=p.rom", ["10.0.0.5:8765"])
    # serial devices need no host list
    assert parse_ndi_url("ndi:COM3?rom=p.rom", []).device == "COM3"


def test_open_tracker_reads_the_host_list_from_the_environment(
    monkeypatch: pytest.MonkeyPatch, roms: Path
) -> None:
    monkeypatch.setenv("TRACKQA_TRACKER_HOSTS", "vega.example.org")
    monkeypatch.setenv("TRACKQA_NDI_ROM_DIR", str(roms))
    src = open_tracker("ndi://vega.example.org?rom=probe.rom")  # parses; opens nothing yet
    assert isinstance(src, NDISource) and src.rom_dir == roms
    with pytest.raises(TrackerError, match="not in TRACKQA_TRACKER_HOSTS"):
        open_tracker("ndi://other.example.org?rom=probe.rom")


# --------------------------------------------------------------------------- CLI


class _RealLookingVega(NDIEmulator):
    """An emulator whose VER does not say so: to the source, a real camera."""

    def _version(self, p: str) -> str:
        return "Polaris Vega Control Firmware\nFreeze Tag: Polaris Vega 010.000\n"


def test_speed_is_refused_unless_both_devices_say_they_are_simulators(
    roms: Path,
    close_after: Callable[[Any], Any],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from app.cli import main
    from app.hardware.phantom import SerialPhantom
    from app.hardware.trackers.ndi import emulated_hardware

    phantom = close_after(PhantomSimulator(speed=20.0, seed=4))
    ph_host, ph_port = phantom.serve_tcp()
    vega = close_after(_RealLookingVega(phantom, seed=1))
    host, port = vega.serve_tcp()
    args = [
        "acquire", "--phantom", f"socket://{ph_host}:{ph_port}", "--phantom-host", ph_host,
        "--tracker", f"ndi://{host}:{port}?rom=probe.rom", "--tracker-host", host,
        "--rom-dir", str(roms), "--protocol", "daily-quick", "--out", str(tmp_path / "run"),
        "--speed", "10", "--quiet",
    ]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "--speed applies only to simulated hardware" in err and "Polaris Vega 010" in err
    assert phantom.moves_received == 0  # refused before anything moved
    # the helper the worker and the agent use says the same
    drv = close_after(SerialPhantom(f"socket://{ph_host}:{ph_port}"))
    src = _source(f"ndi://{host}:{port}?rom=probe.rom", roms, close_after)
    assert emulated_hardware(drv, src) is False
    _, url = _emulator(close_after)
    src2 = _source(f"{url}?rom=probe.rom", roms, close_after)
    assert emulated_hardware(drv, src2) is True


@pytest.mark.parametrize(
    ("args", "problem"),
    [
        (["--listen", "udp://127.0.0.1:1"], "expected tcp://HOST:PORT"),
        (["--listen", "tcp://127.0.0.1:99999"], "expected tcp://HOST:PORT"),
        (["--pty", "--phantom-listen", "http://x:1"], "expected socket://HOST:PORT"),
        (["--pty", "--fault", "boom@1"], "bad fault 'boom@1'"),
        (["--pty", "--speed", "max"], "two processes cannot share virtual time"),
        (["--pty", "--tools", "9"], "1 to 6 tools"),
        (["--pty", "--preset", "nope"], "unknown tracker preset"),
    ],
)
def test_ndi_sim_command_errors(
    args: list[str], problem: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.cli import main

    assert main(["ndi-sim", *args]) == 2
    assert problem in capsys.readouterr().err
