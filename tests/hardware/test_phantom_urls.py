"""Phantom URLs: only sim://, local serial devices and listed network hosts are opened.

The attacks of a hostile phantom URL, performed for real: pyserial's ``spy://`` handler
writing a file, ``socket://`` to a host nobody listed, a remote that answers with another
protocol's banner. Refused URLs must never reach ``serial.serial_for_url``; the tests that
name non-loopback hosts replace it with a tripwire, so no packet can leave this machine
even if the check regressed.
"""

from __future__ import annotations

import socket
import threading
from pathlib import Path

import pytest
import serial

from app.core.clock import SimClock
from app.hardware.phantom import (
    PhantomSimulator,
    PhantomUrlError,
    SerialPhantom,
    check_phantom_url,
    open_phantom,
)
from app.hardware.phantom import protocol as proto
from app.hardware.phantom.urls import parse_host_entry, parse_host_list
from app.settings import Settings

ALLOWED = [
    "sim://",
    "sim",
    "sim://?seed=3&faults=garble@1",
    "/dev/ttyUSB0",
    "/dev/ttyACM1",
    "/dev/ttyS0",
    "/dev/tty.usbserial-1420",
    "/dev/serial/by-id/usb-FTDI_FT232R_USB_UART_A9XYZ-if00-port0",
    "/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0-port0",
    "COM3",
    "COM12",
]
REFUSED = {
    # pyserial's own handlers
    "spy:///dev/null?file=/tmp/x": "spy:// handler is not allowed",
    "spy://socket://127.0.0.1:9": "spy:// handler is not allowed",
    "loop://": "loop:// handler is not allowed",
    "loop://?logging=debug": "loop:// handler is not allowed",
    "alt:///dev/ttyUSB0?class=PosixPollSerial": "alt:// handler is not allowed",
    "hwgrep://.*": "hwgrep:// handler is not allowed",
    "hwgrep://0403:6001": "hwgrep:// handler is not allowed",
    "cp2110://0001:0004:00": "cp2110:// handler is not allowed",
    "SPY:///dev/null?file=/tmp/x": "spy:// handler is not allowed",
    # network phantoms to hosts nobody listed, or with options
    "socket://10.255.255.1:80": "phantom host '10.255.255.1' is not in TRACKQA_PHANTOM_HOSTS",
    "rfc2217://192.168.1.20:4001": "phantom host '192.168.1.20' is not in",
    "socket://127.0.0.1:80?logging=debug": "take no options",
    "rfc2217://127.0.0.1:2217?ign_set_control&timeout=1": "take no options",
    "socket://user@127.0.0.1:80": "no user name or password",
    "socket://127.0.0.1": "needs a port",
    "socket://127.0.0.1:0": "the port must be a number in 1..65535",
    "socket://127.0.0.1:99999": "the port must be a number in 1..65535",
    "socket://127.0.0.1:80/x": "take no path",
    "socket://:80": "needs a host",
    # files and devices that are not serial ports
    "/etc/passwd": "is not an allowed serial device",
    "/dev/sda": "is not an allowed serial device",
    "/dev/tty": "is not an allowed serial device",
    "/dev/ttyUSB0/../../etc/passwd": "may not contain '..'",
    "/dev/serial/by-id/../../sda": "may not contain '..'",
    "./trackqa.db": "is not an allowed serial device",
    "trackqa.db": "is not an allowed serial device",
    "file:///etc/passwd": "no phantom driver for file://",
    "http://127.0.0.1:8000/": "no phantom driver for http://",
    "COM0": "is not an allowed serial device",
    "/dev/ttyUSB0 ": "contains U+0020",
    "/dev/ttyUSB0\x00": "contains U+0000",
    "/dev/tty\u00e9": "contains U+00E9",
    "": "empty",
    "x" * 301: "longer than 300",
    # the simulator's own options only
    "sim://?file=/tmp/x": "option 'file' is not allowed",
    "sim://?seed=abc": "seed must be a non-negative integer",
    "sim://?faults=explode@1": "bad fault 'explode@1'",
    "sim://evil.example": "takes no host or path",
    "sim:/x": "written sim://",
}


@pytest.fixture
def tripwire(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Replace pyserial's opener: a refused URL must never get this far."""
    calls: list[str] = []

    def refuse(url: str, *a: object, **kw: object) -> None:
        calls.append(url)
        raise AssertionError(f"serial_for_url({url!r}) was called")

    monkeypatch.setattr(serial, "serial_for_url", refuse)
    return calls


@pytest.mark.parametrize("url", ALLOWED)
def test_allowed_urls_pass(url: str) -> None:
    assert check_phantom_url(url) == url


@pytest.mark.parametrize(("url", "message"), list(REFUSED.items()))
def test_refused_urls_name_the_reason(url: str, message: str) -> None:
    with pytest.raises(PhantomUrlError) as info:
        check_phantom_url(url)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(("url", "message"), list(REFUSED.items()))
def test_open_phantom_refuses_before_opening(url: str, message: str, tripwire: list[str]) -> None:
    with pytest.raises(PhantomUrlError) as info:
        open_phantom(url, allowed_hosts=[])
    assert message in str(info.value)
    assert tripwire == []


def test_listed_hosts_and_ports() -> None:
    ok = ["127.0.0.1", "rig-2.local:4001", "[::1]:5000"]
    assert check_phantom_url("socket://127.0.0.1:9000", ok)
    assert check_phantom_url("rfc2217://RIG-2.local:4001", ok)
    assert check_phantom_url("socket://[::1]:5000", ok)
    with pytest.raises(PhantomUrlError, match=r"'rig-2\.local' is not in"):
        check_phantom_url("socket://rig-2.local:4002", ok)  # listed with another port
    with pytest.raises(PhantomUrlError, match=r"'::1' is not in"):
        check_phantom_url("socket://[::1]:5001", ok)
    with pytest.raises(PhantomUrlError, match=r"'127\.0\.0\.2' is not in"):
        check_phantom_url("socket://127.0.0.2:9000", ok)
    # the same address written another way is the same host
    assert check_phantom_url("socket://[0:0:0:0:0:0:0:1]:5000", ok)
    assert parse_host_entry("[::1]:5000") == ("::1", 5000)
    assert parse_host_entry(" Rig.Local ") == ("rig.local", None)
    with pytest.raises(PhantomUrlError, match="port must be a number"):
        parse_host_list("rig:0")
    with pytest.raises(PhantomUrlError, match="not a host name"):
        parse_host_list("bad_host!")


def test_settings_read_the_host_list(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("TRACKQA_PHANTOM_HOSTS", raising=False)
    assert Settings().phantom_hosts == []  # empty by default: no network phantoms
    monkeypatch.setenv("TRACKQA_PHANTOM_HOSTS", "127.0.0.1, rig-2.local:4001")
    assert Settings().phantom_hosts == ["127.0.0.1", "rig-2.local:4001"]
    monkeypatch.setenv("TRACKQA_PHANTOM_HOSTS", "rig:http")
    with pytest.raises(ValueError, match="port must be a number"):
        Settings()


def test_spy_url_cannot_write_a_file(tmp_path: Path) -> None:
    # The real attack: spy:// logs every byte to ?file=, creating or truncating it.
    target = tmp_path / "trackqa.db"
    target.write_bytes(b"SQLite format 3\x00" + b"x" * 1000)
    before = target.read_bytes()
    victim = tmp_path / "new-file"
    for url in (f"spy:///dev/null?file={target}", f"spy://loop://?file={victim}"):
        with pytest.raises(PhantomUrlError, match="spy:// handler is not allowed"):
            open_phantom(url)
    assert target.read_bytes() == before
    assert not victim.exists()


def _listener() -> tuple[socket.socket, int]:
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(0.5)
    return srv, srv.getsockname()[1]


def test_unlisted_host_is_not_connected(monkeypatch: pytest.MonkeyPatch) -> None:
    # A real listener on loopback, not in the list: it must never see a connection.
    monkeypatch.delenv("TRACKQA_PHANTOM_HOSTS", raising=False)
    srv, port = _listener()
    try:
        with pytest.raises(PhantomUrlError, match=r"'127\.0\.0\.1' is not in TRACKQA_"):
            open_phantom(f"socket://127.0.0.1:{port}")
        with pytest.raises(TimeoutError):
            srv.accept()
        # the environment's list is the default; an explicit list replaces it
        monkeypatch.setenv("TRACKQA_PHANTOM_HOSTS", "127.0.0.1")
        with pytest.raises(PhantomUrlError, match=r"'127\.0\.0\.1' is not in"):
            open_phantom(f"socket://127.0.0.1:{port}", allowed_hosts=["rig.local"])
        with pytest.raises(TimeoutError):
            srv.accept()
    finally:
        srv.close()


def test_listed_host_reaches_the_real_simulator(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = SimClock()
    sim = PhantomSimulator(clock=clock, seed=1)
    host, port = sim.serve_tcp("127.0.0.1", 0)
    try:
        monkeypatch.setenv("TRACKQA_PHANTOM_HOSTS", f"{host}:{port}")
        with open_phantom(f"socket://{host}:{port}", clock=clock) as ph:
            assert ph.identify().startswith("trackqa-sim")
            ph.move_to([1.0, 0, 0, 0, 0, 0])
            assert sim.commands_received >= 2
    finally:
        sim.close()


def _banner_server(reply: bytes) -> tuple[socket.socket, int, threading.Thread]:
    """A local service that answers every line with another protocol's reply."""
    srv, port = _listener()
    srv.settimeout(5.0)

    def serve() -> None:
        try:
            conn, _ = srv.accept()
        except OSError:
            return
        with conn:
            conn.settimeout(5.0)
            try:
                while conn.recv(256):
                    conn.sendall(reply)
            except OSError:
                pass

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    return srv, port, t


@pytest.mark.parametrize(
    "reply",
    [
        b"HTTP/1.1 400 Bad Request\r\nContent-Type: text/html\r\nX-Secret: hunter2\r\n\r\n",
        b"SSH-2.0-OpenSSH_9.2p1 Debian-2+deb12u3 internal-build-host\r\n",
        b"secret-config-value " * 30,
        b"\x00\xff\x1b[31mbinary junk that goes on and on\n",
    ],
)
def test_failure_reasons_quote_only_a_short_excerpt(reply: bytes) -> None:
    srv, port, t = _banner_server(reply)
    try:
        url = f"socket://127.0.0.1:{port}"
        ph = open_phantom(url, allowed_hosts=["127.0.0.1"])
        try:
            ph.retries = 0
            with pytest.raises(proto.ProtocolError) as info:
                ph.identify()
        finally:
            ph.close()
    finally:
        srv.close()
        t.join(5)
    message = str(info.value)
    assert "Bad Request" not in message and "hunter2" not in message
    assert "OpenSSH_9" not in message and "secret-config-value secret" not in message
    quoted = message.split("'")[1] if "'" in message else ""
    assert len(quoted) <= proto.EXCERPT_CHARS + 3  # the excerpt and its "..."
    assert message.isprintable()


def test_excerpt_is_short_and_printable() -> None:
    assert proto.excerpt(b"STATUS") == "'STATUS'"
    assert proto.excerpt("HTTP/1.1 400 Bad Request") == "'HTTP/1.1 400 Bad...'"
    assert proto.excerpt(b"\x00\x1b[31m'\\") == "'??[31m??'"
    # an ERR reply that passed its checksum keeps a short reason
    body = "ERR 3 " + "x" * 200
    reply = proto.parse_reply(body)
    assert isinstance(reply, proto.ErrorReply)
    assert len(reply.message) == proto.MAX_QUOTED_MESSAGE


def test_serial_phantom_still_opens_what_it_is_given() -> None:
    # The low-level driver is not the gate (tests and the simulator use it directly);
    # open_phantom and the API are.
    with SerialPhantom("loop://", reply_timeout_s=0.1) as drv:
        assert drv.url == "loop://"
