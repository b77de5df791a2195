"""``trackqa simulate``, ``trackqa analyze`` and ``trackqa demo``: the offline analysis path."""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path
from typing import Any

from app.cli import CliError, freed_memory_kept_for_reuse, load_protocol, read_json_file
from app.core.calibration import METHODS
from app.core.data import FrameSet, PoseTable
from app.core.protocols import BUILTIN_PROTOCOLS
from app.core.simulator import TRACKER_PRESETS, simulate_session
from app.core.tolerances import BUILTIN_PROFILES, ToleranceError, ToleranceProfile
from app.importers.csvfiles import (
    CsvFormatError,
    read_frames_csv,
    read_poses_csv,
    write_frames_csv,
    write_poses_csv,
)
from app.qa import AnalysisError, AnalysisResult, TrackingQA


def register(sub: Any) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate a session with a tracker preset; writes poses.csv, frames.csv, truth.json",
    )
    p.add_argument("--tracker", default="polaris-like", choices=sorted(TRACKER_PRESETS))
    p.add_argument(
        "--protocol",
        default="paper-2016",
        help=f"{', '.join(BUILTIN_PROTOCOLS)} or a protocol JSON file",
    )
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument(
        "--no-phantom-error", action="store_true", help="a perfect phantom (achieved = intended)"
    )
    p.set_defaults(func=_cmd_simulate)

    a = sub.add_parser("analyze", help="calibrate, evaluate and judge a recorded session")
    a.add_argument("poses", metavar="POSES.csv")
    a.add_argument("frames", metavar="FRAMES.csv")
    a.add_argument(
        "--profile",
        default="srs",
        help=f"tolerance profile: {', '.join(BUILTIN_PROFILES)} or a JSON file",
    )
    a.add_argument("--method", default="joint", choices=METHODS)
    a.add_argument("--reference", default="intended", choices=("intended", "achieved"))
    a.add_argument("--json", action="store_true", help="print the result document as JSON")
    a.add_argument(
        "--time-offset",
        default="auto",
        metavar="SECONDS|auto",
        help="seconds added to the frame times, or 'auto' (default): estimate it by "
        "cross-correlation and apply it only when reliable",
    )
    a.add_argument(
        "--min-valid-fraction",
        type=float,
        default=None,
        metavar="F",
        help="dropout limit on availability (valid / expected frames); default: the profile's",
    )
    a.add_argument("--pdf", metavar="FILE", help="also write the session report as a PDF")
    a.add_argument("--site", default="", help="site named on the PDF report")
    a.add_argument("--device", default="", help="device named on the PDF report")
    a.add_argument("--serial", default="", help="device serial number on the PDF report")
    a.set_defaults(func=_cmd_analyze)

    d = sub.add_parser("demo", help="offline demonstration: simulate, analyze, print the report")
    d.add_argument("--tracker", default="hd-surface-like", choices=sorted(TRACKER_PRESETS))
    d.add_argument("--protocol", default="paper-2016", help=", ".join(BUILTIN_PROTOCOLS))
    d.add_argument("--profile", default="srs")
    d.add_argument("--seed", type=int, default=2016)
    d.set_defaults(func=_cmd_demo)


# --------------------------------------------------------------------------- helpers


def _profile(spec: str) -> ToleranceProfile | str:
    if spec in BUILTIN_PROFILES:
        return spec
    if not spec.endswith(".json"):
        raise CliError(
            f"unknown tolerance profile {spec!r}; built in: {', '.join(BUILTIN_PROFILES)} "
            "(or give a .json file)"
        )
    data = read_json_file(spec)
    try:
        return ToleranceProfile.from_dict(data)
    except (ToleranceError, TypeError) as exc:
        raise CliError(f"{spec}: {exc}") from None


def _read(poses_path: str, frames_path: str) -> tuple[PoseTable, FrameSet]:
    try:
        poses = read_poses_csv(Path(poses_path), name=poses_path)
        # the analysis uses no provenance column: parsed and checked, not kept
        frames = read_frames_csv(Path(frames_path), name=frames_path, provenance=False)
    except CsvFormatError as exc:
        raise CliError(str(exc)) from None
    return poses, frames


def _analysis_error(exc: AnalysisError, poses: PoseTable, poses_path: str) -> CliError:
    rows = poses.extra.get("rows")
    if exc.pose_index is not None and isinstance(rows, tuple) and exc.pose_index < len(rows):
        return CliError(f"{poses_path}:{rows[exc.pose_index]}: {exc.message}")
    return CliError(f"{poses_path}: {exc.message}")


def _time_offset(spec: str) -> float | None:
    """``None`` for 'auto' (the analysis estimates it), else the seconds given."""
    if spec.strip().lower() == "auto":
        return None
    try:
        offset = float(spec)
    except ValueError:
        raise CliError(f"--time-offset {spec!r}: expected seconds or 'auto'") from None
    if not math.isfinite(offset):
        raise CliError(f"--time-offset {spec!r}: must be finite")
    return offset


def run_analysis(
    poses: PoseTable,
    frames: FrameSet,
    poses_path: str = "poses.csv",
    **kwargs: Any,
) -> AnalysisResult:
    try:
        return TrackingQA(poses, frames).analyze(**kwargs)
    except AnalysisError as exc:
        raise _analysis_error(exc, poses, poses_path) from None


# --------------------------------------------------------------------------- commands


def _cmd_simulate(args: argparse.Namespace) -> int:
    protocol = load_protocol(args.protocol)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"{out}: cannot create directory: {exc.strerror}") from None
    session = simulate_session(
        protocol, args.tracker, seed=args.seed, phantom_error=not args.no_phantom_error
    )
    try:
        write_poses_csv(out / "poses.csv", session.poses)
        write_frames_csv(out / "frames.csv", session.frames)
        (out / "truth.json").write_text(json.dumps(session.truth, indent=2) + "\n")
    except OSError as exc:
        raise CliError(f"{out}: cannot write: {exc.strerror}") from None
    n_invalid = int((~session.frames.valid).sum())
    print(
        f"wrote {out / 'poses.csv'} ({len(session.poses)} poses), {out / 'frames.csv'} "
        f"({len(session.frames)} frames, {n_invalid} invalid) and {out / 'truth.json'}"
    )
    return 0


def _cmd_analyze(args: argparse.Namespace) -> int:
    freed_memory_kept_for_reuse()
    profile = _profile(args.profile)
    if args.min_valid_fraction is not None and not (0.0 <= args.min_valid_fraction <= 1.0):
        raise CliError("--min-valid-fraction must be between 0 and 1")
    poses, frames = _read(args.poses, args.frames)
    offset = _time_offset(args.time_offset)
    res = run_analysis(
        poses,
        frames,
        poses_path=args.poses,
        profile=profile,
        method=args.method,
        reference=args.reference,
        min_valid_fraction=args.min_valid_fraction,
        time_offset_s=offset,
    )
    # the report needs only the result: the frames' memory is for the document's now
    del poses, frames
    timing = res.timing or {}
    if timing.get("source") == "estimated":
        est = timing.get("estimated_offset_s")
        found = "none" if est is None else f"{est:+.3f} s"
        state = "applied" if timing.get("applied") else "not applied"
        rel = "reliable" if timing.get("reliable") else "unreliable"
        print(f"time offset found: {found} ({rel}, {state})", file=sys.stderr)
    if args.pdf:
        _write_pdf(args, res)
    if args.json:
        from app.contracts.result import ResultDocument
        from app.records import document_sha256

        # The same document the service stores, with the same content hash; it goes
        # through the typed model, so what is printed is what the schema says.
        doc = ResultDocument.model_validate(res.to_dict()).to_dict()
        doc["content_sha256"] = document_sha256(doc)
        print(json.dumps(doc, indent=2, allow_nan=False))
        for w in res.warnings or []:
            print(f"warning: [{w['code']}] {w['message']}", file=sys.stderr)
    else:
        print(res.report_text(), end="")
    return 0


def _write_pdf(args: argparse.Namespace, res: AnalysisResult) -> None:
    from app.reports.pdf import ReportContext, write_pdf

    ctx = ReportContext(site=args.site, device=args.device, serial=args.serial)
    try:
        write_pdf(Path(args.pdf), res.to_dict(), ctx)
    except OSError as exc:
        raise CliError(f"{args.pdf}: cannot write: {exc.strerror or exc}") from None
    print(f"wrote {args.pdf}", file=sys.stderr)


def _cmd_demo(args: argparse.Namespace) -> int:
    protocol = load_protocol(args.protocol)
    profile = _profile(args.profile)
    print(
        f"Simulating {protocol.name} ({len(protocol)} poses) with a {args.tracker} tracker "
        f"(seed {args.seed}) ..."
    )
    session = simulate_session(protocol, args.tracker, seed=args.seed)
    # Round-trip through the files, as a recorded session would be.
    with tempfile.TemporaryDirectory(prefix="trackqa-demo-") as tmp:
        write_poses_csv(Path(tmp) / "poses.csv", session.poses)
        write_frames_csv(Path(tmp) / "frames.csv", session.frames)
        poses, frames = _read(str(Path(tmp) / "poses.csv"), str(Path(tmp) / "frames.csv"))
    poses.extra["protocol"] = session.poses.extra.get("protocol")
    res = run_analysis(poses, frames, profile=profile)
    print(res.report_text(), end="")
    truth = session.truth["extrinsics"]
    import numpy as np
    from scipy.spatial.transform import Rotation

    err_deg = np.rad2deg(
        (res.calibration.R_HA * Rotation.from_matrix(np.array(truth["R_AH"]))).magnitude()
    )
    err_mm = float(np.linalg.norm(res.calibration.delta_HN_mm - np.array(truth["delta_HN_mm"])))
    print(
        f"\nAgainst the simulator's hidden truth: R_HA off by {err_deg:.3f}°, "
        f"lever arm off by {err_mm:.2f} mm."
    )
    return 0
