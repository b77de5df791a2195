"""The real SerialPhantom driver against the phantom simulator, through real ports."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import serial

from app.core.clock import SimClock
from app.core.kinematics import PhantomGeometry, forward_kinematics, inverse_kinematics
from app.hardware.phantom import (
    PhantomDisconnected,
    PhantomError,
    PhantomFault,
    PhantomLimitError,
    PhantomSimulator,
    PhantomTimeout,
    SerialPhantom,
    open_phantom,
)
from app.hardware.phantom import protocol as proto

pytestmark = pytest.mark.timeout(30)
G = PhantomGeometry()


@pytest.fixture
def rig(close_after: Callable[[Any], Any]) -> Callable[..., tuple[PhantomSimulator, SerialPhantom]]:
    """``rig(faults=...)`` → (simulator, driver) over ``socket://``, on one SimClock."""

    def make(faults: str | None = None, seed: int = 7, **kw: object):
        clock = SimClock()
        sim = close_after(PhantomSimulator(G, clock=clock, seed=seed, faults=faults))
        host, port = sim.serve_tcp()
        url = f"socket://{host}:{port}"
        return sim, close_after(SerialPhantom(url, G, clock=clock, reply_timeout_s=0.2, **kw))

    return make


def test_move_settle_and_achieved_pose(rig) -> None:
    sim, drv = rig()
    assert drv.identify() == "trackqa-sim fw1.0 trackqa-hexapod-6"
    assert drv.status().idle
    target = np.array([5.0, -10.0, 8.0, 1.0, 0.0, 5.0])
    drv.move_to(target)
    assert drv.status().moving  # the ACK comes at once, before the motion ends
    achieved = drv.wait_settled(timeout_s=30)
    # the achieved pose is FK of the encoders: the simulator's true pose to within the
    # encoder resolution, and off the command by the actuator error (a few hundredths)
    truth = sim.true_pose_at(sim.clock.now())[0]
    np.testing.assert_allclose(achieved, truth, atol=2e-3)
    err = np.abs(achieved - target)
    assert 1e-4 < err.max() < 0.2
    L_cmd = inverse_kinematics(G, target)
    L_real = sim.lengths_at(sim.clock.now())[0]
    assert np.all(np.abs(L_real - L_cmd) <= 3 * sim.actuator_error_mm + 1e-12)
    np.testing.assert_allclose(drv.read_lengths(), L_real, atol=sim.encoder_resolution_mm)
    np.testing.assert_allclose(drv.achieved_pose(), achieved, atol=1e-9)


def test_move_time_scales_with_speed(rig) -> None:
    for speed in (1.0, 10.0):
        sim, drv = rig()
        sim.speed = speed
        t0 = sim.clock.now()
        drv.move_to([10.0, 0, 0, 0, 0, 0])
        drv.wait_settled(30)
        L0, L1 = G.home_lengths_mm(), sim.lengths_at(sim.clock.now())[0]
        expected = (np.max(np.abs(L1 - L0)) / sim.strut_speed_mm_s + sim.accel_time_s) / speed
        # settled is seen at the first status poll after the move ends
        assert expected <= sim.clock.now() - t0 <= expected + 2 * drv.poll_interval_s + 1e-9


def test_out_of_range_pose_is_refused_with_no_byte_sent(rig) -> None:
    sim, drv = rig()
    drv.status()
    before = list(sim.received)
    with pytest.raises(PhantomLimitError, match=r"strut \d would be .* longer than the maximum"):
        drv.move_to([0.0, 0.0, 70.0, 0.0, 0.0, 0.0])
    with pytest.raises(PhantomLimitError):
        drv.check_reachable(np.array([[0, 0, 0, 0, 0, 0], [0, 0, 0, 30.0, 0, 0]]))
    assert list(sim.received) == before and sim.moves_received == 0


def test_simulator_refuses_out_of_stroke_lengths_itself(rig) -> None:
    # A second line of defence: a driver with a wrong geometry still cannot overdrive it.
    sim, drv = rig()
    drv._port.write(proto.encode_line("MOVE 300 197 197 197 197 197"))
    reply = proto.parse_reply(proto.decode_line(drv._port.read_until(b"\n")))
    assert reply == proto.ErrorReply(3, "strut 1 length 300.0000 outside stroke 150..256")
    assert sim.moves_received == 0


def test_stop_latches_until_reset(rig) -> None:
    sim, drv = rig()
    drv.move_to([10.0, 0, 0, 0, 0, 0])
    sim.clock.sleep(0.3)
    drv.stop()
    frozen = drv.read_lengths()
    sim.clock.sleep(5.0)
    st = drv.status()
    assert st.fault and st.fault_code == 1
    np.testing.assert_array_equal(drv.read_lengths(), frozen)  # it really stopped
    assert np.max(np.abs(frozen - inverse_kinematics(G, [10.0, 0, 0, 0, 0, 0]))) > 0.5
    with pytest.raises(PhantomFault, match="refused MOVE: latched fault 1"):
        drv.move_to([0.0, 0, 0, 0, 0, 0])
    with pytest.raises(PhantomFault):
        drv.home()
    with pytest.raises(PhantomFault) as e:
        drv.wait_settled(5)
    assert e.value.code == 1
    drv.reset()
    assert drv.status().idle
    drv.home()
    np.testing.assert_allclose(drv.wait_settled(30), np.zeros(6), atol=0.2)


def test_dropped_reply_is_retried(rig) -> None:
    sim, drv = rig(faults="drop@2")
    drv.identify()
    drv.move_to([0, 5.0, 0, 0, 0, 0])  # its ACK is dropped: resent, the retarget is harmless
    np.testing.assert_allclose(drv.wait_settled(30), [0, 5.0, 0, 0, 0, 0], atol=0.2)
    assert drv.retry_counts == {"timeout": 1, "checksum": 0}
    assert sim.moves_received == 2


def test_garbled_reply_is_retried(rig) -> None:
    sim, drv = rig(faults="garble@1")
    assert drv.identify().startswith("trackqa-sim")
    assert drv.retry_counts == {"timeout": 0, "checksum": 1}
    assert sim.commands_received == 2


def test_silent_phantom_times_out(rig) -> None:
    sim, drv = rig(faults="drop@2+", retries=2)
    drv.identify()
    with pytest.raises(PhantomTimeout, match="did not answer STATUS"):
        drv.status()
    assert sim.commands_received == 1 + 3


def test_persistent_garbling_is_a_protocol_error(rig) -> None:
    _, drv = rig(faults="garble@1+", retries=1)
    with pytest.raises(proto.ProtocolError, match="failed their checksum 2 times"):
        drv.status()


def test_stall_ends_in_a_settle_timeout(rig) -> None:
    _sim, drv = rig(faults="stall@1")
    drv.move_to([10.0, 0, 0, 0, 0, 0])
    with pytest.raises(PhantomTimeout, match="still moving after 20 s"):
        drv.wait_settled(20)
    assert drv.status().moving
    drv.stop()
    assert drv.status().fault_code == 1


def test_fault_code_is_reported(rig) -> None:
    _sim, drv = rig(faults="fault@2:3")
    drv.move_to([5.0, 0, 0, 0, 0, 0])
    drv.wait_settled(30)
    drv.move_to([10.0, 0, 0, 0, 0, 0])
    with pytest.raises(PhantomFault, match="phantom fault 3: limit switch") as e:
        drv.wait_settled(30)
    assert e.value.code == 3
    assert drv.status().fault_code == 3
    drv.reset()
    assert drv.status().idle


def test_disconnection_is_reported(rig) -> None:
    _, drv = rig(faults="disconnect@2")
    drv.identify()
    with pytest.raises(PhantomDisconnected, match="lost"):
        drv.status()


def test_driver_over_a_pty() -> None:
    clock = SimClock()
    with PhantomSimulator(G, clock=clock, seed=1) as sim:
        path = sim.serve_pty()
        with SerialPhantom(path, G, clock=clock, reply_timeout_s=0.5) as drv:
            assert drv.identify().startswith("trackqa-sim")
            drv.move_to([0, 0, 5.0, 0, 0, 2.0])
            np.testing.assert_allclose(drv.wait_settled(30), [0, 0, 5, 0, 0, 2], atol=0.2)


def test_loop_url_opens_and_the_echo_is_refused() -> None:
    # loop:// echoes the command back: a good checksum but no valid reply.
    with (
        SerialPhantom("loop://", G, reply_timeout_s=0.2) as drv,
        pytest.raises(proto.ProtocolError, match="malformed STATUS reply 'STATUS'"),
    ):
        drv.status()


def test_open_phantom_sim_and_errors() -> None:
    clock = SimClock()
    ph = open_phantom("sim://?seed=3&faults=garble@1", clock=clock)
    try:
        assert isinstance(ph, SerialPhantom) and ph.url.startswith("socket://127.0.0.1:")
        assert ph.simulator is not None and ph.simulator.clock is clock
        ph.identify()
        assert ph.retry_counts["checksum"] == 1
    finally:
        ph.close()
    with pytest.raises(PhantomDisconnected, match="cannot open phantom port"):
        open_phantom("socket://127.0.0.1:1", allowed_hosts=["127.0.0.1"])
    with pytest.raises(PhantomError, match="speed applies only"):
        open_phantom("/dev/ttyUSB7", speed=5.0)
    with pytest.raises(ValueError, match="bad fault 'explode@1'"):
        open_phantom("sim://?faults=explode@1")


def test_fk_of_simulated_history_is_consistent() -> None:
    clock = SimClock()
    sim = PhantomSimulator(G, clock=clock, seed=2, actuator_error_mm=0.0)
    L = np.round(inverse_kinematics(G, [3.0, 0, 0, 0, 2.0, 0]), 4)  # as on the wire
    assert sim.handle_line(proto.encode_line(proto.format_command("MOVE", L))) == (
        proto.encode_line("ACK MOVE")
    )
    clock.sleep(10.0)
    t = np.array([0.0, clock.now()])
    poses = sim.true_pose_at(t)
    np.testing.assert_allclose(poses[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(poses[1], forward_kinematics(G, L), atol=1e-9)
    np.testing.assert_allclose(poses[1], [3.0, 0, 0, 0, 2.0, 0], atol=1e-3)


def test_serial_exception_on_write_is_a_disconnection(rig) -> None:
    _, drv = rig()
    drv._port.close()
    with pytest.raises(PhantomDisconnected):
        drv.status()
    assert isinstance(drv._port, serial.SerialBase)


def test_vendor_drivers_are_found_by_scheme() -> None:
    from app.hardware import phantom as pkg

    with pytest.raises(PhantomError, match=r"no phantom driver for acme://; use sim://"):
        open_phantom("acme://10.0.0.5")
    clock = SimClock()
    sim = PhantomSimulator(G, clock=clock)
    host, port = sim.serve_tcp()
    pkg.DRIVERS["labrig"] = lambda url, geometry, clk: SerialPhantom(
        f"socket://{host}:{port}", geometry, clock=clk
    )
    try:
        with open_phantom("labrig://bench-2", clock=clock, allowed_hosts=["bench-2"]) as ph:
            assert ph.identify().startswith("trackqa-sim")
    finally:
        del pkg.DRIVERS["labrig"]
        sim.close()


@pytest.mark.parametrize(
    ("raw", "reply"),
    [
        (b"STATUS*00\n", "ERR 1 checksum mismatch"),
        (b"STATUS\n", "ERR 2 line 'STATUS' has no checksum suffix"),
        (proto.encode_line("JUMP"), "ERR 2 unknown command 'JUMP'"),
        (proto.encode_line("MOVE 1 2 3"), "ERR 2 MOVE: expected 6 strut lengths, got 3"),
        (proto.encode_line("MOVE 200 200 200 200 200 nan"), "ERR 2 MOVE: strut 6 length 'nan'"),
        (b"X" * 300 + b"\n", "ERR 5 line too long"),
        (b"Y" * 300, "ERR 5 line too long"),  # no newline at all
    ],
)
def test_simulator_answers_bad_commands_with_error_codes(rig, raw: bytes, reply: str) -> None:
    sim, drv = rig()
    drv._port.write(raw)
    body = proto.decode_line(drv._port.read_until(b"\n"))
    assert body.startswith(reply)
    assert drv.status().idle  # and carries on
    assert sim.moves_received == 0


def test_disconnection_over_a_pty_is_reported() -> None:
    clock = SimClock()
    sim = PhantomSimulator(G, clock=clock, faults="disconnect@2")
    with sim, SerialPhantom(sim.serve_pty(), G, clock=clock, reply_timeout_s=0.3) as drv:
        drv.identify()
        with pytest.raises(PhantomDisconnected, match="lost"):
            drv.status()


def test_a_pty_whose_far_end_is_gone_is_reported_as_disconnected() -> None:
    # termios.error (not an OSError) from a hung-up pty must not escape as itself
    master, slave = os.openpty()
    drv = SerialPhantom(os.ttyname(slave), G, clock=SimClock(), reply_timeout_s=0.2)
    os.close(master)
    try:
        with pytest.raises(PhantomDisconnected, match="lost"):
            drv.status()
    finally:
        drv.close()
        os.close(slave)


def test_limit_errors_are_phantom_errors_and_value_errors(rig) -> None:
    from app.core.kinematics import PhantomLimitError as CoreLimitError

    _, drv = rig()
    with pytest.raises(PhantomError) as e:
        drv.move_to([0, 0, 0, 0, 30.0, 0])
    assert isinstance(e.value, PhantomLimitError) and isinstance(e.value, CoreLimitError)
    assert isinstance(e.value, ValueError) and e.value.strut >= 1 and e.value.pose_index == 0
