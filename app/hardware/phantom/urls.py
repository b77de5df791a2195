"""Which phantom URLs the service may open.

``serial.serial_for_url`` is far more than a serial port: its ``spy://`` handler writes a
log to any file named in ``?file=``, ``socket://`` connects to any host, and ``loop://``,
``alt://``, ``hwgrep://`` and ``cp2110://`` open other things again. A phantom's URL comes
from a web form, so it is checked here before anything is opened. Allowed are:

* ``sim://``, with only the simulator's own options ``seed`` and ``faults``;
* a local serial device: ``/dev/tty*``, ``/dev/serial/by-id/*`` (or ``by-path``), ``COMn``;
* ``socket://HOST:PORT`` and ``rfc2217://HOST:PORT`` to a host an administrator listed
  (``TRACKQA_PHANTOM_HOSTS``, empty by default: no network phantoms at all);
* ``SCHEME://HOST[:PORT]`` for an installed vendor driver (``driver_<scheme>.py`` or a
  registered factory), again only to a listed host.

Everything else, and every pyserial URL option (``?logging=``, ``?file=``, ...), is refused
with :class:`PhantomUrlError` before a byte is sent or a file is touched.
"""

from __future__ import annotations

import importlib.util
import ipaddress
import os
import re
from collections.abc import Collection, Iterable
from urllib.parse import unquote, urlsplit

from app.hardware.phantom.base import PhantomError

ENV_HOSTS = "TRACKQA_PHANTOM_HOSTS"
MAX_URL_LENGTH = 300
ALLOWED_FORMS = (
    "sim://, a local serial device (/dev/tty*, /dev/serial/by-id/*, COMn), or "
    f"socket://HOST:PORT or rfc2217://HOST:PORT to a host listed in {ENV_HOSTS}"
)
NETWORK_SCHEMES = frozenset({"socket", "rfc2217"})
#: pyserial's other URL handlers: each opens something no web form should reach.
PYSERIAL_ONLY_SCHEMES = frozenset({"loop", "spy", "hwgrep", "alt", "cp2110"})
SIM_OPTIONS = frozenset({"seed", "faults"})

_TTY_RE = re.compile(r"/dev/tty[A-Za-z0-9_.\-]{1,64}")
_BY_ID_RE = re.compile(r"/dev/serial/by-(?:id|path)/[A-Za-z0-9_.:+\-]{1,200}")
_COM_RE = re.compile(r"COM[1-9][0-9]{0,2}", re.IGNORECASE)
_LABEL = r"[a-z0-9](?:[a-z0-9-]{0,61}[a-z0-9])?"
_HOSTNAME_RE = re.compile(rf"(?=.{{1,253}}$){_LABEL}(?:\.{_LABEL})*")
_SCHEME_RE = re.compile(r"[a-z][a-z0-9]{0,30}")


class PhantomUrlError(PhantomError, ValueError):
    """A phantom URL the service refuses to open (a ValueError too: it is bad input)."""


def _host_key(host: str) -> str:
    """A comparable form of a host: the canonical address of an IP, a lower-case name."""
    host = host.strip().lower().removeprefix("[").removesuffix("]")
    try:
        return str(ipaddress.ip_address(host))
    except ValueError:
        pass
    if not _HOSTNAME_RE.fullmatch(host):
        raise PhantomUrlError(f"{host[:60]!r} is not a host name or IP address")
    return host


def parse_host_entry(entry: str) -> tuple[str, int | None]:
    """``host``, ``host:port``, ``[v6]`` or ``[v6]:port`` as (canonical host, port | None)."""
    text = entry.strip()
    if not text:
        raise PhantomUrlError("empty entry in the phantom host list")
    port: int | None = None
    if text.startswith("["):
        host, _, rest = text[1:].partition("]")
        if rest:
            if not rest.startswith(":"):
                raise PhantomUrlError(f"phantom host entry {entry[:60]!r}: expected [v6]:port")
            port = _port(rest[1:], entry)
    elif text.count(":") == 1:
        host, _, port_text = text.partition(":")
        port = _port(port_text, entry)
    else:
        host = text  # a name, an IPv4 address or a bare IPv6 address
    return _host_key(host), port


def _port(text: str, where: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        raise PhantomUrlError(f"{where[:60]!r}: the port must be a number in 1..65535")
    return int(text)


def parse_host_list(value: str | Iterable[str]) -> tuple[str, ...]:
    """A comma-separated host list (or a list of entries), each entry checked."""
    items = value.split(",") if isinstance(value, str) else list(value)
    out = []
    for item in items:
        if item.strip():
            parse_host_entry(item)  # raises on a malformed entry
            out.append(item.strip())
    return tuple(out)


def hosts_from_environment() -> tuple[str, ...]:
    """``TRACKQA_PHANTOM_HOSTS`` (comma separated), the default allow-list."""
    return parse_host_list(os.environ.get(ENV_HOSTS, ""))


def _host_allowed(host: str, port: int | None, allowed_hosts: Collection[str]) -> bool:
    key = _host_key(host)
    for entry in allowed_hosts:
        h, p = parse_host_entry(entry)
        if h == key and (p is None or p == port):
            return True
    return False


def _driver_exists(scheme: str) -> bool:
    from app.hardware.phantom import DRIVERS

    if scheme in DRIVERS:
        return True
    try:
        return importlib.util.find_spec(f"app.hardware.phantom.driver_{scheme}") is not None
    except (ImportError, ValueError):
        return False


def check_phantom_url(url: str, allowed_hosts: Collection[str] = ()) -> str:
    """Return ``url`` if the service may open it, else raise :class:`PhantomUrlError`.

    ``allowed_hosts`` are the entries network phantoms may reach (``host`` or
    ``host:port``). Nothing is opened or resolved here: a host name is compared as text.
    """
    if not isinstance(url, str) or not url:
        raise PhantomUrlError(f"the phantom URL is empty; use {ALLOWED_FORMS}")
    if len(url) > MAX_URL_LENGTH:
        raise PhantomUrlError(f"the phantom URL is longer than {MAX_URL_LENGTH} characters")
    bad = next((c for c in url if not ("\x21" <= c <= "\x7e")), None)
    if bad is not None:
        raise PhantomUrlError(
            f"the phantom URL contains U+{ord(bad):04X}; only printable ASCII without spaces"
        )
    if ".." in url:
        raise PhantomUrlError("the phantom URL may not contain '..'")
    if url == "sim" or url.startswith("sim:"):
        return _check_sim(url)
    if "://" not in url:
        if _TTY_RE.fullmatch(url) or _BY_ID_RE.fullmatch(url) or _COM_RE.fullmatch(url):
            return url
        raise PhantomUrlError(f"{url[:60]!r} is not an allowed serial device; use {ALLOWED_FORMS}")
    scheme = url.split("://", 1)[0].lower()
    if scheme in PYSERIAL_ONLY_SCHEMES:
        raise PhantomUrlError(f"the {scheme}:// handler is not allowed; use {ALLOWED_FORMS}")
    if scheme in NETWORK_SCHEMES:
        return _check_network(url, scheme, allowed_hosts, port_required=True)
    if _SCHEME_RE.fullmatch(scheme) and _driver_exists(scheme):
        return _check_network(url, scheme, allowed_hosts, port_required=False)
    raise PhantomUrlError(
        f"no phantom driver for {scheme[:30]}://; use {ALLOWED_FORMS}"
        if _SCHEME_RE.fullmatch(scheme)
        else f"malformed phantom URL scheme; use {ALLOWED_FORMS}"
    )


def _check_sim(url: str) -> str:
    from app.hardware.phantom.simulator import parse_faults

    if url == "sim":
        return url
    if not url.startswith("sim://"):
        raise PhantomUrlError("the simulated phantom is written sim://")
    parts = urlsplit(url)
    if parts.netloc or parts.path or parts.fragment:
        raise PhantomUrlError("sim:// takes no host or path, only ?seed=N&faults=...")
    for item in filter(None, parts.query.split("&")):
        key, sep, value = item.partition("=")
        key, value = unquote(key), unquote(value)
        if key not in SIM_OPTIONS or not sep:
            raise PhantomUrlError(
                f"sim:// option {key[:30]!r} is not allowed (known: seed=N, faults=...)"
            )
        if key == "seed" and not (value.isdigit() and len(value) <= 18):
            raise PhantomUrlError("sim:// option seed must be a non-negative integer")
        if key == "faults":
            try:
                parse_faults(value)
            except ValueError as exc:
                raise PhantomUrlError(f"sim:// option faults: {exc}") from None
    return url


def _check_network(
    url: str, scheme: str, allowed_hosts: Collection[str], *, port_required: bool
) -> str:
    if "?" in url or "#" in url:
        raise PhantomUrlError(f"{scheme}:// phantom URLs take no options ('?...' or '#...')")
    parts = urlsplit(url)
    if "@" in parts.netloc:
        raise PhantomUrlError(f"{scheme}:// phantom URLs take no user name or password")
    if parts.path not in ("", "/"):
        raise PhantomUrlError(f"{scheme}:// phantom URLs take no path, only HOST:PORT")
    try:
        host, port = parts.hostname, parts.port
    except ValueError:
        raise PhantomUrlError(f"{scheme}://: the port must be a number in 1..65535") from None
    if not host:
        raise PhantomUrlError(f"{scheme}://HOST:PORT needs a host")
    if port_required and port is None:
        raise PhantomUrlError(f"{scheme}://HOST:PORT needs a port")
    if port is not None and not 1 <= port <= 65535:
        raise PhantomUrlError(f"{scheme}://: the port must be a number in 1..65535")
    if not _host_allowed(host, port, allowed_hosts):
        listed = ", ".join(allowed_hosts) if allowed_hosts else "none are listed"
        raise PhantomUrlError(
            f"phantom host {host[:60]!r} is not in {ENV_HOSTS} ({listed}); "
            "an administrator lists the hosts network phantoms may reach"
        )
    return url
