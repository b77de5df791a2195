"""``trackqa agent``: the room agent beside a phantom; and issuing its scoped token."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from pathlib import Path
from typing import Any

from app.cli import CliError


def register(sub: Any) -> None:
    p = sub.add_parser(
        "agent",
        help="run the sessions of one phantom for a trackqa server (the room agent)",
        description=(
            "Claims the queued sessions of its phantom from the server, runs them on the "
            "local phantom and tracker, and uploads the raw data as it is recorded, "
            "buffered on local disk until the server acknowledges it."
        ),
    )
    _option(p, "--server", "the server's base URL")
    _option(
        p,
        "--token",
        "the agent token (`trackqa token issue --agent --phantom NAME`); or TRACKQA_AGENT_TOKEN",
    )
    _option(p, "--phantom", "the phantom's name")
    _option(
        p,
        "--port",
        "the phantom's port here: /dev/ttyUSB0, sim://, or socket://HOST:PORT to a "
        "host listed in TRACKQA_PHANTOM_HOSTS",
    )
    _option(
        p,
        "--tracker",
        "the tracker source here: sim:polaris-like, igtl://HOST:PORT/Device, "
        "ndi://HOST:PORT?rom=FILE.rom (HOST in TRACKQA_TRACKER_HOSTS) or ndi:/dev/ttyUSB0?rom=…",
    )
    _option(
        p,
        "--state-dir",
        "where the journals of recorded data are kept (default ./trackqa-agent)",
        default="./trackqa-agent",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=float(os.environ.get(_env_var("speed"), "1")),
        help="virtual-time speed-up with a sim: tracker, or trackqa ndi-sim and its phantom "
        "(demos, tests); real hardware runs at 1",
    )
    p.add_argument("--seed", type=int, default=None, help="the simulated tracker's seed")
    p.add_argument("--poll", type=float, default=1.0, help="seconds between claim polls")
    p.add_argument(
        "--once", action="store_true", help="exit after one session (and the journals before it)"
    )
    p.set_defaults(func=_cmd_agent)


def _env_var(name: str) -> str:
    """Each option's environment variable: ``--state-dir`` → ``TRACKQA_AGENT_STATE_DIR``."""
    return "TRACKQA_AGENT_" + name.replace("-", "_").upper()


def _option(p: argparse.ArgumentParser, flag: str, help: str, default: str | None = None) -> None:
    """A string option whose default comes from its environment variable."""
    p.add_argument(
        flag, default=os.environ.get(_env_var(flag.removeprefix("--")), default), help=help
    )


def _cmd_agent(args: argparse.Namespace) -> int:
    from app.agent import AgentConfig, AgentRefusedError, RoomAgent

    for name in ("server", "token", "phantom", "port", "tracker"):
        if not getattr(args, name):
            raise CliError(f"--{name} is required (or {_env_var(name)})")
    if not args.server.startswith(("http://", "https://")):
        raise CliError(f"--server {args.server!r}: expected http://HOST:PORT or https://...")
    if not (args.speed > 0 and args.speed < float("inf")):
        raise CliError("--speed must be a positive number")
    if args.speed != 1.0 and not args.tracker.startswith(("sim:", "ndi:")):
        raise CliError(
            "--speed applies only to a simulated (sim:) tracker or trackqa ndi-sim (ndi:)"
        )
    if not args.poll > 0:
        raise CliError("--poll must be positive")
    from app.hardware.phantom.urls import (
        ENV_HOSTS,
        PhantomUrlError,
        check_phantom_url,
        hosts_from_environment,
    )

    try:  # the server's allow-list rules, with this PC's TRACKQA_PHANTOM_HOSTS
        check_phantom_url(args.port, hosts_from_environment())
    except (PhantomUrlError, ValueError) as exc:
        raise CliError(f"--port {args.port!r}: {exc} (hosts come from {ENV_HOSTS})") from None
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s trackqa-agent %(levelname)s %(message)s"
    )
    logging.getLogger("httpx").setLevel(logging.WARNING)
    cfg = AgentConfig(
        server_url=args.server,
        token=args.token,
        phantom=args.phantom,
        port_url=args.port,
        tracker=args.tracker,
        state_dir=Path(args.state_dir),
        speed=args.speed,
        seed=args.seed,
        poll_s=args.poll,
    )
    agent = RoomAgent(cfg)
    # SIGTERM / Ctrl-C: stop the phantom, send what is left; a second one gives up waiting.
    signal.signal(signal.SIGTERM, lambda *_: agent.stop())
    signal.signal(signal.SIGINT, lambda *_: agent.stop())
    print(
        f"trackqa agent {agent.agent_id} for phantom {cfg.phantom!r} on {cfg.port_url}, "
        f"tracker {cfg.tracker}, server {cfg.server_url}",
        flush=True,
    )
    try:
        agent.run_forever(max_sessions=1 if args.once else None)
    except AgentRefusedError as exc:
        print(f"trackqa agent: the server refused: {exc}", file=sys.stderr)
        return 1
    return 0


def issue_agent_token_cli(s: Any, args: argparse.Namespace) -> int:
    """``trackqa token issue --agent --phantom NAME``: prints the token on the last line."""
    from sqlalchemy import select

    from app.api.tokens import issue_agent_token
    from app.storage.models import Phantom

    if not args.agent or not args.phantom:
        raise CliError("an agent token needs both --agent and --phantom NAME")
    if args.name:
        raise CliError("an agent token has a user of its own: give --phantom, not a user name")
    phantom = s.scalars(select(Phantom).where(Phantom.name == args.phantom)).first()
    if phantom is None:
        raise CliError(f"no phantom named {args.phantom!r}")
    secret, tok = issue_agent_token(s, phantom, name=args.token_name)
    s.commit()
    print(
        f"agent token {tok.id} for phantom {phantom.name!r} (id {phantom.id}), "
        "which is now agent-attached:",
        file=sys.stderr,
    )
    print(secret, flush=True)
    return 0
