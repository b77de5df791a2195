"""Service configuration, read from ``TRACKQA_*`` environment variables (pydantic-settings).

Command-line options (``trackqa serve --db URL --port N``) override the environment; the
environment overrides these defaults. The defaults are the safe ones for a hospital
network: bind to localhost only, CORS off, bounded request sizes.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

#: The embedded default; production sets ``TRACKQA_DATABASE_URL`` to a PostgreSQL URL.
DEFAULT_DATABASE_URL = "sqlite:///./trackqa.db"
#: Demo sessions run this many times faster than real time: daily-quick in a few seconds.
DEMO_SIM_SPEED = 60.0


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TRACKQA_", extra="ignore")

    database_url: str = DEFAULT_DATABASE_URL
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    #: Origins allowed by CORS, comma separated in the environment; empty keeps CORS off.
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    #: Largest multipart upload (an import of a long session's frames), in bytes. 1 GiB is
    #: about 10M frames of frames.csv (46 h at 60 fps) or 3M of a PLUS file; the body is
    #: spooled to disk, parsed as a stream, and refused unread without a valid token.
    max_upload_bytes: int = Field(default=1024 * 1024 * 1024, gt=0)
    #: Largest JSON body (an HTTP-push batch is the biggest legitimate one), in bytes.
    max_json_bytes: int = Field(default=8 * 1024 * 1024, gt=0)
    #: How many times faster than real time simulated hardware (a ``sim://`` phantom with a
    #: ``sim:`` tracker) runs; ``inf`` skips every wait. Default: 1, or 60 in demo mode.
    sim_speed: float | None = Field(default=None, gt=0)
    #: Seed demo devices and history, and run simulated sessions at ``sim_speed``.
    demo: bool = False
    #: The externally visible URL, used for the printed login link; default http://host:port.
    base_url: str | None = None
    #: Mark the session cookie ``Secure`` (set this behind an HTTPS reverse proxy).
    cookie_secure: bool = False
    #: Lifetime of the browser session cookie, in seconds.
    cookie_max_age_s: int = Field(default=12 * 3600, gt=0)
    #: The site (hospital, department) named on every session report.
    site_name: str = Field(default="", max_length=200)
    #: The clinic's time zone (IANA name, e.g. ``Europe/Berlin``): QA due dates are its
    #: calendar dates, so a daily QA done at 23:30 local time counts for that day.
    timezone: str = "UTC"
    #: Start the background session worker (tests of the pure API may turn it off).
    start_worker: bool = True
    #: uvicorn worker processes for ``trackqa serve``.
    workers: int = Field(default=1, ge=1)
    #: In demo mode, seed the demo data at start-up (off in workers: the parent seeds).
    demo_seed: bool = True
    #: Database connections each process keeps open, and how many more it may open at a
    #: peak. A request holds at most one at a time, and an open event stream none.
    db_pool_size: int = Field(default=5, ge=1)
    db_max_overflow: int = Field(default=10, ge=0)
    #: How long a request waits for a free connection before it fails, in seconds.
    db_pool_timeout_s: float = Field(default=30.0, gt=0)
    #: Imports parsed and analysed at once per process; the rest wait without holding a
    #: thread or a connection, so the API (``/health`` included) stays responsive.
    analysis_concurrency: int = Field(default=2, ge=1)
    #: A phantom lease lasts this long without a heartbeat; the owner renews it every
    #: ``heartbeat_s``, which is also how quickly an abort sent to another process acts.
    lease_ttl_s: float = Field(default=5.0, gt=0)
    heartbeat_s: float = Field(default=0.25, gt=0)
    #: A room agent's lease: how long a network break (or a server restart) may last
    #: before its session is interrupted, and how often the agent renews it (also how
    #: quickly it sees an abort).
    agent_lease_ttl_s: float = Field(default=30.0, gt=0)
    agent_heartbeat_s: float = Field(default=0.2, gt=0)
    #: How long a session of an agent-attached phantom waits for its agent to claim it.
    agent_claim_timeout_s: float = Field(default=600.0, gt=0)
    #: Hosts (``host`` or ``host:port``, comma separated) that ``socket://`` and
    #: ``rfc2217://`` phantoms may connect to. Empty: network phantoms are refused.
    phantom_hosts: Annotated[list[str], NoDecode] = Field(default_factory=list)
    #: Hosts that ``ndi://`` trackers may connect to, as for phantoms. Empty: network
    #: trackers are refused (a serial ``ndi:/dev/...`` needs no entry).
    tracker_hosts: Annotated[list[str], NoDecode] = Field(default_factory=list)
    #: Where ``ndi:`` trackers' ROM files (``?rom=NAME.rom``) are read from.
    ndi_rom_dir: str = "."

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: object) -> object:
        if isinstance(value, str):
            return [o.strip() for o in value.split(",") if o.strip()]
        return value

    @field_validator("cors_origins")
    @classmethod
    def _no_wildcard(cls, value: list[str]) -> list[str]:
        # CORS here always allows credentials (the session cookie); '*' would hand it to
        # every site, which browsers forbid and a misconfigured proxy might not.
        if "*" in value:
            raise ValueError(
                "TRACKQA_CORS_ORIGINS='*' cannot be used: the API allows credentials "
                "(the session cookie), so list the dashboard origins explicitly"
            )
        return value

    @field_validator("timezone")
    @classmethod
    def _known_zone(cls, value: str) -> str:
        from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

        try:
            ZoneInfo(value)
        except (ZoneInfoNotFoundError, ValueError):
            raise ValueError(f"unknown time zone {value!r}; use an IANA name such as "
                             "Europe/Berlin") from None  # fmt: skip
        return value

    @field_validator("phantom_hosts", "tracker_hosts", mode="before")
    @classmethod
    def _split_hosts(cls, value: object) -> object:
        if isinstance(value, str):
            value = value.split(",")
        if isinstance(value, list | tuple):
            from app.hardware.phantom.urls import parse_host_list

            return list(parse_host_list([str(v) for v in value]))  # a bad entry fails here
        return value

    def effective_sim_speed(self) -> float:
        if self.sim_speed is not None:
            return float(self.sim_speed)
        return DEMO_SIM_SPEED if self.demo else 1.0

    def public_url(self) -> str:
        """The base URL a browser should open: ``base_url`` or ``http://host:port``."""
        if self.base_url:
            return self.base_url.rstrip("/")
        host = self.host
        if host in ("0.0.0.0", "::"):
            host = "127.0.0.1"
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"
        return f"http://{host}:{self.port}"


def database_url(given: str | None = None) -> str:
    """``given`` (a ``--db`` option), else the configured one (``TRACKQA_DATABASE_URL``,
    else :data:`DEFAULT_DATABASE_URL`): for commands that need only the database."""
    return given or Settings().database_url
