"""The push hub and the ``push:`` tracker source: order, time mapping, provenance, overflow."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.clock import SimClock
from app.core.data import FrameSet
from app.hardware.trackers import TrackerError, TrackerSource, open_tracker
from app.hardware.trackers.push import PushHub, PushSource
from app.importers.push import parse_push_batch

WALL_NOW_S = 1_700_000_010.0


def _batch(t_s: np.ndarray, received_at_s: float, device_frame: bool = False) -> FrameSet:
    """A real validated batch, as the endpoint appends it (x_mm carries the device time)."""
    frames = [
        {"t_s": float(t), "x_mm": float(t), "y_mm": 2.0, "z_mm": 3.0,
         "qw": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0,
         **({"device_frame": 100 + i} if device_frame else {})}
        for i, t in enumerate(t_s)
    ]  # fmt: skip
    return parse_push_batch({"frames": frames}, received_at_s=received_at_s)


def _source(hub: PushHub, clock_s: float = 500.0, device_id: int = 7) -> PushSource:
    return PushSource(hub, device_id, clock=SimClock(clock_s), wall_clock=lambda: WALL_NOW_S)


def test_hub_keeps_order_per_device_and_refuses_overflow_without_dropping() -> None:
    hub = PushHub(max_frames=10)
    hub.append(1, _batch(np.arange(4) * 0.1, 1.0))
    hub.append(2, _batch(np.arange(3) * 0.1 + 50.0, 1.0))
    assert hub.append(1, _batch(np.arange(4) * 0.1 + 1.0, 2.0)) == 8
    with pytest.raises(
        OverflowError, match="11 frames would be waiting for device 2, more than 10"
    ):
        hub.append(2, _batch(np.arange(8) * 0.1 + 60.0, 3.0))
    assert hub.last_t_s(2) == pytest.approx(50.2)  # the refused batch did not count
    got = hub.read(1)
    np.testing.assert_array_equal(got.t_s, np.r_[np.arange(4) * 0.1, np.arange(4) * 0.1 + 1.0])
    np.testing.assert_array_equal(got.host_time_s, [1.0] * 4 + [2.0] * 4)
    # what was accepted before the refusal is all still there
    np.testing.assert_array_equal(hub.read(2).t_s, np.arange(3) * 0.1 + 50.0)
    assert len(hub.read(1)) == 0 and len(hub.read(2)) == 0
    assert hub.append(2, _batch(np.arange(8) * 0.1 + 60.0, 3.0)) == 8  # room again


def test_source_maps_device_time_by_one_offset_and_keeps_provenance() -> None:
    hub = PushHub()
    src = _source(hub)
    assert isinstance(src, TrackerSource)
    with pytest.raises(TrackerError, match="before start"):
        src.read()
    early = np.arange(5) * 0.02 + 10.0
    hub.append(7, _batch(early, WALL_NOW_S - 60.0))
    hub.append(8, _batch(np.arange(3) * 0.02, WALL_NOW_S - 60.0))  # another device
    src.start()
    # frames pushed before the session are set aside and counted, never recorded
    assert src.n_set_aside == 5 and src.set_aside_t_s == (10.0, 10.08)
    assert len(src.read()) == 0 and src.offset_s is None

    dev1 = np.arange(10) * 0.02 + 11.0  # device clock
    dev2 = np.arange(10) * 0.02 + 11.2
    hub.append(7, _batch(dev1, WALL_NOW_S - 3.0))
    hub.append(7, _batch(dev2, WALL_NOW_S - 2.0))  # the newest frame arrived 2 s ago
    first = src.read()
    # receipt on the runner clock = 500 - 2 = 498 s; device time of the newest frame 11.38 s
    expected_offset = (500.0 - (WALL_NOW_S - (WALL_NOW_S - 2.0))) - dev2[-1]
    assert src.offset_s == expected_offset
    assert src.offset_s == pytest.approx(498.0 - 11.38, abs=1e-12)
    dev = np.r_[dev1, dev2]
    np.testing.assert_array_equal(first.t_s, dev + expected_offset)
    np.testing.assert_array_equal(first.device_frame, dev)  # the device's own time, exact
    np.testing.assert_array_equal(first.position_mm[:, 0], dev)  # the pose of that frame
    np.testing.assert_array_equal(
        first.host_time_s, [WALL_NOW_S - 3.0] * 10 + [WALL_NOW_S - 2.0] * 10
    )
    np.testing.assert_allclose(np.diff(first.t_s), 0.02, atol=1e-9)  # spacing kept

    # later frames keep the same offset, however late they arrived
    dev3 = np.arange(4) * 0.02 + 11.4
    hub.append(7, _batch(dev3, WALL_NOW_S - 30.0, device_frame=True))
    later = src.read()
    assert src.offset_s == expected_offset
    np.testing.assert_array_equal(later.t_s, dev3 + expected_offset)
    # a batch that carried its own device_frame keeps it: it is the device's raw stamp
    np.testing.assert_array_equal(later.device_frame, [100, 101, 102, 103])
    assert later.t_s[0] > first.t_s[-1]
    assert src.audit_detail() == {
        "device_id": 7, "offset_s": expected_offset, "n_frames_read": 24,
        "n_set_aside": 5, "set_aside_t_s": [10.0, 10.08],
    }  # fmt: skip
    src.close()
    # the other device's frames were never touched
    np.testing.assert_array_equal(hub.read(8).t_s, np.arange(3) * 0.02)


def test_times_stay_strictly_increasing_below_the_clock_resolution() -> None:
    hub = PushHub()
    src = _source(hub, clock_s=4.0e6)  # a runner clock far from zero: coarse float steps
    src.start()
    dev = 1.0 + np.arange(6) * 1e-11  # closer than the resolution near 4e6 s (~5e-10 s)
    hub.append(7, FrameSet(
        t_s=dev, position_mm=np.zeros((6, 3)), quat_wxyz=np.tile([1.0, 0, 0, 0], (6, 1)),
        valid=np.ones(6, dtype=bool), host_time_s=np.full(6, WALL_NOW_S),
    ))  # fmt: skip
    got = src.read()
    assert np.all(np.diff(got.t_s) > 0)
    assert np.all(np.abs(got.t_s - (dev + src.offset_s)) < 1e-8)  # moved by float steps only
    np.testing.assert_array_equal(got.device_frame, dev)
    src.close()


def test_one_reader_per_device_and_open_tracker_needs_a_hub() -> None:
    hub = PushHub()
    first = open_tracker("push:", push_hub=hub, device_id=3, clock=SimClock())
    assert isinstance(first, PushSource) and first.device_id == 3
    first.start()
    second = open_tracker("push:polaris-room-2", push_hub=hub, device_id=3, clock=SimClock())
    with pytest.raises(TrackerError, match="already being recorded by another session"):
        second.start()
    open_tracker("push:", push_hub=hub, device_id=4).start()  # another device is free
    first.close()
    second.start()  # free again once the first source closed
    second.close()
    with pytest.raises(TrackerError, match="needs the service's push hub"):
        open_tracker("push:", device_id=3)
    with pytest.raises(TrackerError, match="needs the service's push hub"):
        open_tracker("push:", push_hub=hub)
    with pytest.raises(
        TrackerError,
        match=r"expected sim:<preset>, igtl://host:port/Device, ndi://host:port\?rom=tool\.rom "
        r"or push:",
    ):
        open_tracker("pull:")
