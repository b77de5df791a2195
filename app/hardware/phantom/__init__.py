"""Motion phantoms: the ``Phantom`` interface, the serial driver and the simulator.

``open_phantom(url)`` is the one entry point:

* ``sim://`` starts a :class:`PhantomSimulator` in this process behind a real local TCP
  socket and connects the real :class:`SerialPhantom` to it through
  ``socket://127.0.0.1:PORT``, so demos exercise the real driver. Query options:
  ``sim://?faults=drop@3,stall@2&seed=1``.
* anything else (``/dev/ttyUSB0``, ``socket://host:port``, ``loop://``, a pty path) goes to
  ``serial.serial_for_url``.

A vendor driver is one new module, ``app/hardware/phantom/driver_<scheme>.py``, with a
class implementing :class:`Phantom` and a function ``open_url(url, geometry, clock) ->
Phantom``; URLs ``<scheme>://...`` then reach it (``hexamotion://10.0.0.5`` →
``driver_hexamotion``). Code that builds its own drivers can also register a factory in
:data:`DRIVERS`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from urllib.parse import unquote, urlsplit

from app.core.clock import Clock
from app.core.kinematics import PhantomGeometry
from app.hardware.phantom.base import (
    FAULT_CODES,
    KinematicsError,
    Phantom,
    PhantomDisconnected,
    PhantomError,
    PhantomFault,
    PhantomLimitError,
    PhantomStatus,
    PhantomTimeout,
)
from app.hardware.phantom.serial_driver import SerialPhantom
from app.hardware.phantom.simulator import PhantomSimulator, parse_faults

__all__ = [
    "DRIVERS",
    "FAULT_CODES",
    "KinematicsError",
    "Phantom",
    "PhantomDisconnected",
    "PhantomError",
    "PhantomFault",
    "PhantomLimitError",
    "PhantomSimulator",
    "PhantomStatus",
    "PhantomTimeout",
    "SerialPhantom",
    "is_simulated",
    "open_phantom",
]

#: URL scheme → factory ``(url, geometry, clock) -> Phantom`` for vendor drivers.
DRIVERS: dict[str, Callable[[str, PhantomGeometry, Clock | None], Phantom]] = {}


def _query(url: str) -> dict[str, str]:
    """``?a=1&b=x`` as a dict; '+' stays '+' (it is part of the fault syntax)."""
    out: dict[str, str] = {}
    for part in filter(None, urlsplit(url).query.split("&")):
        key, _, value = part.partition("=")
        out[unquote(key)] = unquote(value)
    return out


def is_simulated(url: str) -> bool:
    return url.startswith("sim://") or url == "sim"


def open_phantom(
    url: str,
    geometry: PhantomGeometry | None = None,
    speed: float = 1.0,
    clock: Clock | None = None,
) -> Phantom:
    """Open a phantom by URL.

    ``speed`` divides the simulator's move times (``sim://`` only; on top of whatever
    ``clock`` does). ``clock`` is what the driver waits on. The simulated phantom keeps its
    simulator as ``phantom.simulator`` (the ``sim:`` tracker observes its true motion),
    and closing the phantom shuts the simulator down.
    """
    geometry = geometry or PhantomGeometry()
    if is_simulated(url):
        query = _query(url)
        try:
            seed = int(query["seed"]) if query.get("seed") else None
        except ValueError:
            raise ValueError(f"{url}: seed must be an integer") from None
        unknown = sorted(set(query) - {"seed", "faults"})
        if unknown:
            raise ValueError(f"{url}: unknown option {unknown[0]!r} (known: seed, faults)")
        faults = parse_faults(query.get("faults"))
        sim = PhantomSimulator(geometry, speed=speed, clock=clock, seed=seed, faults=faults)
        host, port = sim.serve_tcp("127.0.0.1", 0)
        try:
            phantom = SerialPhantom(f"socket://{host}:{port}", geometry, clock=sim.clock)
        except PhantomError:
            sim.close()
            raise
        phantom.simulator = sim
        phantom.on_close = sim.close
        return phantom
    if speed != 1.0:
        raise PhantomError("speed applies only to the simulated phantom (sim://)")
    scheme = urlsplit(url).scheme
    if scheme in DRIVERS:
        return DRIVERS[scheme](url, geometry, clock)
    if scheme and scheme not in _PYSERIAL_SCHEMES and scheme.isidentifier():
        try:
            module = importlib.import_module(f"app.hardware.phantom.driver_{scheme}")
        except ModuleNotFoundError as exc:
            if exc.name != f"app.hardware.phantom.driver_{scheme}":
                raise
            raise PhantomError(
                f"no phantom driver for {scheme}:// (expected app/hardware/phantom/"
                f"driver_{scheme}.py); serial ports are /dev/..., socket://, loop://"
            ) from None
        return module.open_url(url, geometry, clock)
    return SerialPhantom(url, geometry, clock=clock)


#: URL schemes that pyserial's serial_for_url handles itself
_PYSERIAL_SCHEMES = frozenset({"socket", "loop", "rfc2217", "spy", "hwgrep", "alt", "cp2110"})
