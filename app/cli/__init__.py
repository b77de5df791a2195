"""The ``trackqa`` console script. Each command group lives in its own module here."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app import __version__

if TYPE_CHECKING:
    from app.core.protocols import Protocol


class CliError(Exception):
    """An error the user can fix; printed as one line, without a traceback."""


def db_option(p: argparse.ArgumentParser) -> None:
    """The ``--db URL`` option of every command that opens the database."""
    p.add_argument(
        "--db",
        metavar="URL",
        help="database URL (default TRACKQA_DATABASE_URL, else sqlite:///./trackqa.db)",
    )


def read_json_file(path: str) -> Any:
    """The parsed content of a JSON file given on the command line, or a one-line CliError."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise CliError(f"{path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise CliError(f"{path}: not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise CliError(f"{path}:{exc.lineno}: not JSON ({exc.msg})") from None


def load_protocol(spec: str) -> Protocol:
    """A built-in protocol by name, or a user protocol from a ``.json`` file."""
    from app.core.protocols import Protocol, ProtocolError, get_protocol

    try:
        if spec.endswith(".json"):
            return Protocol.from_dict(read_json_file(spec))
        return get_protocol(spec)
    except ProtocolError as exc:
        raise CliError(f"{spec}: {exc}" if spec.endswith(".json") else str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    # Each command module defines ``register(subparsers)``; a command sets ``func(args) -> int``.
    # Imported here, since they import this module's helpers.
    from app.cli import (
        agent,
        analysis,
        audit,
        database,
        hardware,
        importers,
        protocol,
        schema,
        service,
    )

    parser = argparse.ArgumentParser(prog="trackqa", description=__doc__)
    parser.add_argument("--version", action="version", version=f"trackqa {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in (
        analysis,
        audit,
        database,
        hardware,
        importers,
        service,
        agent,
        schema,
        protocol,
    ):
        module.register(sub)
    return parser


def fresh_memory_without_hugepage_advice() -> bool:
    """Stop numpy advising huge pages for its large arrays, unless the user chose
    (``NUMPY_MADVISE_HUGEPAGE`` set). True when this call switched the advice off.

    With the kernel's usual ``transparent_hugepage/defrag = madvise``, a fault in memory
    advised so waits for a synchronous compaction when no huge page is free (numpy issue
    31590): a one-shot command that fills a few hundred MB of fresh arrays spent about a
    second of system time there, more than in its own sums.
    """
    if "NUMPY_MADVISE_HUGEPAGE" in os.environ:
        return False
    try:
        from numpy._core.multiarray import (  # type: ignore[attr-defined]
            _set_madvise_hugepage,
        )
    except ImportError:  # another numpy: its own default stands
        return False
    _set_madvise_hugepage(False)
    return True


#: glibc's mallopt(3) parameters, and the values a one-shot command sets (see below).
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
ONE_SHOT_MMAP_THRESHOLD_BYTES = 16 << 20
ONE_SHOT_TRIM_THRESHOLD_BYTES = 32 << 20


def freed_memory_kept_for_reuse() -> bool:
    """Let glibc's malloc keep freed blocks of up to 16 MiB for the next ones, for a
    one-shot command (``trackqa analyze``; a server's policy stays glibc's), unless the
    user chose (``MALLOC_MMAP_THRESHOLD_`` or ``MALLOC_TRIM_THRESHOLD_`` set). True when
    this call set them.

    By default a block above a threshold that glibc moves as blocks are freed is mapped
    fresh and unmapped when freed, and the heap's top is given back above twice that: an
    analysis making and dropping many arrays of a few MB then faults every page of each
    in again (167,000 faults, 0.3 s of system time, at 1M frames). Fixed thresholds of
    16 and 32 MiB leave 40 % of the faults, with the same peak RSS; blocks larger than
    16 MiB (the frame arrays) are still mapped and given back whole.
    """
    if "MALLOC_MMAP_THRESHOLD_" in os.environ or "MALLOC_TRIM_THRESHOLD_" in os.environ:
        return False
    try:
        import ctypes

        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc: its own allocator's policy stands
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    ok = mallopt(M_MMAP_THRESHOLD, ONE_SHOT_MMAP_THRESHOLD_BYTES) == 1
    return mallopt(M_TRIM_THRESHOLD, ONE_SHOT_TRIM_THRESHOLD_BYTES) == 1 and ok


def main(argv: Sequence[str] | None = None) -> int:
    fresh_memory_without_hugepage_advice()
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] | None = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        return int(func(args) or 0)
    except CliError as exc:
        print(f"trackqa {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"trackqa {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
