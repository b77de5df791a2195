"""The OpenIGTLink source against a real pyigtl server on a free local port."""

from __future__ import annotations

import signal
import socket
import time
from collections.abc import Iterator

import numpy as np
import pyigtl
import pytest
from scipy.spatial.transform import Rotation

from app.core.clock import RealClock
from app.core.data import FrameSet
from app.hardware.trackers import open_tracker
from app.hardware.trackers.base import TrackerError
from app.hardware.trackers.igtl import DEFAULT_PORT, IGTLSource

WAIT_S = 15.0  # generous bound for a loaded CI machine; never a timing assertion


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def server() -> Iterator[pyigtl.OpenIGTLinkServer]:
    # pyigtl's server installs SIGINT/SIGTERM handlers; give pytest its own back afterwards.
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    srv = pyigtl.OpenIGTLinkServer(port=_free_port(), local_server=True)
    try:
        yield srv
    finally:
        srv.stop()
        for sig, handler in saved.items():
            signal.signal(sig, handler)


def _wait(cond, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + WAIT_S
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"gave up waiting for {what}")
        time.sleep(0.01)


def _collect(src: IGTLSource, n: int) -> FrameSet:
    parts: list[FrameSet] = []

    def enough() -> bool:
        parts.append(src.read())
        return sum(len(p) for p in parts) >= n

    _wait(enough, f"{n} frames")
    return FrameSet.concatenate(parts)


def _matrices(n: int, seed: int) -> np.ndarray:
    """Transforms whose entries are exact in float32, so the round trip can be exact."""
    rng = np.random.default_rng(seed)
    rot = Rotation.random(n, random_state=rng).as_matrix().astype(np.float32)
    mats = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
    mats[:, :3, :3] = rot
    mats[:, :3, 3] = rng.uniform(-300, 300, size=(n, 3)).astype(np.float32)
    return mats


def test_transforms_round_trip_exactly(server: pyigtl.OpenIGTLinkServer) -> None:
    src = IGTLSource.from_url(f"igtl://127.0.0.1:{server.port}/ProbeToTracker", clock=RealClock())
    src.start()
    try:
        _wait(server.is_connected, "the client to connect")
        mats = _matrices(40, seed=7)
        stamps = 1_700_000_000.0 + np.arange(40) * 0.05
        for i, m in enumerate(mats):
            server.send_message(
                pyigtl.TransformMessage(m, timestamp=stamps[i], device_name="ProbeToTracker"),
                wait=True,
            )
            if i == 10:  # another tool on the same connection: ignored
                server.send_message(
                    pyigtl.TransformMessage(np.eye(4), device_name="NeedleToTracker"), wait=True
                )
                server.send_message(pyigtl.StringMessage("hello", device_name="Msg"), wait=True)
        frames = _collect(src, 40)
    finally:
        src.close()
    assert len(frames) == 40
    assert frames.valid.all()
    # values equal the sent ones (float32 on the wire, exactly representable here)
    np.testing.assert_array_equal(frames.position_mm, mats[:, :3, 3].astype(float))
    got = Rotation.from_quat(frames.quat_wxyz[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(got, mats[:, :3, :3], atol=1e-6)
    # the device's own timestamps survive (header: 32.32 fixed point)
    np.testing.assert_allclose(frames.device_frame, stamps, atol=1e-6, rtol=0)
    # host receive times: in order and on the injected clock, and t_s is that time
    assert np.all(np.diff(frames.t_s) >= 0)
    np.testing.assert_array_equal(frames.t_s, frames.host_time_s)
    assert src.ignored == 2


def test_non_rotation_matrix_is_an_invalid_frame(server: pyigtl.OpenIGTLinkServer) -> None:
    src = open_tracker(f"igtl://127.0.0.1:{server.port}/Tool")
    assert isinstance(src, IGTLSource)
    src.start()
    try:
        _wait(server.is_connected, "the client to connect")
        good = _matrices(1, seed=1)[0]
        sheared = good.copy()
        sheared[0, 1] += 0.5
        mirrored = good.copy()
        mirrored[:3, 0] *= -1  # det -1
        for m in (good, sheared, mirrored):
            server.send_message(pyigtl.TransformMessage(m, device_name="Tool"), wait=True)
        frames = _collect(src, 3)
    finally:
        src.close()
    assert frames.valid.tolist() == [True, False, False]
    assert np.isnan(frames.quat_wxyz[1:]).all()
    # the position of an invalid frame is still the received one
    np.testing.assert_array_equal(frames.position_mm[1], sheared[:3, 3].astype(float))


def test_read_without_messages_is_empty_and_close_is_idempotent() -> None:
    src = IGTLSource("127.0.0.1", _free_port(), "Tool")  # nobody listens there
    src.start()
    try:
        empty = src.read()
        assert len(empty) == 0 and empty.host_time_s is not None
        assert not src.connected
    finally:
        src.close()
        src.close()


@pytest.mark.parametrize(
    ("url", "problem"),
    [
        ("igtl://127.0.0.1:18944/", "device name"),
        ("igtl://127.0.0.1:99999/Tool", "port"),
        ("igtl://:18944/Tool", "no host"),
        ("igtl://host:1/a/b", "exactly one device"),
        ("igtl://host:1/" + "x" * 21, "20 bytes"),
        ("http://host:1/Tool", "expected igtl://"),
    ],
)
def test_bad_urls_are_refused_with_the_reason(url: str, problem: str) -> None:
    with pytest.raises(TrackerError, match=problem):
        IGTLSource.from_url(url)


def test_url_defaults() -> None:
    src = IGTLSource.from_url("igtl://tracker.local/Probe%20One")
    assert (src.host, src.port, src.device_name) == ("tracker.local", DEFAULT_PORT, "Probe One")


def test_invalid_status_in_v2_metadata_marks_the_frame(server: pyigtl.OpenIGTLinkServer) -> None:
    """PLUS Server (OpenIGTLink v3) sends the tool status as message metadata."""
    src = IGTLSource.from_url(f"igtl://127.0.0.1:{server.port}/ProbeToTracker")
    src.start()
    try:
        _wait(server.is_connected, "the client to connect")
        mats = _matrices(2, seed=3)
        for m, status in zip(mats, ("OK", "INVALID"), strict=True):
            msg = pyigtl.TransformMessage(m, device_name="ProbeToTracker")
            msg.header_version = 2
            msg.metadata = {"ProbeToTrackerTransformStatus": status}
            server.send_message(msg, wait=True)
        frames = _collect(src, 2)
    finally:
        src.close()
    assert frames.valid.tolist() == [True, False]
    np.testing.assert_array_equal(frames.position_mm, mats[:, :3, 3].astype(float))


def test_the_pyigtl_internal_we_rely_on_is_still_there() -> None:
    # IGTLSource replaces the client's incoming_messages dict under its lock, so that no
    # message is lost; pyproject.toml caps pyigtl, and this says when a new version moves it.
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=1, start_now=False)
    assert isinstance(client.incoming_messages, dict)
    with client.lock_incoming_messages:
        pass
