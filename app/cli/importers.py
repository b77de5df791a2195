"""``trackqa import-frames``: convert a tracker recording into the project's ``frames.csv``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from app.cli import CliError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "import-frames",
        help="convert a PLUS, AlignRT, NDI or generic CSV recording into frames.csv",
        description=(
            "Convert a tracker recording into frames.csv (t_s,x_mm,...,valid). "
            "Formats and options: docs/importers.md."
        ),
    )
    p.add_argument(
        "--format",
        required=True,
        choices=("plus", "alignrt", "csv", "trackqa", "ndi"),
        help="plus: .igs.mha; alignrt: real-time deltas; csv: generic CSV (see --columns); "
        "ndi: an NDI Track or sample-application CSV export",
    )
    p.add_argument("file", type=Path, metavar="FILE")
    p.add_argument(
        "--transform",
        metavar="NAME",
        help="PLUS transform, without the 'Transform' suffix, e.g. ProbeToTracker; or an NDI "
        "export's tool, by its port handle (e.g. 0A)",
    )
    p.add_argument(
        "--mapping",
        metavar="SPEC",
        help="axis and sign mapping of the device, e.g. 'x=-LAT,y=LNG,z=VRT' (alignrt) "
        "or 'x=-Y,y=X,z=Z' (csv)",
    )
    p.add_argument(
        "--columns",
        metavar="SPEC",
        help="generic CSV columns, e.g. 't=Time,x=X,y=Y,z=Z,qw=Q0,qx=Qx,qy=Qy,qz=Qz,unit=cm'",
    )
    timing = p.add_mutually_exclusive_group()
    timing.add_argument(
        "--time-offset",
        type=float,
        metavar="S",
        help="add S seconds to every frame time (to put the frames on the poses' clock)",
    )
    timing.add_argument(
        "--align-to",
        type=Path,
        metavar="POSES_CSV",
        help="find the clock offset by correlating the motion with these poses, and apply it",
    )
    p.add_argument(
        "--max-offset",
        type=float,
        default=30.0,
        metavar="S",
        help="largest offset --align-to searches (default 30 s)",
    )
    p.add_argument("--out", required=True, type=Path, metavar="FRAMES_CSV")
    p.set_defaults(func=_cmd_import_frames)


def _cmd_import_frames(args: argparse.Namespace) -> int:
    from app.importers import ImportFormatError, import_frames
    from app.importers.csvfiles import write_frames_csv

    if not args.file.is_file():
        raise CliError(f"{args.file}: no such file")
    try:
        result = import_frames(
            args.format,
            args.file,
            transform=args.transform,
            mapping=args.mapping,
            columns=args.columns,
        )
    except ImportFormatError as exc:
        raise CliError(str(exc)) from None
    frames = result.frames
    for w in result.warnings:
        print(f"trackqa import-frames: warning: {w}", file=sys.stderr)

    offset_note = ""
    if args.time_offset is not None:
        frames = frames.shifted(args.time_offset)
        offset_note = f", times shifted by {args.time_offset:+.3f} s"
    elif args.align_to is not None:
        from app.core.timing import TimeAlignmentError, estimate_time_offset
        from app.importers.csvfiles import CsvFormatError, read_poses_csv

        try:
            poses = read_poses_csv(args.align_to)
        except (CsvFormatError, OSError) as exc:
            raise CliError(str(exc)) from None
        if not args.max_offset > 0:
            raise CliError("--max-offset must be positive")
        try:
            found = estimate_time_offset(poses, frames, max_offset_s=args.max_offset)
        except TimeAlignmentError as exc:
            raise CliError(
                f"cannot align {args.file.name} to {args.align_to.name}: {exc}"
            ) from None
        frames = frames.shifted(found.offset_s)
        print(
            f"time offset {found.offset_s:+.3f} s (correlation {found.correlation:.2f}, "
            f"runner-up {found.second_correlation:.2f})"
        )
        if not found.reliable:
            print(
                "trackqa import-frames: warning: the offset is not clear-cut (weak or "
                "ambiguous correlation); check it, or give --time-offset",
                file=sys.stderr,
            )
        offset_note = f", times shifted by {found.offset_s:+.3f} s"

    try:
        write_frames_csv(args.out, frames)
    except OSError as exc:
        raise CliError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    print(f"wrote {len(frames)} frames to {args.out} ({result.n_invalid} invalid{offset_note})")
    return 0
