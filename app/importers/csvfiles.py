"""The project's own session files: ``poses.csv`` and ``frames.csv``.

``poses.csv``::

    pose_id,phase,lr_mm,si_mm,ap_mm,pitch_deg,roll_deg,yaw_deg,t_start_s,t_end_s
    [,achieved_lr_mm,achieved_si_mm,achieved_ap_mm,achieved_pitch_deg,achieved_roll_deg,
     achieved_yaw_deg][,dwell_end,t_move_s,t_settled_s]

The last three are a runner's record of each pose (why its dwell ended; when its move was
sent and when it settled, on the clock of the dwell windows). They come as all three or
none, and are read into ``PoseTable.extra`` as a stored session's pose blocks give them.

``frames.csv``::

    t_s,x_mm,y_mm,z_mm,qw,qx,qy,qz,valid[,host_time_s,device_frame][,frame_status]

``frame_status`` is why the tracker said a frame is valid or not, as a code: the index in
:data:`app.core.vocab.FRAME_STATUSES` (0 ok, 1 missing, 2 disabled, 3 out of volume,
4 partially in volume).

Rows are numbered as lines of the file (the header is row 1). Every problem is an
:class:`~app.importers.ImportFormatError` (also called ``CsvFormatError`` here) whose
``str`` is one line, ``FILE:ROW: problem``.

There is one frame reader, :func:`load_frames_csv`, for a path, text, bytes or a binary
file. It parses with Apache Arrow's multithreaded CSV reader (``pyarrow.csv``) straight
into float64 columns, checks every rule vectorised in one pass, and only when either step
finds a problem re-scans the input with the exact line-by-line reader, which names the
row and the problem (or, for input Arrow is stricter about, such as ``1_000``, reads it).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from app.core.data import MOVE_TIME_KEYS, PHASES, FrameSet, PoseTable, finite_rows
from app.core.dwell import DWELL_END_REASONS
from app.core.transforms import AXES
from app.core.vocab import FRAME_STATUSES
from app.importers import MAX_MESSAGE_CHARS, ImportFormatError

#: A pose id is stored in a 100-character column.
MAX_POSE_ID_CHARS = 100
POSE_COLUMNS: tuple[str, ...] = ("pose_id", "phase", *AXES, "t_start_s", "t_end_s")
ACHIEVED_COLUMNS: tuple[str, ...] = tuple(f"achieved_{a}" for a in AXES)
#: A runner's per-pose record: why the dwell ended, when the move was sent and settled.
MOVE_COLUMNS: tuple[str, ...] = ("dwell_end", *MOVE_TIME_KEYS)
FRAME_COLUMNS: tuple[str, ...] = ("t_s", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz", "valid")
FRAME_OPTIONAL_COLUMNS: tuple[str, ...] = ("host_time_s", "device_frame", "frame_status")
#: A valid frame's quaternion must be a unit quaternion to this tolerance.
QUAT_NORM_TOLERANCE = 1e-3

PathOrText = str | bytes | os.PathLike[str]


#: One error class for every importer: ``FILE:ROW: problem`` (kept under its old name too).
CsvFormatError = ImportFormatError


def bounded(text: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """``text`` cut to ``limit`` characters with an ellipsis: a bad line may be megabytes."""
    return text if len(text) <= limit else text[: limit - 1] + "…"


# --------------------------------------------------------------------------- helpers


@contextmanager
def _reading(name: str) -> Iterator[None]:
    """A file that cannot be opened or read, as a :class:`CsvFormatError` naming it."""
    try:
        yield
    except FileNotFoundError:
        raise CsvFormatError(name, None, "file not found") from None
    except IsADirectoryError:
        raise CsvFormatError(name, None, "is a directory, not a file") from None
    except OSError as exc:
        raise CsvFormatError(name, None, f"cannot read: {exc.strerror or exc}") from None


def _load(source: PathOrText, name: str | None, default_name: str) -> tuple[str, str]:
    """Text and display name of a path, or of literal CSV text/bytes.

    A ``str`` containing a newline is CSV text; any other ``str`` or a path-like is a path.
    """
    if isinstance(source, bytes):
        return _decode(source, name or default_name), name or default_name
    if isinstance(source, str) and ("\n" in source or source == ""):
        return source, name or default_name
    path = Path(source)
    display = name or path.name
    with _reading(display):
        data = path.read_bytes()
    return _decode(data, display), display


def _decode(data: bytes, name: str) -> str:
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise CsvFormatError(name, None, f"not UTF-8 text (byte {exc.start})") from None
    return _normalise(text, name)


def _normalise(text: str, name: str = "<text>") -> str:
    """Unix newlines, no byte-order mark; NUL is refused (no text format has one)."""
    text = text.removeprefix("\ufeff").replace("\r\n", "\n").replace("\r", "\n")
    at = text.find("\x00")
    if at >= 0:
        line = text.count("\n", 0, at) + 1
        raise CsvFormatError(name, line, "NUL character where text was expected")
    return text


def _records(text: str, name: str) -> Iterator[list[str]]:
    """``csv.reader`` rows; a malformed row (an oversized field, ...) is a CsvFormatError."""
    reader = csv.reader(io.StringIO(text))
    while True:
        try:
            record = next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            raise CsvFormatError(name, reader.line_num, f"not valid CSV: {exc}") from None
        yield record


def _header(text: str, name: str, required: Sequence[str], optional: Sequence[str]) -> list[str]:
    first = text.split("\n", 1)[0]
    if not text.strip():
        raise CsvFormatError(name, 1, "empty file (expected a header row)")
    cols = [c.strip() for c in first.split(",")]
    seen: set[str] = set()
    for c in cols:
        if c in seen:
            raise CsvFormatError(name, 1, f"duplicated column {bounded(c, 60)!r}")
        seen.add(c)
    missing = [c for c in required if c not in seen]
    if missing:
        header = bounded(first.strip(), 200)
        raise CsvFormatError(
            name, 1, f"missing column {bounded(missing[0], 60)!r} (header: {header})"
        )
    unknown = [c for c in cols if c not in required and c not in optional]
    if unknown:
        raise CsvFormatError(name, 1, f"unknown column {bounded(unknown[0], 60)!r}")
    return cols


def _float_field(value: str, name: str, row: int, column: str, allow_empty: bool) -> float:
    v = value.strip()
    if v == "":
        if allow_empty:
            return math.nan
        raise CsvFormatError(name, row, f"empty value in column {column!r}")
    try:
        return float(v)
    except ValueError:
        raise CsvFormatError(name, row, f"column {column!r}: {v[:40]!r} is not a number") from None


def _first_true(mask: NDArray[np.bool_]) -> int:
    return int(np.flatnonzero(mask)[0])


# --------------------------------------------------------------------------- poses.csv


def parse_poses_csv(text: str | bytes, name: str = "poses.csv") -> PoseTable:
    """Parse ``poses.csv`` text. ``PoseTable.extra`` records ``source`` and each pose's
    ``rows`` (line numbers), so later errors can point at the file."""
    text = _decode(text, name) if isinstance(text, bytes) else _normalise(text, name)
    cols = _header(text, name, POSE_COLUMNS, ACHIEVED_COLUMNS + MOVE_COLUMNS)
    has_achieved = any(c in cols for c in ACHIEVED_COLUMNS)
    if has_achieved:
        missing = [c for c in ACHIEVED_COLUMNS if c not in cols]
        if missing:
            raise CsvFormatError(
                name, 1, f"missing column {missing[0]!r} (achieved_* columns come as all six)"
            )
    has_moves = any(c in cols for c in MOVE_COLUMNS)
    if has_moves:
        missing = [c for c in MOVE_COLUMNS if c not in cols]
        if missing:
            raise CsvFormatError(
                name,
                1,
                f"missing column {missing[0]!r} (dwell_end, t_move_s and t_settled_s "
                "come as all three)",
            )
    index = {c: i for i, c in enumerate(cols)}
    ids: list[str] = []
    phases: list[str] = []
    intended: list[list[float]] = []
    achieved: list[list[float]] = []
    windows: list[tuple[float, float]] = []
    ends: list[str] = []
    moves: list[tuple[float, float]] = []
    rows: list[int] = []
    seen: dict[str, int] = {}
    lines = text.split("\n")
    for lineno, record in enumerate(_records(text, name), start=1):
        if lineno == 1:
            continue
        if not record or all(not f.strip() for f in record):
            continue
        if len(record) != len(cols):
            truncated = lineno == len(lines) or (lineno == len(lines) - 1 and lines[-1] == "")
            what = "truncated last line" if truncated and len(record) < len(cols) else "row"
            raise CsvFormatError(
                name, lineno, f"{what} has {len(record)} fields, expected {len(cols)}"
            )
        pid = record[index["pose_id"]].strip()
        if not pid:
            raise CsvFormatError(name, lineno, "empty pose_id")
        if len(pid) > MAX_POSE_ID_CHARS:
            raise CsvFormatError(
                name, lineno, f"pose_id of {len(pid)} characters; at most {MAX_POSE_ID_CHARS}"
            )
        if not pid.isprintable():
            raise CsvFormatError(name, lineno, f"pose_id {pid[:40]!r} is not printable text")
        if pid in seen:
            raise CsvFormatError(
                name, lineno, f"duplicated pose_id {pid!r} (first on row {seen[pid]})"
            )
        seen[pid] = lineno
        phase = record[index["phase"]].strip()
        if phase not in PHASES:
            raise CsvFormatError(
                name, lineno, f"unknown phase {phase!r}; expected one of {', '.join(PHASES)}"
            )
        vals = [_float_field(record[index[c]], name, lineno, c, False) for c in AXES]
        if not all(math.isfinite(v) for v in vals):
            raise CsvFormatError(name, lineno, "intended pose values must be finite")
        t0 = _float_field(record[index["t_start_s"]], name, lineno, "t_start_s", False)
        t1 = _float_field(record[index["t_end_s"]], name, lineno, "t_end_s", False)
        if not (math.isfinite(t0) and math.isfinite(t1)):
            raise CsvFormatError(name, lineno, "dwell window times must be finite")
        if t1 <= t0:
            raise CsvFormatError(name, lineno, f"t_end_s {t1:g} is not after t_start_s {t0:g}")
        if windows and t0 < windows[-1][1]:
            raise CsvFormatError(
                name,
                lineno,
                f"dwell window starts at {t0:g} s, before the previous pose's window ends "
                f"({windows[-1][1]:g} s): windows must be in time order and not overlap",
            )
        if has_achieved:
            ach = [_float_field(record[index[c]], name, lineno, c, True) for c in ACHIEVED_COLUMNS]
            finite = [math.isfinite(v) for v in ach]
            if any(finite) and not all(finite):
                raise CsvFormatError(
                    name, lineno, "achieved pose is partly missing: give all six values or none"
                )
            achieved.append(ach)
        if has_moves:
            prev_end = windows[-1][1] if windows else None
            ends.append(_dwell_end_field(record[index["dwell_end"]], name, lineno))
            moves.append(_move_fields(record, index, name, lineno, (t0, t1), prev_end))
        ids.append(pid)
        phases.append(phase)
        intended.append(vals)
        windows.append((t0, t1))
        rows.append(lineno)
    if not ids:
        raise CsvFormatError(name, 2, "no poses (the file has only a header)")
    w = np.array(windows, dtype=float)
    extra: dict[str, object] = {"source": name, "rows": tuple(rows)}
    if has_moves:  # as app.storage.repository.load_raw gives a live session's
        m = np.array(moves, dtype=float)
        extra["dwell_end"] = tuple(ends)
        extra[MOVE_TIME_KEYS[0]] = m[:, 0].copy()
        extra[MOVE_TIME_KEYS[1]] = m[:, 1].copy()
    return PoseTable(
        pose_id=tuple(ids),
        phase=tuple(phases),
        intended=np.array(intended, dtype=float),
        t_start_s=w[:, 0].copy(),
        t_end_s=w[:, 1].copy(),
        achieved=np.array(achieved, dtype=float) if has_achieved else None,
        extra=extra,
    )


def _dwell_end_field(value: str, name: str, row: int) -> str:
    v = value.strip()
    if v not in DWELL_END_REASONS:
        what = "empty dwell_end" if not v else f"dwell_end {bounded(v, 40)!r} is unknown"
        raise CsvFormatError(name, row, f"{what}; expected one of {', '.join(DWELL_END_REASONS)}")
    return v


def _move_fields(
    record: list[str],
    index: dict[str, int],
    name: str,
    row: int,
    window: tuple[float, float],
    prev_end: float | None,
) -> tuple[float, float]:
    """A pose's (t_move_s, t_settled_s), both empty (not recorded: NaN) or both given.

    A runner sends the move after the previous dwell ends and starts the dwell after the
    move has settled, so ``prev t_end_s ≤ t_move_s ≤ t_settled_s ≤ t_start_s``.
    """
    c_move, c_settled = MOVE_TIME_KEYS
    raw = [record[index[c]].strip() for c in MOVE_TIME_KEYS]
    if raw[0] == "" and raw[1] == "":
        return math.nan, math.nan
    if raw[0] == "" or raw[1] == "":
        gone = c_move if raw[0] == "" else c_settled
        raise CsvFormatError(
            name, row, f"empty {gone}: give both move times ({c_move}, {c_settled}) or neither"
        )
    t_move = _float_field(raw[0], name, row, c_move, False)
    t_settled = _float_field(raw[1], name, row, c_settled, False)
    for c, v in ((c_move, t_move), (c_settled, t_settled)):
        if not math.isfinite(v):
            raise CsvFormatError(name, row, f"{c} is {v!r}; move times must be finite")
        if v < 0:
            raise CsvFormatError(
                name, row, f"{c} {v!r} is negative; move times are seconds on the acquisition clock"
            )
    if t_settled < t_move:
        raise CsvFormatError(
            name, row, f"{c_settled} {t_settled!r} is before {c_move} {t_move!r}: a move "
            "settles after it is sent",
        )  # fmt: skip
    if t_settled > window[0]:
        raise CsvFormatError(
            name, row, f"{c_settled} {t_settled!r} is after t_start_s {window[0]!r}: the dwell "
            "starts once the move has settled",
        )  # fmt: skip
    if prev_end is not None and t_move < prev_end:
        raise CsvFormatError(
            name, row, f"{c_move} {t_move!r} is before the previous pose's t_end_s "
            f"{prev_end!r}: a move is sent after the previous dwell ends",
        )  # fmt: skip
    return t_move, t_settled


def read_poses_csv(path_or_text: PathOrText, name: str | None = None) -> PoseTable:
    """Read ``poses.csv`` from a path (or from CSV text/bytes; see :func:`_load`)."""
    text, display = _load(path_or_text, name, "poses.csv")
    return parse_poses_csv(text, display)


#: A spreadsheet runs a cell starting with one of these as a formula (OWASP CSV injection).
FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def spreadsheet_safe(text: str) -> str:
    """``text`` with a leading ``'`` when a spreadsheet would run it as a formula.

    For text cells only: numbers such as ``-1.5`` are written as numbers and stay so.
    """
    return "'" + text if text.startswith(FORMULA_STARTS) else text


def poses_csv_text(poses: PoseTable, for_spreadsheet: bool = False) -> str:
    """``poses.csv`` text; ``for_spreadsheet`` neutralises formula-like text cells."""
    text = spreadsheet_safe if for_spreadsheet else str
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    header = list(POSE_COLUMNS) + (list(ACHIEVED_COLUMNS) if poses.achieved is not None else [])
    moves = poses.recorded_moves()
    if moves is not None:
        header += list(MOVE_COLUMNS)
    w.writerow(header)
    for i in range(len(poses)):
        row: list[str] = [text(poses.pose_id[i]), text(poses.phase[i])]
        row += [repr(float(v)) for v in poses.intended[i]]
        row += [repr(float(poses.t_start_s[i])), repr(float(poses.t_end_s[i]))]
        if poses.achieved is not None:
            row += ["" if not np.isfinite(v) else repr(float(v)) for v in poses.achieved[i]]
        if moves is not None:
            row.append(text(moves[0][i]))
            row += ["" if not np.isfinite(v[i]) else repr(float(v[i])) for v in moves[1:]]
        w.writerow(row)
    return out.getvalue()


def write_poses_csv(path: str | os.PathLike[str], poses: PoseTable) -> None:
    Path(path).write_text(poses_csv_text(poses), encoding="utf-8")


# --------------------------------------------------------------------------- frames.csv


def parse_frames_csv(text: str | bytes, name: str = "frames.csv") -> FrameSet:
    """Parse ``frames.csv`` text into a :class:`FrameSet`, checking every rule."""
    return load_frames_csv(text.encode("utf-8") if isinstance(text, str) else text, name)


def _parse_frames_exact(text: str | bytes, name: str = "frames.csv") -> FrameSet:
    """The exact reader: every rule, and the row and problem of the first one broken."""
    text = _decode(text, name) if isinstance(text, bytes) else _normalise(text, name)
    cols = _header(text, name, FRAME_COLUMNS, FRAME_OPTIONAL_COLUMNS)
    body_start = text.find("\n")
    body = "" if body_start < 0 else text[body_start + 1 :]
    if not body.strip():
        raise CsvFormatError(name, 2, "no frames (the file has only a header)")
    data, rows = _parse_body(body, name, len(cols), 2, True)
    return _frames_from_columns(_by_column(data, cols), rows, name)


FrameSource = bytes | os.PathLike[str] | BinaryIO


def load_frames_csv(
    source: FrameSource, name: str = "frames.csv", *, provenance: bool = True
) -> FrameSet:
    """``frames.csv`` from bytes, a path or a binary file, checking every rule.

    Arrow parses and the rules are checked vectorised; a problem anywhere sends the input
    to the exact reader, which raises ``FILE:ROW: problem`` for the first rule broken.
    ``provenance=False`` parses and checks the optional provenance columns
    (:data:`FRAME_OPTIONAL_COLUMNS`) but does not keep them: the analysis never uses
    them, and on a long session they are a tenth of its memory.
    """
    if isinstance(source, bytes | bytearray | memoryview):
        raw = bytes(source)
        head = raw[: raw.find(b"\n") + 1] if b"\n" in raw else raw
        fast = _fast_frames(raw, head, name, provenance)
        return fast if fast is not None else _kept(_parse_frames_exact(raw, name), provenance)
    if isinstance(source, os.PathLike):
        with _reading(name):
            f = open(source, "rb")  # noqa: SIM115 (closed below)
        with f:
            head = f.readline(MAX_HEADER_BYTES)
        # Arrow reads a path itself, in C++, without a Python file in between
        fast = _fast_frames(os.fspath(source), head, name, provenance)
        if fast is not None:
            return fast
        with open(source, "rb") as f:
            return _kept(_parse_frames_stream_exact(f, name), provenance)
    if not source.seekable():  # a pipe: read once, then as bytes
        with _reading(name):
            data = source.read()
        return load_frames_csv(data, name, provenance=provenance)
    start = source.tell()
    head = source.readline(MAX_HEADER_BYTES)
    source.seek(start)
    fast = _fast_frames(source, head, name, provenance)
    if fast is not None:
        return fast
    source.seek(start)
    return _kept(_parse_frames_stream_exact(source, name), provenance)


def _kept(frames: FrameSet, provenance: bool) -> FrameSet:
    """``frames``, without the provenance columns unless ``provenance``."""
    if provenance:
        return frames
    return dataclasses.replace(frames, host_time_s=None, device_frame=None, frame_status=None)


class _RescanError(Exception):
    """The fast path found a problem; the exact reader will say which and where."""


def _fast_frames(
    source: bytes | str | BinaryIO, head: bytes, name: str, provenance: bool = True
) -> FrameSet | None:
    """Frames parsed by Arrow and checked, or None when anything needs the exact reader."""
    head = head.removeprefix(b"\xef\xbb\xbf")
    if b"\r" in head:
        if head.index(b"\r") != len(head) - 2:  # a lone CR ends a line: pieces cut at LF
            return None
        head = head[: head.index(b"\r")]
    try:
        cols = _header(_decode(head, name), name, FRAME_COLUMNS, FRAME_OPTIONAL_COLUMNS)
    except CsvFormatError:
        return None
    try:
        return _arrow_frames(source, cols, name, provenance)
    except _RescanError:
        return None


#: Bytes of text Arrow parses at a time: small, so that the text never sits in memory
#: beside the arrays (each piece's columns are copied straight into the frame arrays).
ARROW_PIECE_BYTES = 1 << 20


def _pieces(source: bytes | str | BinaryIO) -> Iterator[bytes | memoryview]:
    """The data lines of ``source`` (the header skipped) in pieces cut at line ends."""
    if isinstance(source, bytes):
        at = source.find(b"\n") + 1
        view = memoryview(source)
        while at < len(source):
            cut = source.rfind(b"\n", at, at + ARROW_PIECE_BYTES) + 1
            end = cut if cut > at else min(source.find(b"\n", at) + 1 or len(source), len(source))
            yield view[at:end]
            at = end
        return
    if isinstance(source, str):
        with open(source, "rb") as f:
            yield from _pieces(f)
        return
    source.readline(MAX_HEADER_BYTES)
    pending = b""
    while True:
        chunk = source.read(ARROW_PIECE_BYTES)
        data = pending + chunk
        if chunk:
            cut = data.rfind(b"\n") + 1
            data, pending = data[:cut], data[cut:]
        if data:
            yield data
        if not chunk:
            return


def _arrow_frames(
    source: bytes | str | BinaryIO, cols: list[str], name: str, provenance: bool = True
) -> FrameSet:
    """The data lines parsed by Arrow, a piece at a time, into the frame arrays, checked.

    Quoting is off and only an empty field is missing, so Arrow accepts no text that the
    exact reader would refuse; what it refuses (``1_000``, stray text), and every broken
    rule, raises :class:`_RescanError` for the exact reader to name. Arrow parses each
    piece on this thread (its own streaming reader reads ahead on others, whose memory
    arenas keep about the file's size).
    """
    import pyarrow as pa
    import pyarrow.csv as pacsv

    if not isinstance(source, bytes | str) and not source.seekable():
        raise _RescanError
    arrays = _FrameArrays(cols if provenance else list(FRAME_COLUMNS), _bytes_left(source))
    options = {
        "read_options": pacsv.ReadOptions(
            column_names=cols, use_threads=False, block_size=2 * ARROW_PIECE_BYTES
        ),
        "parse_options": pacsv.ParseOptions(
            quote_char=False, double_quote=False, escape_char=False, ignore_empty_lines=True
        ),
        "convert_options": pacsv.ConvertOptions(
            column_types=dict.fromkeys(cols, pa.float64()),
            null_values=[""],
            strings_can_be_null=False,
            quoted_strings_can_be_null=False,
        ),
    }
    # malloc's pool: what a piece's table frees is there for the numpy arrays that follow
    # (Arrow's own allocator keeps it for Arrow)
    pool = pa.system_memory_pool()
    k = 0
    try:
        for piece in _pieces(source):
            table = pacsv.read_csv(pa.py_buffer(piece), **options, memory_pool=pool)
            end = k + table.num_rows
            arrays.make_room(k, end, len(piece))
            a = arrays
            for c in cols:
                if c == "valid":
                    values = table.column(c).to_numpy()
                    if not ((values == 0) | (values == 1)).all():
                        raise _RescanError
                    a.valid[k:end] = values == 1
                elif c in a.targets:  # else provenance parsed (so checked), not kept
                    a.targets[c][k:end] = table.column(c).to_numpy()  # a null is NaN
            del table
            if _breaks_rules(a.t, a.position, a.quat, a.valid, k, end):
                raise _RescanError
            k = end
    except (pa.ArrowException, ValueError):
        raise _RescanError from None
    if k == 0:
        raise _RescanError
    extras = arrays.extras
    return FrameSet(
        t_s=arrays.t[:k],
        position_mm=arrays.position[:k],
        quat_wxyz=arrays.quat[:k],
        valid=arrays.valid[:k],
        host_time_s=extras["host_time_s"][:k] if "host_time_s" in extras else None,
        device_frame=extras["device_frame"][:k] if "device_frame" in extras else None,
        frame_status=_statuses(extras, arrays.valid[:k], k),
    )


#: Rows made room for beyond the estimate from the rows per byte so far (a share of it).
ROOM_MARGIN = 0.25


class _FrameArrays:
    """The frame arrays being filled, sized from the bytes still to come at the rows per
    byte parsed so far (with :data:`ROOM_MARGIN`), not from a first pass counting lines.

    Rows never filled are memory never touched, so not resident. Should the later rows be
    much shorter than the first ones, the arrays are made again, larger, and the rows so
    far copied over.
    """

    t: NDArray[np.float64]
    position: NDArray[np.float64]
    quat: NDArray[np.float64]
    valid: NDArray[np.bool_]
    extras: dict[str, NDArray[np.float64]]
    targets: dict[str, NDArray[np.float64]]

    def __init__(self, cols: list[str], bytes_left: int) -> None:
        self.cols = [c for c in FRAME_OPTIONAL_COLUMNS if c in cols]
        self.bytes_left, self.bytes_done = bytes_left, 0
        self.cap = 0
        self._allocate(0, 0)

    def _allocate(self, cap: int, keep: int) -> None:
        """Arrays of ``cap`` rows, holding the first ``keep`` rows of the current ones."""
        new = [np.empty(cap), np.empty((cap, 3)), np.empty((cap, 4)), np.empty(cap, bool)]
        new += [np.empty(cap) for _ in self.cols]
        if keep:
            old = [self.t, self.position, self.quat, self.valid, *self.extras.values()]
            for a, b in zip(old, new, strict=True):
                b[:keep] = a[:keep]
            del old
        self.cap = cap
        self.t, self.position, self.quat, self.valid = new[:4]
        self.extras = dict(zip(self.cols, new[4:], strict=True))
        q, p = self.quat, self.position
        self.targets = {"t_s": self.t, "x_mm": p[:, 0], "y_mm": p[:, 1], "z_mm": p[:, 2]}
        self.targets |= {c: q[:, i] for i, c in enumerate(("qw", "qx", "qy", "qz"))}
        self.targets |= self.extras

    def make_room(self, k: int, end: int, piece_bytes: int) -> None:
        """Room for rows up to ``end`` (rows ``0 … k − 1`` are filled), the piece just
        parsed being ``piece_bytes`` long."""
        self.bytes_left = max(self.bytes_left - piece_bytes, 0)
        self.bytes_done += piece_bytes
        if end <= self.cap:
            return
        per_byte = end / max(self.bytes_done, 1)
        self._allocate(end + math.ceil(self.bytes_left * per_byte * (1 + ROOM_MARGIN)) + 64, k)


def _bytes_left(source: bytes | str | BinaryIO) -> int:
    """The bytes of ``source`` from here on (a path's size; the header included)."""
    if isinstance(source, bytes):
        return len(source)
    if isinstance(source, str):
        return os.path.getsize(source)
    start = source.tell()
    end = source.seek(0, os.SEEK_END)
    source.seek(start)
    return end - start


def _breaks_rules(
    t: NDArray[np.float64],
    position: NDArray[np.float64],
    quat: NDArray[np.float64],
    valid: NDArray[np.bool_],
    a: int,
    b: int,
) -> bool:
    """Whether rows ``a … b − 1`` (and the step from row ``a − 1``) break a rule of
    :func:`_frame_rules`: checked on each piece as it is parsed, while it is in cache, with
    temporaries the size of a piece rather than of the file."""
    if not np.isfinite(t[a:b]).all():
        return True
    if (np.diff(t[max(a - 1, 0) : b]) <= 0).any():
        return True
    q = quat[a:b]
    norm = np.sqrt(np.einsum("ij,ij->i", q, q))
    ok = valid[a:b]
    finite = finite_rows(position[a:b]) & np.isfinite(norm)
    return bool((ok & ~finite).any() or (ok & (np.abs(norm - 1.0) > QUAT_NORM_TOLERANCE)).any())


def _by_column(data: NDArray[np.float64], cols: list[str]) -> dict[str, NDArray]:
    return {c: data[:, i] for i, c in enumerate(cols)}


def _scan_frames(
    body: str, name: str, n_cols: int, first_line: int = 2, is_last: bool = True
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Line-by-line parse that either succeeds (empty fields become NaN) or names the row.

    ``body`` starts at line ``first_line`` of the file; ``is_last``: it ends the file.
    """
    lines = body.split("\n")
    last_content = max((i for i, ln in enumerate(lines) if ln.strip()), default=-1)
    if not is_last:
        last_content = -1
    values: list[list[float]] = []
    rows: list[int] = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        lineno = i + first_line
        fields = line.split(",")
        if len(fields) != n_cols:
            what = "truncated last line" if i == last_content and len(fields) < n_cols else "row"
            raise CsvFormatError(
                name, lineno, f"{what} has {len(fields)} fields, expected {n_cols}"
            )
        row: list[float] = []
        for j, f in enumerate(fields):
            v = f.strip()
            if v == "":
                row.append(math.nan)
                continue
            try:
                row.append(float(v))
            except ValueError:
                raise CsvFormatError(
                    name, lineno, f"field {j + 1}: {v[:40]!r} is not a number"
                ) from None
        values.append(row)
        rows.append(lineno)
    return np.array(values, dtype=np.float64).reshape(-1, n_cols), np.array(rows, dtype=np.int64)


#: Bytes read per step when parsing an uploaded frames.csv from a file.
STREAM_CHUNK_BYTES = 4 * 1024 * 1024
#: The header of a frames.csv is one short line; a longer first line is not a header.
MAX_HEADER_BYTES = 64 * 1024


def _parse_body(
    body: str, name: str, n_cols: int, first_line: int, is_last: bool
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Data lines (starting at ``first_line``) as an array, fast when the text is clean."""
    core = body.rstrip("\n")
    if "\n\n" not in core and ",," not in core and not core.startswith(","):
        try:
            data = np.loadtxt(
                io.StringIO(core), delimiter=",", dtype=np.float64, ndmin=2, comments=None
            )
        except ValueError:
            data = None
        if data is not None and data.shape[1] == n_cols:
            return data, np.arange(first_line, first_line + len(data))
    return _scan_frames(body, name, n_cols, first_line, is_last)


def parse_frames_csv_file(file: BinaryIO, name: str = "frames.csv") -> FrameSet:
    """Parse ``frames.csv`` from a binary file, checking every rule (:func:`load_frames_csv`)."""
    return load_frames_csv(file, name)


def _parse_frames_stream_exact(file: BinaryIO, name: str = "frames.csv") -> FrameSet:
    """The exact reader over a binary file, a chunk at a time.

    The same result and the same errors as :func:`_parse_frames_exact`, but memory grows
    with the frames parsed, not with copies of the text: an upload is read from its spooled
    temporary file in :data:`STREAM_CHUNK_BYTES` steps cut at line ends.
    """
    head = file.readline(MAX_HEADER_BYTES)
    if head.startswith(b"\xef\xbb\xbf"):
        head = head[3:]
    if len(head) >= MAX_HEADER_BYTES and not head.endswith(b"\n"):
        raise CsvFormatError(name, 1, f"the header line is longer than {MAX_HEADER_BYTES} bytes")
    offset = len(head)
    header_text = _decode(head, name)
    cols = _header(header_text, name, FRAME_COLUMNS, FRAME_OPTIONAL_COLUMNS)
    n_cols = len(cols)
    datas: list[NDArray[np.float64]] = []
    rows: list[NDArray[np.int64]] = []
    line = 2
    pending = b""
    any_content = False
    while True:
        chunk = file.read(STREAM_CHUNK_BYTES)
        is_last = not chunk
        data_bytes = pending + chunk
        if not is_last:
            cut = data_bytes.rfind(b"\n")  # pieces end at a line end (CR-only files: whole)
            if cut < 0:
                pending = data_bytes
                continue
            data_bytes, pending = data_bytes[: cut + 1], data_bytes[cut + 1 :]
        else:
            pending = b""
        if data_bytes:
            try:
                text = data_bytes.decode("utf-8")
            except UnicodeDecodeError as exc:
                where = line + data_bytes[: exc.start].count(b"\n")
                raise CsvFormatError(
                    name, where, f"not UTF-8 text (byte {offset + exc.start})"
                ) from None
            body = _normalise(text) if "\r" in text else text
            if body.strip():
                any_content = True
                d, r = _parse_body(body, name, n_cols, line, is_last)
                datas.append(d)
                rows.append(r)
            line += body.count("\n")
            offset += len(data_bytes)
        if is_last:
            break
    if not any_content:
        raise CsvFormatError(name, 2, "no frames (the file has only a header)")
    data = np.concatenate(datas) if len(datas) > 1 else datas[0]
    del datas
    return _frames_from_columns(_by_column(data, cols), np.concatenate(rows), name)


def _frames_from_columns(
    col: dict[str, NDArray[np.float64]], rows: NDArray[np.int64] | None, name: str
) -> FrameSet:
    """Check every frame rule in one vectorised pass and build the :class:`FrameSet`.

    ``rows`` are the line numbers for messages; without them (the fast path) a problem
    raises :class:`_RescanError` so that the exact reader can locate it.
    """

    def row(k: int) -> int:
        if rows is None:
            raise _RescanError
        return int(rows[k])

    t = col["t_s"]
    bad = ~np.isfinite(t)
    if bad.any():
        k = _first_true(bad)
        raise CsvFormatError(name, row(k), f"t_s is {float(t[k])!r}; every frame needs a time")
    raw_valid = col["valid"]
    bad = ~((raw_valid == 0) | (raw_valid == 1))
    if bad.any():
        k = _first_true(bad)
        raise CsvFormatError(name, row(k), f"valid must be 0 or 1, got {float(raw_valid[k])!r}")
    position = np.column_stack([col["x_mm"], col["y_mm"], col["z_mm"]])
    quat = np.column_stack([col["qw"], col["qx"], col["qy"], col["qz"]])
    extras = {c: np.ascontiguousarray(col[c]) for c in FRAME_OPTIONAL_COLUMNS if c in col}
    return _frame_rules(np.ascontiguousarray(t), position, quat, raw_valid == 1, extras, rows, name)


def _frame_rules(
    t: NDArray[np.float64],
    position: NDArray[np.float64],
    quat: NDArray[np.float64],
    valid: NDArray[np.bool_],
    extras: dict[str, NDArray[np.float64]],
    rows: NDArray[np.int64] | None,
    name: str,
) -> FrameSet:
    """The rules past finite times and 0/1 flags, on the frame arrays themselves."""

    def row(k: int) -> int:
        if rows is None:
            raise _RescanError
        return int(rows[k])

    if rows is None and not np.isfinite(t).all():  # the exact reader checked it first
        raise _RescanError
    dt = np.diff(t)
    if (dt <= 0).any():
        k = _first_true(dt <= 0) + 1
        problem = "duplicated timestamp" if dt[k - 1] == 0 else "timestamps go backwards"
        raise CsvFormatError(
            name,
            row(k),
            f"{problem}: t_s {float(t[k])!r} after {float(t[k - 1])!r} (must increase)",
        )
    del dt
    # sum of squares: NaN or inf anywhere in a row makes it non-finite
    norm = np.sqrt(np.einsum("ij,ij->i", quat, quat))
    finite = finite_rows(position) & np.isfinite(norm)
    bad = valid & ~finite
    if bad.any():
        k = _first_true(bad)
        raise CsvFormatError(name, row(k), "NaN or missing value in a frame marked valid")
    bad = valid & (np.abs(norm - 1.0) > QUAT_NORM_TOLERANCE)
    if bad.any():
        k = _first_true(bad)
        raise CsvFormatError(
            name, row(k), f"quaternion norm is {norm[k]:.6g}, expected 1 (qw,qx,qy,qz)"
        )
    codes = extras.get("frame_status")
    if codes is not None:
        bad = ~np.isin(codes, np.arange(len(FRAME_STATUSES)))
        if bad.any():
            k = _first_true(bad)
            known = ", ".join(f"{i} {v}" for i, v in enumerate(FRAME_STATUSES))
            raise CsvFormatError(
                name, row(k), f"frame_status {float(codes[k])!r} is not a code ({known})"
            )
        bad = valid & (codes != 0)
        if bad.any():
            k = _first_true(bad)
            raise CsvFormatError(
                name,
                row(k),
                f"a frame marked valid has frame_status {FRAME_STATUSES[int(codes[k])]}",
            )
    return FrameSet(
        t_s=t,
        position_mm=position,
        quat_wxyz=quat,
        valid=valid,
        host_time_s=extras.get("host_time_s"),
        device_frame=extras.get("device_frame"),
        frame_status=extras.get("frame_status"),
    )


def read_frames_csv(
    path_or_text: PathOrText, name: str | None = None, *, provenance: bool = True
) -> FrameSet:
    """Read ``frames.csv`` from a path (or from CSV text/bytes; see :func:`_load`);
    ``provenance`` as in :func:`load_frames_csv`."""
    if isinstance(path_or_text, bytes):
        return load_frames_csv(path_or_text, name or "frames.csv", provenance=provenance)
    if isinstance(path_or_text, str) and ("\n" in path_or_text or path_or_text == ""):
        return _kept(parse_frames_csv(path_or_text, name or "frames.csv"), provenance)
    path = Path(path_or_text)
    return load_frames_csv(path, name or path.name, provenance=provenance)


_FRAME_FORMATS = ["%.6f", "%.6f", "%.6f", "%.6f", "%.9f", "%.9f", "%.9f", "%.9f", "%d"]
_OPTIONAL_FORMATS = {"host_time_s": "%.6f", "device_frame": "%.17g", "frame_status": "%d"}
#: Rows formatted per numpy call when streaming, so memory stays bounded.
CSV_CHUNK_ROWS = 20_000


def frames_csv_columns(optional: Sequence[str] = ()) -> list[str]:
    """The ``frames.csv`` columns with these of :data:`FRAME_OPTIONAL_COLUMNS`."""
    return list(FRAME_COLUMNS) + [c for c in FRAME_OPTIONAL_COLUMNS if c in optional]


def frames_csv_rows(frames: FrameSet, optional: Sequence[str] = ()) -> Iterator[str]:
    """``frames.csv`` data lines (no header) in chunks of :data:`CSV_CHUNK_ROWS`."""
    cols = frames_csv_columns(optional)
    fmt = _FRAME_FORMATS + [_OPTIONAL_FORMATS[c] for c in cols[len(FRAME_COLUMNS) :]]
    line = ",".join(fmt) + "\n"
    for start in range(0, len(frames), CSV_CHUNK_ROWS):
        sl = slice(start, start + CSV_CHUNK_ROWS)
        parts: list[NDArray[np.float64]] = [
            frames.t_s[sl, None],
            frames.position_mm[sl],
            frames.quat_wxyz[sl],
            frames.valid[sl].astype(float)[:, None],
        ]
        parts += [getattr(frames, c)[sl, None] for c in cols[len(FRAME_COLUMNS) :]]
        block = np.hstack(parts)
        # One %-format over the whole block: the text np.savetxt writes, without its
        # Python loop over rows.
        yield (line * len(block)) % tuple(block.ravel().tolist())


def frames_csv_text(frames: FrameSet) -> str:
    """``frames.csv`` text. Positions to 1 nm, quaternions to 1e-9, times to 1 µs."""
    optional = [c for c in FRAME_OPTIONAL_COLUMNS if getattr(frames, c) is not None]
    header = ",".join(frames_csv_columns(optional)) + "\n"
    return header + "".join(frames_csv_rows(frames, optional))


def write_frames_csv(path: str | os.PathLike[str], frames: FrameSet) -> None:
    Path(path).write_text(frames_csv_text(frames), encoding="utf-8")


def _statuses(
    extras: dict[str, NDArray[np.float64]], valid: NDArray[np.bool_], k: int
) -> NDArray[np.float64] | None:
    """The fast path's ``frame_status`` column, when every code is a known one and only
    ``ok`` frames are marked valid (else the exact reader names the row)."""
    if "frame_status" not in extras:
        return None
    codes = extras["frame_status"][:k]
    if not np.isin(codes, np.arange(len(FRAME_STATUSES))).all() or (valid & (codes != 0)).any():
        raise _RescanError
    return codes
