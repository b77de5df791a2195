"""Motion phantoms: the ``Phantom`` interface, the serial driver and the simulator.

``open_phantom(url)`` is the one entry point:

* ``sim://`` starts a :class:`PhantomSimulator` in this process behind a real local TCP
  socket and connects the real :class:`SerialPhantom` to it through
  ``socket://127.0.0.1:PORT``, so demos exercise the real driver. Query options:
  ``sim://?faults=drop@3,stall@2&seed=1``.
* a local serial device (``/dev/ttyUSB0``, ``COM3``) or ``socket://host:port`` /
  ``rfc2217://host:port`` goes to ``serial.serial_for_url``.

Every URL is first checked by :func:`~app.hardware.phantom.urls.check_phantom_url`:
pyserial's other handlers (``spy://`` writes files, ``loop://``, ...) and URL options are
refused, and a network phantom must be on a host in ``allowed_hosts`` (by default
``TRACKQA_PHANTOM_HOSTS``).

A vendor driver is one new module, ``app/hardware/phantom/driver_<scheme>.py``, with a
class implementing :class:`Phantom` and a function ``open_url(url, geometry, clock) ->
Phantom``; URLs ``<scheme>://...`` then reach it (``hexamotion://10.0.0.5`` →
``driver_hexamotion``). Code that builds its own drivers can also register a factory in
:data:`DRIVERS`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Collection
from urllib.parse import unquote, urlsplit

from app.core.clock import Clock
from app.core.kinematics import PhantomGeometry
from app.hardware.phantom import base
from app.hardware.phantom.base import *  # noqa: F403  (the interface, re-exported as listed there)
from app.hardware.phantom.base import Phantom, PhantomError
from app.hardware.phantom.serial_driver import SerialPhantom
from app.hardware.phantom.simulator import PhantomSimulator, parse_faults
from app.hardware.phantom.urls import (
    ALLOWED_FORMS,
    PhantomUrlError,
    check_phantom_url,
    hosts_from_environment,
)

__all__ = [
    "DRIVERS",
    "PhantomSimulator",
    "PhantomUrlError",
    "SerialPhantom",
    "check_phantom_url",
    "is_simulated",
    "open_phantom",
]
__all__ += base.__all__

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
    allowed_hosts: Collection[str] | None = None,
) -> Phantom:
    """Open a phantom by URL, after :func:`check_phantom_url` accepted it.

    ``speed`` divides the simulator's move times (``sim://`` only; on top of whatever
    ``clock`` does). ``clock`` is what the driver waits on. The simulated phantom keeps its
    simulator as ``phantom.simulator`` (the ``sim:`` tracker observes its true motion),
    and closing the phantom shuts the simulator down. ``allowed_hosts`` lists the hosts a
    network phantom may be on; ``None`` means ``TRACKQA_PHANTOM_HOSTS``.
    """
    if allowed_hosts is None:
        allowed_hosts = hosts_from_environment()
    check_phantom_url(url, allowed_hosts)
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
            raise PhantomUrlError(
                f"no phantom driver for {scheme}://; use {ALLOWED_FORMS}"
            ) from None
        return module.open_url(url, geometry, clock)
    return SerialPhantom(url, geometry, clock=clock)


#: URL schemes that pyserial's serial_for_url handles itself
_PYSERIAL_SCHEMES = frozenset({"socket", "loop", "rfc2217", "spy", "hwgrep", "alt", "cp2110"})
