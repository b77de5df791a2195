"""``trackqa phantom-sim`` and ``trackqa acquire``: the simulated phantom; recording a session."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from app import __version__
from app.cli import CliError, load_protocol, read_json_file
from app.core.clock import Clock, RealClock, ScaledClock, SimClock
from app.core.kinematics import PhantomGeometry
from app.core.protocols import Protocol
from app.hardware.phantom.base import FAULT_CODES
from app.hardware.phantom.simulator import FAULT_SYNTAX
from app.hardware.trackers.ndi_sim import FAULT_SYNTAX as NDI_FAULTS

# --------------------------------------------------------------------------- phantom-sim


def _cmd_phantom_sim(args: argparse.Namespace) -> int:
    from app.hardware.phantom.simulator import PhantomSimulator, parse_faults

    if not args.speed > 0:
        raise CliError("--speed must be positive")
    try:
        faults = parse_faults(args.fault)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    sim = PhantomSimulator(
        _load_geometry(args.geometry), speed=args.speed, seed=args.seed, faults=faults
    )
    try:
        if args.pty:
            where = sim.serve_pty()
        else:
            url = args.listen
            if not url.startswith("socket://"):
                raise CliError(f"--listen {url!r}: expected socket://HOST:PORT")
            host, _, port_text = url[len("socket://") :].rpartition(":")
            if not host or not port_text.isdigit() or int(port_text) > 65535:
                raise CliError(f"--listen {url!r}: expected socket://HOST:PORT")
            try:
                h, p = sim.serve_tcp(host, int(port_text))
            except OSError as exc:
                raise CliError(f"cannot listen on {url}: {exc}") from None
            where = f"socket://{h}:{p}"
        print(where, flush=True)
        print(
            f"phantom simulator serving on {where} (speed {args.speed:g}); Ctrl-C to stop",
            file=sys.stderr,
            flush=True,
        )
        done = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: done.set())
        try:
            while not done.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
    finally:
        sim.close()
    return 0


# --------------------------------------------------------------------------- ndi-sim


def _listen_address(url: str, scheme: str, option: str) -> tuple[str, int]:
    prefix = f"{scheme}://"
    host, _, port_text = (
        url[len(prefix) :].rpartition(":") if url.startswith(prefix) else ("", "", "")
    )
    if not host or not port_text.isdigit() or int(port_text) > 65535:
        raise CliError(f"{option} {url!r}: expected {prefix}HOST:PORT")
    return host, int(port_text)


def _cmd_ndi_sim(args: argparse.Namespace) -> int:
    from app.hardware.phantom.simulator import PhantomSimulator
    from app.hardware.trackers.ndi_sim import NDIEmulator, parse_faults

    speed = _parse_speed(args.speed)
    if not math.isfinite(speed):
        raise CliError("--speed: a number; two processes cannot share virtual time")
    try:
        faults = parse_faults(args.fault)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    clock: Clock = ScaledClock(speed) if speed != 1.0 else RealClock()
    phantom = None
    if args.phantom_listen or args.phantom_pty:
        phantom = PhantomSimulator(
            _load_geometry(args.geometry), clock=clock, seed=args.phantom_seed
        )
    try:
        emulator = NDIEmulator(
            phantom, preset=args.preset, seed=args.seed, clock=clock, tools=args.tools,
            faults=faults, latency_s=args.latency_ms / 1000.0,
        )  # fmt: skip
    except ValueError as exc:
        raise CliError(str(exc)) from None
    try:
        try:
            if args.pty:
                where = "ndi:" + emulator.serve_pty()
            else:
                h, p = emulator.serve_tcp(*_listen_address(args.listen, "tcp", "--listen"))
                where = f"ndi://{h}:{p}"
            lines = [where]
            if phantom is not None and args.phantom_pty:
                lines.append(phantom.serve_pty())
            elif phantom is not None:
                ph, pp = phantom.serve_tcp(
                    *_listen_address(args.phantom_listen, "socket", "--phantom-listen")
                )
                lines.append(f"socket://{ph}:{pp}")
        except OSError as exc:
            raise CliError(f"cannot listen: {exc}") from None
        print("\n".join(lines), flush=True)
        print(
            f"NDI tracker emulator serving on {where} (speed {speed:g}, preset {args.preset}"
            + (f", phantom on {lines[1]}" if len(lines) > 1 else ", no phantom")
            + "); Ctrl-C to stop",
            file=sys.stderr,
            flush=True,
        )
        done = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: done.set())
        try:
            while not done.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
    finally:
        emulator.close()
        if phantom is not None:
            phantom.close()
    return 0


# --------------------------------------------------------------------------- acquire


def _load_geometry(path: str | None) -> PhantomGeometry:
    if path is None:
        return PhantomGeometry()
    data = read_json_file(path)
    try:
        return PhantomGeometry.from_dict(data)
    except ValueError as exc:
        raise CliError(f"{path}: {exc}") from None


def _parse_speed(text: str | None) -> float:
    if text is None:
        return 1.0
    if text == "max":
        return math.inf
    try:
        speed = float(text)
    except ValueError:
        raise CliError(f"--speed {text!r}: expected a positive number or 'max'") from None
    if not (speed > 0 and math.isfinite(speed)):
        raise CliError(f"--speed {text!r}: expected a positive number or 'max'")
    return speed


def _fmt_s(t: float) -> str:
    t = max(0, round(t))
    return f"{t // 60}:{t % 60:02d}"


def _cmd_acquire(args: argparse.Namespace) -> int:
    from app.hardware.phantom import PhantomError, check_phantom_url, is_simulated, open_phantom
    from app.hardware.phantom.urls import hosts_from_environment, parse_host_list
    from app.hardware.runner import ProgressEvent, TrajectoryRunner
    from app.hardware.trackers import (
        TrackerError,
        is_simulated_tracker,
        open_tracker,
        tracker_hosts_from_environment,
    )
    from app.importers.csvfiles import frames_csv_text, poses_csv_text

    try:
        hosts = (*hosts_from_environment(), *parse_host_list(args.phantom_host))
        check_phantom_url(args.phantom, hosts)
    except PhantomError as exc:
        raise CliError(f"phantom {args.phantom}: {exc}") from None
    protocol = load_protocol(args.protocol)
    geometry = _load_geometry(args.geometry)
    simulated = is_simulated(args.phantom) and is_simulated_tracker(args.tracker)
    speed = _parse_speed(args.speed)
    # an ndi: tracker may be trackqa's emulator: both devices must then say they are
    # simulators once opened, before anything moves
    emulated = args.tracker.startswith("ndi:") and not is_simulated(args.phantom)
    if speed != 1.0 and not simulated and not (emulated and math.isfinite(speed)):
        raise CliError(
            "--speed applies only to simulated hardware (a sim:// phantom and a sim: tracker, "
            "or trackqa ndi-sim with the phantom it serves); real hardware runs in real time"
        )
    try:
        tracker_hosts = (*tracker_hosts_from_environment(), *parse_host_list(args.tracker_host))
    except PhantomError as exc:
        raise CliError(f"--tracker-host: {exc}") from None
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"cannot create output directory {out}: {exc.strerror}") from None

    # "max": virtual time that jumps on every wait, so a whole protocol takes a few seconds
    clock: Clock = (
        SimClock() if speed == math.inf else ScaledClock(speed) if speed != 1.0 else RealClock()
    )
    try:
        phantom = open_phantom(args.phantom, geometry=geometry, clock=clock, allowed_hosts=hosts)
    except (PhantomError, ValueError) as exc:
        raise CliError(f"phantom {args.phantom}: {exc}") from None
    try:
        try:
            ident = phantom.identify()
            status = phantom.status()
            if status.fault and args.reset:
                phantom.reset()
            elif status.fault:
                raise CliError(
                    f"phantom reports {status}: {FAULT_CODES.get(status.fault_code, 'unknown')}; "
                    "check it, then run again with --reset to clear the latch"
                )
            tracker = open_tracker(
                args.tracker, phantom=phantom, clock=clock, seed=args.seed,
                allowed_hosts=tracker_hosts,
                rom_dir=Path(args.rom_dir) if args.rom_dir else None,
            )  # fmt: skip
        except (PhantomError, TrackerError) as exc:
            raise CliError(str(exc)) from None
        if speed != 1.0 and not simulated:
            _check_emulated(phantom, ident, tracker)
        try:
            result = _run_with_progress(
                TrajectoryRunner,
                ProgressEvent,
                phantom,
                tracker,
                protocol,
                clock,
                args.quiet,
                speed,
                _Persister(out, protocol).on_pose,
            )
        finally:
            tracker.close()
    finally:
        phantom.close()

    _write_atomic(out / "poses.csv", poses_csv_text(result.poses))
    _write_atomic(out / "frames.csv", frames_csv_text(result.frames))
    meta: dict[str, Any] = {
        "schema": "trackqa.acquisition/1",
        "software_version": __version__,
        "status": result.status,
        "reason": result.reason,
        "protocol": {"name": protocol.name, "version": protocol.version},
        "phantom": {
            "url": args.phantom,
            "identify": ident,
            "geometry": geometry.to_dict(),
        },
        "tracker": {"spec": args.tracker, "seed": args.seed},
        "simulated": bool(simulated or getattr(tracker, "emulated", False)),
        "speed": "max" if speed == math.inf else speed,
        "time_base": (
            "t_s and the dwell windows are seconds on the acquisition clock"
            + ("" if speed == 1.0 else " (virtual: simulated hardware run faster)")
        ),
        "n_poses": len(result.poses),
        "n_planned": result.n_planned,
        "n_frames": len(result.frames),
        "n_valid_frames": int(result.frames.valid.sum()),
        "duration_s": result.ended_s - result.started_s,
    }
    stream = getattr(tracker, "stream_detail", None)
    if stream is not None:
        meta["tracker"]["stream"] = stream()
    truth = getattr(tracker, "extrinsics", None)
    if truth is not None:
        meta["simulated_truth"] = {
            "tracker_preset": getattr(tracker, "preset", None),
            "extrinsics": truth,
        }
    (out / "acquisition.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")

    print(
        f"{result.status}: {len(result.poses)} of {result.n_planned} poses, "
        f"{len(result.frames)} frames ({meta['n_valid_frames']} valid) in "
        f"{_fmt_s(meta['duration_s'])} → {out / 'poses.csv'}, {out / 'frames.csv'}"
    )
    if result.reason:
        print(f"trackqa acquire: {result.reason}", file=sys.stderr)
    if result.status == "completed":
        return 0
    return 130 if result.reason.startswith("interrupted") else 1


def _check_emulated(phantom: Any, ident: str, tracker: Any) -> None:
    """Refuse ``--speed`` unless the phantom and the tracker both say they are simulators."""
    from app.hardware.trackers import TrackerError
    from app.hardware.trackers.ndi import emulated_hardware

    try:
        ok = emulated_hardware(phantom, tracker)
    except TrackerError as exc:
        tracker.close()
        raise CliError(str(exc)) from None
    if not ok:
        tracker.close()
        version = (getattr(tracker, "version", "") or "?").splitlines()[:3]
        raise CliError(
            "--speed applies only to simulated hardware; the phantom says "
            f"{ident!r} and the tracker {' / '.join(version)!r}: real hardware runs in "
            "real time"
        )


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


class _Persister:
    """Writes the files as the run goes: even a crash keeps every completed pose.

    After each pose, ``poses.csv`` is rewritten (atomically) and that pose's frames are
    appended to ``frames.csv``; the end of the run rewrites both from the full result.
    """

    def __init__(self, out: Path, protocol: Protocol) -> None:
        self.out, self.protocol = out, protocol
        self.records: list[Any] = []
        self.frames_header: str | None = None

    def on_pose(self, rec: Any) -> None:
        from app.hardware.runner import pose_table
        from app.importers.csvfiles import frames_csv_text, poses_csv_text

        self.records.append(rec)
        _write_atomic(self.out / "poses.csv", poses_csv_text(pose_table(self.records)))
        header, _, body = frames_csv_text(rec.frames).partition("\n")
        if self.frames_header is None:
            self.frames_header = header
            _write_atomic(self.out / "frames.csv", header + "\n" + body)
        elif header == self.frames_header:  # else the final write puts it right
            with (self.out / "frames.csv").open("a", encoding="utf-8") as f:
                f.write(body)


def _run_with_progress(
    runner_cls, event_cls, phantom, tracker, protocol, clock, quiet: bool, speed: float, on_pose
):
    """Run with a rich progress bar on stderr: poses done, phase and state, ETA.

    The ETA is wall-clock time: the runner's (virtual) estimate divided by ``speed``.
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    console = Console(stderr=True)
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("poses · {task.fields[phase]} · {task.fields[state]} · ETA {task.fields[eta]}"),
    )
    with Progress(*columns, console=console, disable=quiet, transient=False) as bar:
        task = bar.add_task("acquire", total=len(protocol), phase="", state="", eta="?")

        def on_progress(ev: event_cls) -> None:
            done = ev.k if ev.state == "completed" else ev.k - 1
            bar.update(
                task,
                completed=done,
                description=ev.pose_id,
                phase=ev.phase,
                state=ev.state,
                eta="-" if speed == math.inf else _fmt_s(ev.eta_s / speed),
            )

        runner = runner_cls(
            phantom, tracker, protocol, clock=clock, on_progress=on_progress, on_pose=on_pose
        )
        # The run goes in a worker thread so that Ctrl-C here reaches the runner through
        # its thread-safe stop(): the phantom stops and everything recorded is kept.
        # (an Event, not Thread.join: a join interrupted by Ctrl-C can leave is_alive() wrong)
        box: list[Any] = []
        finished = threading.Event()

        def work() -> None:
            try:
                box.append(runner.run())
            except BaseException as exc:  # handed to the main thread below
                box.append(exc)
            finally:
                finished.set()

        threading.Thread(target=work, daemon=True).start()
        while not finished.is_set():
            try:
                finished.wait(0.1)
            except KeyboardInterrupt:
                bar.console.print("stopping the phantom; keeping what was recorded")
                runner.stop(reason="interrupted")
        if isinstance(box[0], BaseException):
            raise box[0]
        return box[0]


# --------------------------------------------------------------------------- register


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "phantom-sim",
        help="serve the simulated phantom over a TCP socket or a pty",
        description="Serve the simulated hexapod phantom, speaking docs/serial-protocol.md.",
    )
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--listen", metavar="socket://HOST:PORT", help="TCP address (port 0: any)")
    where.add_argument("--pty", action="store_true", help="serve on a new pty; prints its path")
    p.add_argument("--speed", type=float, default=1.0, metavar="K", help="divide move times by K")
    p.add_argument("--seed", type=int, default=None, help="seed of the actuator errors")
    p.add_argument("--fault", action="append", default=[], help=f"inject a fault: {FAULT_SYNTAX}")
    p.add_argument("--geometry", metavar="FILE.json", help="phantom geometry (default built in)")
    p.set_defaults(func=_cmd_phantom_sim)

    n = subparsers.add_parser(
        "ndi-sim",
        help="emulate an NDI Polaris Vega on TCP or a pty, watching a simulated phantom",
        description=(
            "Emulate an NDI Polaris Vega/Spectra speaking the Combined API subset of "
            "docs/ndi-protocol.md. With --phantom-listen (or --phantom-pty) it also serves "
            "the simulated phantom its tool is on, so that `trackqa acquire --phantom "
            "socket://... --tracker ndi://...` runs a whole session against it. Prints the "
            "tracker's URL, then the phantom's."
        ),
    )
    nwhere = n.add_mutually_exclusive_group(required=True)
    nwhere.add_argument("--listen", metavar="tcp://HOST:PORT", help="TCP address (port 0: any)")
    nwhere.add_argument("--pty", action="store_true", help="serve on a new pty; prints its path")
    nph = n.add_mutually_exclusive_group()
    nph.add_argument("--phantom-listen", metavar="socket://HOST:PORT", help="serve the phantom")
    nph.add_argument("--phantom-pty", action="store_true", help="serve the phantom on a pty")
    n.add_argument(
        "--speed", default=None, metavar="K",
        help="run the clock K times faster (give trackqa acquire the same --speed)",
    )  # fmt: skip
    n.add_argument("--seed", type=int, default=None, help="seed of the tracker's noise and set-up")
    n.add_argument("--phantom-seed", type=int, default=None, help="seed of the actuator errors")
    n.add_argument("--preset", default="polaris-like", help="tracker preset (noise, set-up)")
    n.add_argument("--tools", type=int, default=1, help="tools tracked (1: the phantom's)")
    n.add_argument("--latency-ms", type=float, default=0.0, help="pose latency of each frame")
    n.add_argument("--fault", action="append", default=[], help=f"inject a fault: {NDI_FAULTS}")
    n.add_argument("--geometry", metavar="FILE.json", help="phantom geometry (default built in)")
    n.set_defaults(func=_cmd_ndi_sim)

    a = subparsers.add_parser(
        "acquire",
        help="run a protocol on a phantom while recording a tracker",
        description=(
            "Drive the phantom through a protocol, record the tracker, and write "
            "DIR/poses.csv (with the achieved poses) and DIR/frames.csv for `trackqa analyze`."
        ),
    )
    a.add_argument(
        "--phantom",
        required=True,
        metavar="URL",
        help="sim://, /dev/ttyUSB0, COM3, socket://HOST:PORT (HOST given with --phantom-host)",
    )
    a.add_argument(
        "--phantom-host",
        action="append",
        default=[],
        metavar="HOST[:PORT]",
        help="a host a socket:// or rfc2217:// phantom may be on, besides TRACKQA_PHANTOM_HOSTS "
        "(repeatable)",
    )
    a.add_argument(
        "--tracker", required=True, metavar="SOURCE",
        help="sim:<preset>, igtl://host:port/Dev, ndi://HOST:PORT?rom=FILE.rom (HOST given "
        "with --tracker-host) or ndi:/dev/ttyUSB0?rom=FILE.rom",
    )  # fmt: skip
    a.add_argument(
        "--tracker-host", action="append", default=[], metavar="HOST[:PORT]",
        help="a host an ndi:// tracker may be on, besides TRACKQA_TRACKER_HOSTS (repeatable)",
    )  # fmt: skip
    a.add_argument(
        "--rom-dir", metavar="DIR",
        help="where an ndi: tracker's ROM files are (default TRACKQA_NDI_ROM_DIR, or here)",
    )  # fmt: skip
    a.add_argument(
        "--protocol", required=True, metavar="NAME", help="built-in name or a .json file"
    )
    a.add_argument("--out", required=True, metavar="DIR")
    a.add_argument(
        "--speed",
        default=None,
        metavar="K",
        help="run K times faster, or 'max' for virtual time (simulated hardware only)",
    )
    a.add_argument("--seed", type=int, default=None, help="seed of the simulated tracker")
    a.add_argument("--quiet", action="store_true", help="no progress bar")
    a.add_argument("--geometry", metavar="FILE.json", help="phantom geometry (default built in)")
    a.add_argument(
        "--reset", action="store_true", help="clear a latched stop or fault before starting"
    )
    a.set_defaults(func=_cmd_acquire)
