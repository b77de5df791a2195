"""PLUS toolkit sequence metafiles (``.igs.mha``): tracked transforms per frame.

The file is a MetaImage text header of ``Key = value`` lines, then (after
``ElementDataFile = LOCAL``) optional binary pixel data, which is never read. Per-frame
fields are ``Seq_FrameNNNN_<Field>``; the ones used here:

* ``<Name>Transform``: 16 numbers, a row-major 4×4 homogeneous matrix in mm;
* ``<Name>TransformStatus``: ``OK`` or ``INVALID`` (missing means OK, as in PLUS);
* ``Timestamp`` (s) and, when present, ``FrameNumber``.

Two header styles occur in PLUS's own test data: the older one lists
``CustomFrameFieldNames`` and ``DefaultFrameTransformName`` and puts ``DimSize`` after the
frames; the newer one puts ``DimSize`` (and other keys, alphabetically) first, has no
``FrameNumber`` and may hold several transforms per frame. Both are read the same way,
because every key is parsed regardless of where it stands.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from app.core.data import FrameSet
from app.core.transforms import check_rotation_matrices, quat_wxyz_from_matrices
from app.importers import ImportFormatError, ImportResult, whole_input
from app.importers.pieces import (
    GrowingRows,
    LineTooLongError,
    Source,
    is_ascii_text,
    line_pieces,
    size_of,
)

_FRAME_KEY = re.compile(r"Seq_Frame(\d+)_(\w+)\Z")
_END_KEY = "ElementDataFile"
_END_LINE = re.compile(rb"(?m)^[ \t]*ElementDataFile[ \t]*=[^\n]*")
#: Lines holding the end key but not as a ``Key =`` line, looked at one by one before the
#: search hands over to the (slower, but linear) regular expression.
_END_TRIES = 64


def _end_line(raw: bytes) -> tuple[int, int] | None:
    """(start, end) of the first ``ElementDataFile = ...`` line, as ``_END_LINE`` finds it.

    ``bytes.find`` jumps to each occurrence of the key at memory speed; the regular
    expression has to try every line start of a header of hundreds of megabytes.
    """
    pos = 0
    for _ in range(_END_TRIES):
        k = raw.find(b"ElementDataFile", pos)
        if k < 0:
            return None
        start = raw.rfind(b"\n", 0, k) + 1
        match = _END_LINE.match(raw, start)
        if match is not None:
            return match.start(), match.end()
        nl = raw.find(b"\n", k)
        if nl < 0:
            return None
        pos = nl + 1
    match = _END_LINE.search(raw, pos)
    return None if match is None else (match.start(), match.end())


_SUFFIX = "Transform"


def _header_text(raw: bytes, name: str) -> tuple[list[str], bool]:
    """The header lines (up to and including ``ElementDataFile``), decoded strictly.

    Binary pixel data may follow the header, so only the bytes before the end of the
    ``ElementDataFile`` line are decoded. Returns the lines and whether that line was found.
    """
    if not raw.strip():
        raise ImportFormatError(name, None, "file is empty")
    match = _end_line(raw)
    head = raw[: match[1]] if match else raw
    if b"\x00" in head:
        line = head[: head.index(b"\x00")].count(b"\n") + 1
        raise ImportFormatError(
            name, line, "binary data in the header: not a PLUS sequence metafile"
        )
    try:
        text = head.decode("ascii")
    except UnicodeDecodeError as exc:
        line = head[: exc.start].count(b"\n") + 1
        raise ImportFormatError(
            name,
            line,
            f"non-ASCII byte 0x{head[exc.start]:02x} in the header: not a PLUS sequence metafile",
        ) from exc
    return text.split("\n"), match is not None


def _numbers(text: str, name: str, line: int, what: str, count: int) -> list[float]:
    parts = text.split()
    if len(parts) != count:
        raise ImportFormatError(name, line, f"{what} has {len(parts)} numbers, expected {count}")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        bad = next(p for p in parts if not _is_float(p))
        raise ImportFormatError(name, line, f"{what}: {bad!r} is not a number") from None
    if not all(np.isfinite(values)):
        raise ImportFormatError(name, line, f"{what} contains a non-finite number")
    return values


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _column(
    fields: dict[str, dict[int, tuple[int, str]]], field: str, n: int, count: int, name: str
) -> np.ndarray:
    """Field ``field`` of frames 0..n-1 as an (n, count) array, parsed in one numpy call.

    Only when that fails are the frames scanned one by one, to name the culprit's line.
    """
    per_frame = fields[field]
    missing = [i for i in range(n) if i not in per_frame]
    if missing:
        raise ImportFormatError(name, None, f"frame {missing[0]:04d} has no {field}")
    values = [per_frame[i][1] for i in range(n)]
    try:
        out = np.array(" ".join(values).split(), dtype=float)
        if out.size == n * count and np.isfinite(out).all():
            out = out.reshape(n, count)
            if all(len(v.split()) == count for v in values):
                return out
    except ValueError:
        pass
    for i in range(n):
        lineno, value = per_frame[i]
        _numbers(value, name, lineno, f"frame {i:04d} {field}", count)
    raise AssertionError("unreachable: the slow scan found no bad frame")  # pragma: no cover


def available_transforms(fields: dict[str, dict[int, tuple[int, str]]]) -> list[str]:
    return sorted(k[: -len(_SUFFIX)] for k in fields if k.endswith(_SUFFIX) and k != _SUFFIX)


def import_plus(raw: Source, name: str, *, transform: str | None = None) -> ImportResult:
    """Read one transform of a PLUS sequence metafile into frames.

    ``transform`` is the name without the ``Transform`` suffix (``ProbeToTracker``); a
    trailing ``Transform`` is accepted too. Without it, the file's
    ``DefaultFrameTransformName`` is used, or the only transform the file has.

    The header is tokenised by Arrow's CSV reader (``=`` as the delimiter) and its fields
    are parsed column by column in C++; anything unusual (a duplicated or missing frame,
    a bad number, a broken rule) sends the file to the exact line-by-line reader, which
    says what and where. A file (a ``Path`` or an open binary file) is read in pieces,
    never held whole.
    """
    fast = _import_plus_fast(raw, name, transform)
    if fast is not None:
        return fast
    return _import_plus_exact(whole_input(raw, name), name, transform=transform)


def _import_plus_exact(raw: bytes, name: str, *, transform: str | None = None) -> ImportResult:
    """The line-by-line reader: every rule, with the line of the first one broken."""
    lines, ended = _header_text(raw, name)
    if not ended:
        if not any(ln.lstrip().startswith(("ObjectType", "Seq_Frame")) for ln in lines):
            raise ImportFormatError(name, 1, "not a PLUS sequence metafile (no MetaImage header)")
        raise ImportFormatError(
            name, len(lines), "truncated: the header never reaches 'ElementDataFile = LOCAL'"
        )
    header: dict[str, tuple[int, str]] = {}
    # field name -> {frame index -> (line number, value)}
    fields: dict[str, dict[int, tuple[int, str]]] = {}
    for lineno, line in enumerate(lines, start=1):
        line = line.strip()
        if not line:
            continue
        key, sep, value = line.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ImportFormatError(name, lineno, f"expected 'Key = value', got {line[:60]!r}")
        value = value.strip()
        m = _FRAME_KEY.match(key)
        if m:
            per_frame = fields.setdefault(m.group(2), {})
            index = int(m.group(1))
            if index in per_frame:
                raise ImportFormatError(name, lineno, f"{key} is given twice")
            per_frame[index] = (lineno, value)
        else:
            header[key] = (lineno, value)
    if header.get("ObjectType", (0, ""))[1] != "Image" and not fields:
        raise ImportFormatError(name, None, "not a PLUS sequence metafile (no Seq_Frame fields)")
    if not fields:
        raise ImportFormatError(name, None, "the sequence has no frames (no Seq_Frame fields)")

    names = available_transforms(fields)
    chosen = _choose_transform(name, header, names, transform)
    tfield = chosen + _SUFFIX
    matrices = fields[tfield]
    stamps = fields.get("Timestamp")
    if stamps is None:
        raise ImportFormatError(name, None, "the frames have no Timestamp field")

    frame_ids = sorted(set().union(*(f.keys() for f in fields.values())))
    n = len(frame_ids)
    if frame_ids != list(range(n)):
        gap = next(i for i, f in enumerate(frame_ids) if f != i)
        raise ImportFormatError(name, None, f"frame {gap:04d} is missing from the sequence")
    statuses = fields.get(tfield + "Status", {})
    numbers = fields.get("FrameNumber")
    mats = _column(fields, tfield, n, 16, name).reshape(n, 4, 4)
    rot = np.ascontiguousarray(mats[:, :3, :3])
    t_s = _column(fields, "Timestamp", n, 1, name)[:, 0]
    device_frame = (
        np.arange(n, dtype=float)
        if numbers is None
        else _column(fields, "FrameNumber", n, 1, name)[:, 0]
    )
    status = np.array([statuses.get(i, (0, "OK"))[1].upper() for i in range(n)])
    located = {"matrix": matrices, "stamp": stamps, "status": statuses}
    first_frame_line = min(ln for f in fields.values() for ln, _ in f.values())
    return _finish(
        name,
        header,
        names,
        chosen,
        rot,
        mats[:, :3, 3],
        mats[:, 3, :],
        t_s,
        device_frame,
        status,
        lambda kind, i: located[kind][i],
        first_frame_line,
    )


class _RescanError(Exception):
    """The fast path met something the exact reader must judge (and locate)."""


#: Bytes of the header Arrow tokenises at a time: memory stays bounded by the columns.
FAST_BLOCK_BYTES = 4 * 1024 * 1024
_FRAME_KEY_RE2 = r"^Seq_Frame(?P<i>[0-9]+)_(?P<f>[0-9A-Za-z_]+)$"
_PREFIX = "Seq_Frame"
#: Frame-index digits the vectorised key check reads (longer ones go to the regex).
_MAX_DIGITS = 15
#: Keys of the first piece looked at in Python to learn the per-frame field names.
_SAMPLE_KEYS = 256


class _Field:
    """One per-frame field gathered over the pieces: frame indices and parsed values."""

    def __init__(self, kind: str, parse: bool) -> None:
        self.kind = kind  # "matrix", "number", "status" or "other"
        self.index: list[np.ndarray] = []
        self.values: list[np.ndarray] = []
        self.matrices: tuple[GrowingRows, GrowingRows] | None = None
        self.ok = parse  # every value parsed (False: not parsed, or one did not parse)


def _field_kind(fname: str) -> str:
    if fname.endswith(_SUFFIX) and fname != _SUFFIX:
        return "matrix"
    if fname in ("Timestamp", "FrameNumber"):
        return "number"
    if fname.endswith(_SUFFIX + "Status"):
        return "status"
    return "other"


def _offsets(arr: Any) -> tuple[np.ndarray, np.ndarray]:
    """(offsets, data bytes) of an Arrow string array, as numpy views."""
    bufs = arr.buffers()
    offs = np.frombuffer(bufs[1], dtype=np.int32, count=len(arr) + 1, offset=arr.offset * 4)
    data = np.frombuffer(bufs[2], dtype=np.uint8) if bufs[2] is not None else np.zeros(0, np.uint8)
    return offs, data


def _frame_index(
    offs: np.ndarray, data: np.ndarray, rows: np.ndarray, tail: int
) -> tuple[np.ndarray, np.ndarray]:
    """For keys ``Seq_Frame<digits>_<field>`` plus ``tail`` bytes (their end already
    matched): which rows have only digits between the prefix and the field, and their
    frame index. Keys are taken by their number of digits, a few groups in a recording."""
    start = offs[rows] + len(_PREFIX)
    digits = offs[rows + 1] - start - tail
    ok = np.zeros(len(rows), dtype=bool)
    index = np.zeros(len(rows), dtype=np.int64)
    counts = np.bincount(np.clip(digits, 0, _MAX_DIGITS + 1), minlength=_MAX_DIGITS + 2)
    for width in np.flatnonzero(counts[1 : _MAX_DIGITS + 1]) + 1:
        sel = np.flatnonzero(digits == width)
        d = data[start[sel, None] + np.arange(width)] - np.uint8(48)  # wraps below '0'
        ok[sel] = (d <= 9).all(axis=1)
        # at most 15 digits: exact in float64, and a BLAS product
        index[sel] = (d.astype(np.float64) @ (10.0 ** np.arange(width - 1, -1, -1))).astype(
            np.int64
        )
    return ok, index


#: Columns of a row-major 4x4 matrix's 16 numbers: the rotation, then the translation
#: and the last row (stored apart, so that the rotations are one contiguous stack).
_ROTATION_COLS = [0, 1, 2, 4, 5, 6, 8, 9, 10]
_OTHER_COLS = [3, 7, 11, 12, 13, 14, 15]


def _matrices_of(values: Any, pool: Any, dest: tuple[GrowingRows, GrowingRows]) -> bool:
    """16 finite numbers per value of an Arrow string array, appended to ``dest`` (the
    rotations and the rest); False when a value is not that.

    Split on ASCII whitespace only, which Python's ``str.split`` also splits on: a value
    with any other separator fails here and goes to the exact reader.
    """
    import pyarrow.compute as pc

    k = len(values)
    parsed = _numbers_of(pc.ascii_trim_whitespace(values, memory_pool=pool), 16, pool)
    if parsed is None:
        return False
    dest[0].reserve(k)[:] = parsed[:, _ROTATION_COLS]
    dest[1].reserve(k)[:] = parsed[:, _OTHER_COLS]
    dest[0].commit(k)
    dest[1].commit(k)
    return True


def _numbers_of(values: Any, count: int, pool: Any) -> np.ndarray | None:
    """``count`` finite numbers per row of an Arrow string array (trimmed), or None."""
    import pyarrow as pa
    import pyarrow.compute as pc

    parts = pc.ascii_split_whitespace(values, memory_pool=pool)
    if not pc.all(pc.equal(pc.list_value_length(parts), count)).as_py():
        return None
    try:
        flat = pc.cast(
            pc.list_flatten(parts, memory_pool=pool), pa.float64(), memory_pool=pool
        ).to_numpy(zero_copy_only=False)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return None
    if not np.isfinite(flat).all():
        return None
    return flat.reshape(-1, count)


def _number_of(values: Any, pool: Any) -> np.ndarray | None:
    """One finite number per value (surrounding spaces allowed), or None."""
    import pyarrow as pa
    import pyarrow.compute as pc

    try:
        out = pc.cast(
            pc.ascii_trim_whitespace(values, memory_pool=pool), pa.float64(), memory_pool=pool
        ).to_numpy(zero_copy_only=False)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return None
    return out if np.isfinite(out).all() else None


def _newlines(piece: memoryview) -> np.ndarray:
    return np.flatnonzero(np.frombuffer(piece, dtype=np.uint8) == 10)


def _end_in_piece(raw: bytes | bytearray, n: int, nl: np.ndarray) -> tuple[int, int] | None:
    """``_end_line(raw[:n])`` (newlines at ``nl``): what follows ``n`` is not looked at (in
    a reused buffer it is left over from an earlier piece).

    Only lines starting with 'E', a space or a tab can be the end line: their first bytes
    are compared at once, and only those few lines tried.
    """
    a = np.frombuffer(raw, dtype=np.uint8, count=n)
    starts = np.empty(len(nl) + 1, dtype=np.int64)
    starts[0] = 0
    starts[1:] = nl + 1
    starts = starts[starts < n]
    first = a[starts]
    tries = starts[(first == ord("E")) | (first == ord(" ")) | (first == ord("\t"))]
    if len(tries) > _END_TRIES:
        return _end_line(bytes(raw[:n]))
    for at in tries.tolist():
        m = _END_LINE.match(raw, at, n)
        if m is not None:
            return m.start(), m.end()
    return None


def _header_pieces(data: Source) -> Iterator[tuple[memoryview, np.ndarray]]:
    """The header's text up to its ``ElementDataFile`` line, in line-aligned pieces, each
    with the offsets of its newlines.

    Raises :class:`_RescanError` when the file has no such line, or binary or non-ASCII
    bytes before it (the exact reader names them).
    """
    if not isinstance(data, bytes):
        total = 0
        # each piece is done with before the next is read: one buffer serves them all
        for piece in line_pieces(data, FAST_BLOCK_BYTES, reuse=True):
            nl = _newlines(piece)
            # a piece views the bytes it was cut from, from its start
            match = _end_in_piece(piece.obj, len(piece), nl)  # type: ignore[arg-type]
            ends = match is not None
            if match is not None:
                piece = piece[: match[0]]
                nl = nl[nl < match[0]]
            if not is_ascii_text(piece):
                raise _RescanError
            total += len(piece)
            if len(piece):
                yield piece, nl
            if ends:
                if total == 0:
                    raise _RescanError
                return
        raise _RescanError  # never reached the end line
    match = _end_line(data)
    if match is None or match[0] == 0:
        raise _RescanError
    for piece in line_pieces(data, FAST_BLOCK_BYTES, end=match[0]):
        if not is_ascii_text(piece):
            raise _RescanError
        yield piece, _newlines(piece)


def _after(nl: np.ndarray, k: int) -> np.ndarray:
    """The newline offsets ``nl`` of a piece, for the piece cut at ``k``."""
    return nl[np.searchsorted(nl, k) :] - k


def _import_plus_fast(raw: Source, name: str, transform: str | None) -> ImportResult | None:
    """The whole import through Arrow and numpy, or None when the exact reader must look.

    The header is read in pieces (straight from disk for a file). Whole frames in the
    layout the first frame shows are read one frame per CSV row (``_read_frames``); the
    rest of each piece is tokenised by Arrow's CSV reader with ``=`` as the delimiter,
    each per-frame key matched to the field names already seen by its suffix, checked to
    be ``Seq_Frame<digits>_`` and its frame index read, all vectorised (the regular
    expression only for keys no known name fits), then each field's values parsed column
    by column (``_read_lines``).
    """
    import pyarrow as pa

    try:
        # glibc's allocator, not Arrow's default pool: mimalloc hands the batches' memory
        # back to the system and faults it in again, which doubled the CPU time here
        pool = pa.system_memory_pool()
        state = _FastState(size_of(raw), transform)
        for piece, nl in _header_pieces(raw):
            if not state.read(piece, nl, pool):
                return None
        if not state.flush(pool):
            return None
    except (_RescanError, LineTooLongError, OSError, pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return None
    except ValueError:
        return None
    return state.finish(name, transform)


#: A frame key in the layout PLUS writes, as its line starts: one space either side of '='.
_LAYOUT_KEY = re.compile(rb"Seq_Frame[0-9]+_([0-9A-Za-z_]+) = ")
_LAYOUT_LINE = re.compile(rb"Seq_Frame([0-9]+)_([0-9A-Za-z_]+) = ([^\n]*)\n")
#: Bytes at the start of a piece looked at to learn the layout or find a frame's start.
_LAYOUT_BYTES = 1 << 16
_DIGITS = re.compile(rb"Seq_Frame([0-9]+)_")
#: A matrix line's last eight bytes when its last row is "0 0 0 1", as one word.
_LAST_ROW = np.frombuffer(b" 0 0 0 1", dtype=np.uint64)[0]
#: Header lines read in Python: printable ASCII, tabs and newlines, at most this many bytes.
_PLAIN = re.compile(rb"[\x20-\x7e\t\n]*\Z")
_PLAIN_BYTES = 1 << 14
#: Bytes of key windows per byte of piece at most (PLUS's keys: about half a byte).
_WINDOW_BYTES_PER_BYTE = 4
#: Runs of frames in the layout read from one piece before the rest goes line by line.
_MAX_RUNS = 8
#: Blocks each piece's frames are cut into for Arrow's CSV reader to convert in parallel.
_CSV_BLOCKS = 4


class _Layout:
    """The fields of one frame in order, with the tokens of each value, as the first
    frame shows them; the CSV columns of a frame's lines joined into one row."""

    def __init__(
        self, names: list[str], kinds: list[str], tokens: list[int], short: bool = False
    ) -> None:
        import pyarrow as pa

        self.names = names
        self.kinds = kinds
        self.value_cols: list[list[str]] = []  # each field's value columns
        self.types: dict[str, Any] = {}
        j = 0
        for kind, t in zip(kinds, tokens, strict=True):
            # a key, '=', then the value's tokens; the keys and '=' are checked in the text
            read = t
            if short and kind == "matrix":  # "0_0_0_1" for the last row: one unread token
                t, read = 13, 12
            self.value_cols.append([f"c{k}" for k in range(j + 2, j + 2 + read)])
            # a status word is read as a bool: "OK" or "INVALID", any other fails the block
            typ = {"matrix": pa.float64(), "number": pa.float64(), "status": pa.bool_()}
            for k in range(j + 2, j + 2 + read):
                self.types[f"c{k}"] = typ.get(kind, pa.string())
            j += 2 + t
        self.columns = [f"c{k}" for k in range(j)]
        self.included = [c for cols in self.value_cols for c in cols]
        #: The same frames with each matrix's last row "0 0 0 1" seen in the text, joined
        #: to one token that is not converted.
        self.short = _Layout(names, kinds, tokens, True) if not short else None
        self.matrices = [c for c, kind in enumerate(kinds) if kind == "matrix"]

    @staticmethod
    def learn(head: bytes, state: _FastState) -> _Layout | bool:
        """The layout of the frame ``head`` starts with, or False when it is not regular
        (a line not ``Seq_Frame<digits>_<Field> = value``, a field twice, a value that is
        not what its kind needs); its fields are then known to ``state``."""
        pos = 0
        digits = None
        names: list[str] = []
        values: list[bytes] = []
        while True:
            m = _LAYOUT_LINE.match(head, pos)
            if m is None:
                return False
            if digits is not None and m.group(1) != digits:
                break
            digits = m.group(1)
            names.append(m.group(2).decode())
            values.append(m.group(3))
            pos = m.end()
        if len(set(names)) != len(names) or len(digits or b"") > _MAX_DIGITS:
            return False
        state.tail = " "  # keys in this layout end with one space before '='
        kinds: list[str] = []
        tokens: list[int] = []
        for fname, value in zip(names, values, strict=True):
            f = state._add_field(fname)
            t = len(value.split(b" "))
            kind = f.kind
            if kind == "matrix" and not f.ok:
                kind = "other"  # not the transform taken: its tokens are only checked
            need = {"matrix": 16, "number": 1, "status": 1}.get(kind)
            if need is not None and t != need:
                return False
            kinds.append(kind)
            tokens.append(t)
        return _Layout(names, kinds, tokens)


class _FastState:
    """What the fast path has gathered over the pieces so far."""

    def __init__(self, size: int, transform: str | None) -> None:
        self.size = size
        self.wanted = transform
        self.header: dict[str, tuple[int, str]] = {}
        self.fields: dict[str, _Field] = {}
        self.names: list[str] = []  # field names in the order first seen
        self.seen = 0  # rows read so far
        self.first_frame = -1
        self.tail = ""  # what follows the field name in a key before '=' (usually " ")
        self.layout: _Layout | bool | None = None  # False: the file does not follow one
        self.carry = b""  # the lines of a frame the last piece cut
        self.buf = np.empty(0, dtype=np.uint8)  # the frames' text, joined into rows

    def _add_field(self, fname: str) -> _Field:
        f = self.fields.get(fname)
        if f is None:
            kind = _field_kind(fname)
            parse = True
            if kind == "matrix":
                chosen = self._chosen_transform()
                parse = chosen is None or chosen == fname
            f = self.fields[fname] = _Field(kind, parse)
            self.names.append(fname)
        return f

    def _chosen_transform(self) -> str | None:
        """The transform field the import will take, when already known (else None)."""
        wanted = self.wanted
        if wanted is None:
            default = self.header.get("DefaultFrameTransformName")
            if default is None:
                return None
            wanted = default[1].strip()
        wanted = wanted.strip()
        return wanted if wanted.endswith(_SUFFIX) else wanted + _SUFFIX

    def read(self, piece: memoryview, nl: np.ndarray, pool: Any) -> bool:
        """Take one piece (its newlines at ``nl``); False when the exact reader must judge
        the file.

        Whole frames in the regular layout go to :meth:`_read_frames` (one CSV row per
        frame); what it declines, and every other line, to :meth:`_read_lines`. The lines
        of a frame cut by the piece's end wait for the next piece.
        """
        if self.layout is False:
            return self._read_lines(piece, pool)
        if self.carry:
            carry, self.carry = self.carry, b""
            cut = self._next_frame(piece)
            if cut is None:
                if not self._read_lines(memoryview(carry), pool):
                    return False
            else:
                joined = memoryview(carry + piece[:cut].tobytes())
                if not self._read_part(joined, _newlines(joined), pool, False):
                    return False
                piece = piece[cut:]
                nl = _after(nl, cut)
        return self._read_part(piece, nl, pool, True)

    def flush(self, pool: Any) -> bool:
        """Read the lines still waiting for a next piece (the file has ended)."""
        carry, self.carry = self.carry, b""
        return self._read_lines(memoryview(carry), pool) if carry else True

    def _next_frame(self, piece: memoryview) -> int | None:
        """Offset of the first of the piece's first few lines that starts a frame in the
        layout (its first field), or None."""
        assert isinstance(self.layout, _Layout)
        first = self.layout.names[0].encode()
        head = piece[:_LAYOUT_BYTES].tobytes()
        pos = 0
        for _ in range(len(self.layout.names)):
            m = _LAYOUT_KEY.match(head, pos)
            if m is not None and m.group(1) == first:
                return pos
            nl = head.find(b"\n", pos)
            if nl < 0:
                return None
            pos = nl + 1
        return None

    def _read_part(self, piece: memoryview, nl: np.ndarray, pool: Any, keep_tail: bool) -> bool:
        """Lines before the first frame's start, then runs of whole frames as rows, then
        the rest: kept for the next piece (``keep_tail``) when frames were read, else read
        line by line. The layout is learnt from the file's first frame."""
        if not len(piece):
            return True
        if self.layout is None:
            head = piece[:_LAYOUT_BYTES].tobytes()
            at = 0 if head.startswith(_PREFIX.encode()) else head.find(b"\n" + _PREFIX.encode()) + 1
            if at <= 0:  # no frame yet (or too far in): the header, line by line
                return self._read_lines(piece, pool)
            if not self._read_lines(piece[:at], pool):
                return False
            piece = piece[at:]
            nl = _after(nl, at)
            self.layout = _Layout.learn(piece[:_LAYOUT_BYTES].tobytes(), self)
            if not self.layout:
                return self._read_lines(piece, pool)
        k0 = self._next_frame(piece)
        if k0 is None:
            return self._read_lines(piece, pool)
        if k0 and not self._read_lines(piece[:k0], pool):
            return False
        piece = piece[k0:]
        nl = _after(nl, k0)
        a = np.frombuffer(piece, dtype=np.uint8)
        starts = np.empty(len(nl) + 1, dtype=np.int64)  # line starts, and the end
        starts[0] = 0
        starts[1:] = nl + 1
        n_fields = len(self.layout.names)  # type: ignore[union-attr]
        line = 0
        runs = 0
        while (nf := (len(nl) - line) // n_fields) > 0:
            runs += 1
            # a new run at each change of digit count or frame out of the layout; past a
            # few, the rest of the piece goes line by line (no CSV call per frame)
            took = self._read_frames(a, starts, line, nf, pool) if runs <= _MAX_RUNS else 0
            if not took:  # the rest of the whole frames line by line
                stop = line + nf * n_fields
                if not self._read_lines(piece[starts[line] : starts[stop]], pool):
                    return False
                line = stop
                break
            line += took * n_fields
        tail = piece[starts[line] :]
        if not len(tail):
            return True
        if keep_tail and line:
            self.carry = tail.tobytes()
            return True
        return self._read_lines(tail, pool)

    def _read_frames(self, a: np.ndarray, starts: np.ndarray, line: int, nf: int, pool: Any) -> int:
        """Up to ``nf`` whole frames in the layout from line ``line`` of ``a`` (lines
        starting at ``starts``), read as one CSV row each: how many, 0 when the first is
        not in the layout (nothing taken then).

        Each line is checked to start with its ``Seq_Frame<digits>_<Field> = `` (the first
        frame's digit count; the frame's digits in every line), as byte windows at the line
        starts; the frames up to the first that is not are taken. Their lines are joined
        with spaces and tokenised with ' ' as the delimiter, only the values converted, by
        Arrow's CSV reader. As no value token is a key or '=' (numbers, the status words
        and the other fields' tokens are checked), each line's key and '=' are in their
        own columns: the values are those the exact reader splits from each line.
        """
        import pyarrow as pa
        import pyarrow.csv as pacsv

        lay = self.layout
        assert isinstance(lay, _Layout)
        n_fields = len(lay.names)
        ls = starts[line : line + nf * n_fields].reshape(nf, n_fields)
        m = _DIGITS.match(a[ls[0, 0] : ls[0, 0] + 64].tobytes())
        if m is None or len(m.group(1)) > _MAX_DIGITS:
            return 0
        w = len(m.group(1))
        p = len(_PREFIX)
        # each line's first bytes against its key, all lines in one (frames, fields, bytes)
        # gather; past each key the bytes do not count, and the digits are compared to
        # the frame's first line
        keys = [f"{_PREFIX}{'0' * w}_{fname} = ".encode() for fname in lay.names]
        size = max(len(k) for k in keys)
        if len(a) < size or nf * n_fields * size > _WINDOW_BYTES_PER_BYTE * len(a):
            return 0  # a tiny piece, or keys so long their windows would outgrow it
        tmpl = np.zeros((n_fields, size), dtype=np.uint8)
        care = np.zeros((n_fields, size), dtype=np.uint8)
        for c, k in enumerate(keys):
            tmpl[c, : len(k)] = np.frombuffer(k, dtype=np.uint8)
            care[c, : len(k)] = 255
        care[:, p : p + w] = 0
        edge = len(a) - size
        win = np.lib.stride_tricks.sliding_window_view(a, size)[np.minimum(ls, edge)]
        over = ls > edge
        if over.any():  # the last lines, shorter than the longest key: padded with zeros
            tail = np.zeros(2 * size, dtype=np.uint8)
            tail[:size] = a[edge:]
            frame, field = np.nonzero(over)
            win[frame, field] = np.lib.stride_tricks.sliding_window_view(tail, size)[
                ls[frame, field] - edge
            ]
        found = win[:, :, p : p + w]
        digits = found[:, 0] - np.uint8(48)  # wraps below '0'
        same = found == found[:, :1]
        np.bitwise_xor(win, tmpl, out=win)
        np.bitwise_and(win, care, out=win)
        good = None  # per frame, worked out only when a check over all of them fails
        if not ((digits <= 9).all() and same.all() and not win.any()):
            good = (digits <= 9).all(axis=1)
            good &= same.all(axis=(1, 2)) & ~win.any(axis=(1, 2))
        took = nf if good is None else int(np.argmin(good)) if not good.all() else nf
        if not took:
            return 0
        index = (digits[:took].astype(np.float64) @ (10.0 ** np.arange(w - 1, -1, -1))).astype(
            np.int64
        )
        start = int(ls[0, 0])
        stop = int(starts[line + took * n_fields])
        if len(self.buf) < stop - start:  # one buffer for every piece: no new pages
            self.buf = np.empty(max(stop - start, 2 * len(self.buf)), dtype=np.uint8)
        buf = self.buf[: stop - start]
        buf[:] = a[start:stop]  # a copy: the input is never written to
        if n_fields > 1:  # each frame's lines joined by spaces
            buf[ls[:took, 1:].ravel() - 1 - start] = 32
        # matrices whose last row is " 0 0 0 1" (what PLUS writes): that row is known, and
        # joined by '_' into one token the reader does not convert
        ends = [
            starts[line + 1 + c : line + took * n_fields + 1 : n_fields] - 1 for c in lay.matrices
        ]
        if ends and all(
            len(e)
            and int(e[0]) >= 8
            and (
                np.lib.stride_tricks.sliding_window_view(a, 8)[e - 8].view(np.uint64) == _LAST_ROW
            ).all()
            for e in ends
        ):
            for e in ends:
                for back in (6, 4, 2):
                    buf[e - back - start] = 95
            assert lay.short is not None
            lay = lay.short
        try:
            table = pacsv.read_csv(
                pa.py_buffer(buf),
                read_options=pacsv.ReadOptions(
                    column_names=lay.columns,
                    # a few blocks converted on Arrow's threads: the rows stay in order
                    use_threads=True,
                    block_size=max(len(buf) // _CSV_BLOCKS + 1, 1 << 16),
                ),
                parse_options=pacsv.ParseOptions(
                    delimiter=" ", quote_char=False, double_quote=False, escape_char=False
                ),
                convert_options=pacsv.ConvertOptions(
                    column_types=lay.types,
                    include_columns=lay.included,
                    null_values=[],
                    strings_can_be_null=False,
                    quoted_strings_can_be_null=False,
                    check_utf8=False,  # the piece is ASCII
                    true_values=["OK"],
                    false_values=["INVALID"],
                ),
                memory_pool=pool,
            )
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            return 0
        del buf
        if table.num_rows != took:
            return 0

        def col(name: str) -> list[np.ndarray]:
            """A column's blocks as numpy arrays (numbers: views, not copies)."""
            return [b.to_numpy(zero_copy_only=False) for b in table.column(name).chunks]

        def finite(blocks: list[np.ndarray]) -> bool:
            # NaN and inf carry into a sum (a huge finite sum only declines the block)
            return all(np.isfinite(b.sum()) for b in blocks)

        taken: list[tuple[_Field, Any]] = []
        for c, fname in enumerate(lay.names):
            f = self.fields[fname]
            cols = lay.value_cols[c]
            kind = lay.kinds[c]
            if kind == "matrix":
                arrays: list[Any] = [col(j) for j in cols]
                if not all(finite(v) for v in arrays):
                    return 0
                if len(arrays) == 12:  # the last row, seen in the text
                    arrays += [0.0, 0.0, 0.0, 1.0]
                taken.append((f, arrays))
            elif kind == "number":
                v = col(cols[0])
                if not finite(v):
                    return 0
                taken.append((f, tuple(v)))
            elif kind == "status":
                taken.append((f, tuple(col(cols[0]))))
            else:  # not read, but none of its tokens may pass for a key or '='
                import pyarrow.compute as pc

                for j in cols:
                    v = table.column(j)
                    if (
                        pc.any(pc.starts_with(v, "Seq_Fram")).as_py()
                        or pc.any(pc.equal(v, "=")).as_py()
                    ):
                        return 0
                taken.append((f, None))
        for f, v in taken:
            f.index.append(index)
            if v is None or not f.ok:
                continue
            if isinstance(v, list):
                if f.matrices is None:
                    est = min(int(took * self.size / max(stop - start, 1) * 1.1) + 64, 1 << 22)
                    f.matrices = (GrowingRows(est, 9), GrowingRows(est, 7))
                for dest, which in zip(f.matrices, (_ROTATION_COLS, _OTHER_COLS), strict=True):
                    rows = dest.reserve(took)
                    for slot, number in enumerate(which):
                        if isinstance(v[number], float):
                            rows[:, slot] = v[number]
                            continue
                        at = 0
                        for block in v[number]:
                            rows[at : at + len(block), slot] = block
                            at += len(block)
                    dest.commit(took)
            else:
                f.values.extend(v)
        if self.first_frame < 0:
            self.first_frame = self.seen
        self.seen += took * n_fields
        return took

    def _plain_header(self, piece: memoryview) -> bool | None:
        """A few header lines without a frame key, read in Python as :meth:`_read_lines`
        reads them, or None when they are not that plain (printable ASCII and tabs, one
        '=' per line): Arrow's compute functions are then not even imported."""
        if len(piece) > _PLAIN_BYTES:
            return None
        text = piece.tobytes()
        if _PREFIX.encode() in text or not _PLAIN.match(text):
            return None
        rows = []
        for line in text.split(b"\n"):
            if not line:
                continue  # as Arrow's reader skips empty lines
            key, sep, value = line.partition(b"=")
            key = key.strip(b" \t")
            if not sep or not key or b"=" in value:
                return None
            rows.append((key.decode(), value.strip(b" \t").decode()))
        for j, (key_text, value_text) in enumerate(rows):
            self.header[key_text] = (self.seen + j, value_text)
        self.seen += len(rows)
        return True

    def _read_lines(self, piece: memoryview, pool: Any) -> bool:
        """Take any lines: Arrow's CSV reader with '=' as the delimiter, keys matched
        vectorised (the regular expression where no known field name fits)."""
        plain = self._plain_header(piece)
        if plain is not None:
            return plain

        import pyarrow as pa
        import pyarrow.compute as pc
        import pyarrow.csv as pacsv

        table = pacsv.read_csv(
            pa.py_buffer(piece),
            read_options=pacsv.ReadOptions(
                column_names=["key", "value"],
                use_threads=False,
                block_size=max(len(piece) + 1, 1 << 16),
            ),
            parse_options=pacsv.ParseOptions(
                delimiter="=", quote_char=False, double_quote=False, escape_char=False
            ),
            convert_options=pacsv.ConvertOptions(
                column_types={"key": pa.string(), "value": pa.string()},
                strings_can_be_null=False,
            ),
            memory_pool=pool,
        )
        m = table.num_rows
        if m == 0:
            return True
        key = table.column(0).combine_chunks()
        value = table.column(1).combine_chunks()
        del table
        offs, data = _offsets(key)
        prefix = pc.starts_with(key, _PREFIX).to_numpy(zero_copy_only=False)
        if not self.names and prefix.any():
            # learn the field names (and the spacing before '=') from the first keys;
            # the rest are matched by their ending, vectorised
            sample = key.take(pa.array(np.flatnonzero(prefix)[:_SAMPLE_KEYS])).to_pylist()
            for k in sample:
                fm = _FRAME_KEY.match(k.strip())
                if fm:
                    self._add_field(fm.group(2))
            self.tail = " " if all(k.endswith(" ") and not k.endswith("  ") for k in sample) else ""
        code = np.full(m, -1, dtype=np.int32)
        index = np.zeros(m, dtype=np.int64)
        for c, fname in enumerate(self.names):
            cand = prefix & (code < 0)
            ending = "_" + fname + self.tail
            cand &= pc.ends_with(key, ending).to_numpy(zero_copy_only=False)
            rows = np.flatnonzero(cand)
            if not len(rows):
                continue
            ok, idx = _frame_index(offs, data, rows, len(ending))
            code[rows[ok]] = c
            index[rows[ok]] = idx[ok]
        rest = np.flatnonzero(code < 0)
        if len(rest):
            keys = pc.utf8_trim_whitespace(key.take(pa.array(rest)), memory_pool=pool)
            if pc.any(pc.equal(pc.utf8_length(keys), 0)).as_py():
                return False
            ext = pc.extract_regex(keys, _FRAME_KEY_RE2, memory_pool=pool)
            is_frame = pc.is_valid(ext).to_numpy(zero_copy_only=False)
            head = rest[~is_frame]
            if len(head):
                ks = keys.filter(pa.array(~is_frame)).to_pylist()
                vs = pc.utf8_trim_whitespace(value.take(pa.array(head))).to_pylist()
                for j, k, v in zip(head, ks, vs, strict=True):
                    self.header[k] = (self.seen + int(j), v)
            if is_frame.any():
                fr = ext.filter(pa.array(is_frame))
                rows = rest[is_frame]
                index[rows] = pc.cast(fr.field("i"), pa.int64()).to_numpy(zero_copy_only=False)
                enc = pc.dictionary_encode(fr.field("f"))
                codes = enc.indices.to_numpy(zero_copy_only=False)
                for j, fname in enumerate(enc.dictionary.to_pylist()):
                    self._add_field(fname)
                    code[rows[codes == j]] = self.names.index(fname)
        frames = code >= 0
        if self.first_frame < 0 and frames.any():
            self.first_frame = self.seen + int(np.argmax(frames))
        for c in np.unique(code[frames]).tolist():
            fname = self.names[c]
            f = self.fields[fname]
            sel = code == c
            f.index.append(index[sel])
            if not f.ok or f.kind == "other":
                continue
            v = pc.filter(value, pa.array(sel), memory_pool=pool)
            parsed: np.ndarray | None = None
            if f.kind == "matrix":
                if f.matrices is None:
                    # frames in the file, estimated from this piece's share of it
                    est = int(len(v) * self.size / max(len(piece), 1) * 1.1) + 64
                    est = min(est, 1 << 22)
                    f.matrices = (GrowingRows(est, 9), GrowingRows(est, 7))
                if _matrices_of(v, pool, f.matrices):
                    continue
            elif f.kind == "number":
                parsed = _number_of(v, pool)
                if parsed is not None:
                    f.values.append(parsed)
            else:
                upper = pc.ascii_upper(pc.ascii_trim_whitespace(v, memory_pool=pool))
                ok = pc.equal(upper, "OK").to_numpy(zero_copy_only=False)
                bad = pc.equal(upper, "INVALID").to_numpy(zero_copy_only=False)
                parsed = ok if (ok | bad).all() else None
                if parsed is not None:
                    f.values.append(parsed)
            if parsed is None:
                f.ok = False
                f.matrices = None
                f.values.clear()
        self.seen += m
        return True

    def finish(self, name: str, transform: str | None) -> ImportResult | None:
        fields = self.fields
        if not fields:
            return None
        # fields read as rows share their blocks' frame indices: joined and checked once
        joined: dict[tuple[int, ...], np.ndarray] = {}
        index: dict[str, np.ndarray] = {}
        for k, fld in fields.items():
            if not fld.index:
                return None
            ids = tuple(map(id, fld.index))
            if ids not in joined:
                joined[ids] = np.concatenate(fld.index)
            index[k] = joined[ids]
        distinct = list(joined.values())
        n = max(int(i.max()) for i in distinct) + 1
        covered = np.zeros(n, dtype=bool)
        for i in distinct:
            if i.min() < 0 or (len(i) > 1 and not (np.diff(i) > 0).all()):
                return None  # duplicated or out of order: the exact reader says which
            covered[i] = True
        if not covered.all():
            return None
        header = self.header
        names = available_transforms(fields)  # type: ignore[arg-type]
        chosen = _choose_transform(name, header, names, transform)
        tfield = chosen + _SUFFIX

        def column(fname: str) -> np.ndarray | None:
            f = fields.get(fname)
            if f is None or not f.ok or len(index[fname]) != n:
                return None
            out = np.concatenate(f.values)
            f.values.clear()  # the pieces' parts are not kept beside the whole column
            return out

        f = fields.get(tfield)
        if f is None or f.matrices is None or not f.ok or f.matrices[0].n != n:
            return None
        rot, rest = (r.view() for r in f.matrices)
        t_s = column("Timestamp")
        if t_s is None:
            return None
        device_frame = np.arange(n, dtype=float)
        if "FrameNumber" in fields:
            numbers = column("FrameNumber")
            if numbers is None:
                return None
            device_frame = numbers
        status = np.ones(n, dtype=bool)  # already checked: every status is OK or INVALID
        sf = fields.get(tfield + "Status")
        if sf is not None:
            if not sf.ok:
                return None
            ok = np.concatenate(sf.values)
            status[index[tfield + "Status"][~ok]] = False
        dim = header.get("DimSize")
        if dim is not None:
            declared = dim[1].split()
            if not declared or not _is_float(declared[-1]) or int(float(declared[-1])) != n:
                return None

        def line_of(kind: str, i: int) -> tuple[int, str]:
            raise _RescanError

        fields.clear()
        try:
            return _finish(
                name,
                header,
                names,
                chosen,
                rot.reshape(n, 3, 3),
                rest[:, :3],
                rest[:, 3:],
                t_s,
                device_frame,
                status,
                line_of,
                self.first_frame,
            )
        except _RescanError:
            return None


def _finish(
    name: str,
    header: dict[str, tuple[int, str]],
    names: list[str],
    chosen: str,
    rot: np.ndarray,
    trans_mm: np.ndarray,
    bottom: np.ndarray,
    t_s: np.ndarray,
    device_frame: np.ndarray,
    status: np.ndarray,
    line_of: Callable[[str, int], tuple[int, str]],
    first_frame_line: int,
) -> ImportResult:
    """The checks and the frames, given the parsed columns of the chosen transform.

    ``line_of(kind, i)`` is the line number and text of frame ``i``'s ``matrix``, ``stamp``
    or ``status`` field, for messages (the fast path raises :class:`_RescanError` there).
    ``status`` holds the status words, or (from the fast path, which has checked them)
    whether each frame is valid.
    """
    n = len(t_s)
    tfield = chosen + _SUFFIX
    dim = header.get("DimSize")
    if dim is not None:
        declared = dim[1].split()
        if not declared or not _is_float(declared[-1]):
            raise ImportFormatError(name, dim[0], f"DimSize {dim[1]!r} is not a list of numbers")
        if int(float(declared[-1])) != n:
            raise ImportFormatError(
                name,
                dim[0],
                f"DimSize declares {int(float(declared[-1]))} frames but the header holds {n} "
                "(truncated or edited file?)",
            )
    if status.dtype == bool:  # the fast path has checked the words already
        valid = status
    else:
        unknown = ~np.isin(status, ["OK", "INVALID"])
        if unknown.any():
            i = int(np.argmax(unknown))
            lineno, text = line_of("status", i)
            raise ImportFormatError(
                name, lineno, f"frame {i:04d} status {text!r}: expected OK or INVALID"
            )
        valid = status == "OK"

    if np.any(np.diff(t_s) < 0):
        i = int(np.argmax(np.diff(t_s) < 0)) + 1
        raise ImportFormatError(
            name,
            line_of("stamp", i)[0],
            f"frame {i:04d} Timestamp {t_s[i]:g} s is earlier than the frame before",
        )
    bottom_bad = np.abs(bottom[:, 3] - 1.0) > 1e-6  # one column at a time: no (n, 4) copy
    for j in range(3):
        bottom_bad |= np.abs(bottom[:, j]) > 1e-6
    ok, reflection = check_rotation_matrices(rot)
    bad = valid & (~ok | bottom_bad)
    if bad.any():
        i = int(np.argmax(bad))
        why = (
            "last row is not 0 0 0 1"
            if bottom_bad[i]
            else "a reflection (det < 0), not a rotation"
            if reflection[i]
            else "not a rotation (rows not orthonormal)"
        )
        raise ImportFormatError(name, line_of("matrix", i)[0], f"frame {i:04d} {tfield} is {why}")

    # Invalid frames may hold anything (PLUS often writes identity or zeros); they keep
    # their position and get a NaN orientation when it is not a rotation.
    if ok.all():
        quat = quat_wxyz_from_matrices(rot)
    else:
        quat = np.full((n, 4), np.nan)
        if ok.any():
            quat[ok] = quat_wxyz_from_matrices(rot[ok])
    frames = FrameSet(
        t_s=t_s,
        position_mm=np.array(trans_mm, dtype=float),  # a copy, not a view of the parse
        quat_wxyz=quat,
        valid=valid,
        device_frame=device_frame,
    )
    style = "dimsize-first" if dim is not None and dim[0] < first_frame_line else "frames-first"
    return ImportResult(
        frames=frames,
        n_invalid=int((~valid).sum()),
        meta={"transform": chosen, "available_transforms": names, "header_style": style},
    )


def _choose_transform(
    name: str, header: dict[str, tuple[int, str]], names: list[str], transform: str | None
) -> str:
    if not names:
        raise ImportFormatError(name, None, "the frames hold no <Name>Transform fields")
    listing = ", ".join(names)
    if transform is not None:
        wanted = transform.strip()
        if wanted.endswith(_SUFFIX) and wanted[: -len(_SUFFIX)] in names:
            wanted = wanted[: -len(_SUFFIX)]
        if wanted not in names:
            raise ImportFormatError(
                name, None, f"no transform named {transform!r}; the file has: {listing}"
            )
        return wanted
    default = header.get("DefaultFrameTransformName")
    if default is not None:
        d = default[1].strip()
        d = d[: -len(_SUFFIX)] if d.endswith(_SUFFIX) else d
        if d in names:
            return d
    if len(names) == 1:
        return names[0]
    raise ImportFormatError(
        name, None, f"the file has several transforms; choose one with --transform: {listing}"
    )
