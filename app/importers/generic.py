"""Generic CSV with a column mapping, for any tracker that can export a table.

The column spec is ``key=COLUMN`` pairs separated by commas, naming the file's header
columns (surrounding spaces ignored), plus options::

    t=Time,x=PosX,y=PosY,z=PosZ,qw=Q0,qx=Qx,qy=Qy,qz=Qz,valid=State,unit=cm

* ``t``: time column (required); ``time_unit=s|ms`` (default ``s``).
* ``x``, ``y``, ``z``: position columns; ``unit=mm|cm|m`` (default ``mm``).
* the orientation, exactly one of:
  ``qw, qx, qy, qz`` (scalar-first unit quaternion; normalised if within 1e-3 of unit);
  ``rx, ry, rz`` Euler angles in degrees, composed as ``euler=SEQ`` (scipy sequence,
  default ``xyz``: extrinsic about x, y, z, the phantom's convention);
  ``matrix=COLUMN``: 16 consecutive columns from ``COLUMN``, a row-major 4×4 in ``unit``,
  whose last column is the position (then ``x, y, z`` are not given).
* ``valid=COLUMN`` (optional): ``1/0``, ``true/false``, ``yes/no``, ``ok/invalid``,
  ``ok/missing``. Without it every frame is valid.
* ``sep=comma|semicolon|tab`` (default: guessed from the header line).

Empty cells are allowed only in invalid rows; they become NaN. The per-device axis
mapping (``x=-Y,y=X,z=Z``, device axes ``X, Y, Z`` being the file's x, y, z) is applied
after the unit conversion.
"""

from __future__ import annotations

import csv
import io
import itertools
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from app.core.data import FrameSet
from app.core.transforms import check_rotation_matrices, quat_wxyz_from_matrices
from app.importers import ImportFormatError, ImportResult, decode_text, whole_input
from app.importers.mapping import AxisMapping, MappingError, parse_mapping
from app.importers.pieces import (
    GrowingRows,
    LineTooLongError,
    Source,
    line_pieces,
    size_of,
)

DEVICE_AXES: tuple[str, ...] = ("X", "Y", "Z")
DEFAULT_COLUMNS = "t=t_s,x=x_mm,y=y_mm,z=z_mm,qw=qw,qx=qx,qy=qy,qz=qz"
_COLUMN_KEYS = ("t", "x", "y", "z", "qw", "qx", "qy", "qz", "rx", "ry", "rz", "matrix", "valid")
_OPTIONS = {
    "unit": ("mm", "cm", "m"),
    "time_unit": ("s", "ms"),
    "sep": ("comma", "semicolon", "tab"),
    "euler": None,
}
_UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
_SEPARATORS = {"comma": ",", "semicolon": ";", "tab": "\t"}
_TRUE = {"1", "true", "yes", "ok", "valid", "visible", "tracked"}
_FALSE = {"0", "false", "no", "invalid", "missing", "not_tracked", "partially_out_of_volume"}
QUAT_NORM_TOL = 1e-3


class ColumnSpecError(ValueError):
    pass


def parse_columns(spec: str | dict[str, str] | None) -> dict[str, str]:
    """Validate a column spec into ``{key: column or option value}``."""
    if spec is None:
        spec = DEFAULT_COLUMNS
    if isinstance(spec, dict):
        items = [(str(k).strip().lower(), str(v).strip()) for k, v in spec.items()]
    else:
        items = []
        for part in spec.split(","):
            if part.count("=") != 1:
                raise ColumnSpecError(
                    f"column spec: {part.strip()!r} is not of the form key=COLUMN"
                )
            k, v = part.split("=")
            items.append((k.strip().lower(), v.strip()))
    out: dict[str, str] = {}
    for k, v in items:
        if k not in _COLUMN_KEYS and k not in _OPTIONS:
            allowed = ", ".join(_COLUMN_KEYS + tuple(_OPTIONS))
            raise ColumnSpecError(f"column spec: unknown key {k!r}; allowed: {allowed}")
        if k in out:
            raise ColumnSpecError(f"column spec: {k} is given twice")
        if not v:
            raise ColumnSpecError(f"column spec: {k} has no value")
        choices = _OPTIONS.get(k)
        if choices is not None and v.lower() not in choices:
            raise ColumnSpecError(f"column spec: {k}={v!r}; expected one of {', '.join(choices)}")
        out[k] = v.lower() if k in _OPTIONS else v
    if "t" not in out:
        raise ColumnSpecError("column spec: the time column t= is required")
    kinds = [
        kind
        for kind, keys in (
            ("quaternion", "qw qx qy qz"),
            ("euler", "rx ry rz"),
            ("matrix", "matrix"),
        )
        if any(k in out for k in keys.split())
    ]
    if len(kinds) != 1:
        raise ColumnSpecError(
            "column spec: give exactly one orientation: qw,qx,qy,qz or rx,ry,rz or matrix="
            + (f" (got {' and '.join(kinds)})" if kinds else "")
        )
    need = {"quaternion": "qw qx qy qz x y z", "euler": "rx ry rz x y z", "matrix": "matrix"}
    missing = [k for k in need[kinds[0]].split() if k not in out]
    if missing:
        raise ColumnSpecError(f"column spec: missing {', '.join(missing)}")
    if kinds[0] == "matrix" and any(k in out for k in "xyz"):
        raise ColumnSpecError("column spec: with matrix= the position comes from the matrix")
    if "euler" in out and kinds[0] != "euler":
        raise ColumnSpecError("column spec: euler= only applies with rx, ry, rz")
    if "euler" in out:
        try:
            Rotation.from_euler(out["euler"], [0.0, 0.0, 0.0])
        except ValueError as exc:
            raise ColumnSpecError(f"column spec: euler={out['euler']!r}: {exc}") from None
    out["_kind"] = kinds[0]
    return out


def _parse_valid(cell: str) -> bool | None:
    c = cell.strip().lower()
    if c in _TRUE:
        return True
    if c in _FALSE:
        return False
    return None


def import_generic_csv(
    raw: Source,
    name: str,
    *,
    columns: str | dict[str, str] | None = None,
    mapping: str | dict[str, str] | AxisMapping | None = None,
) -> ImportResult:
    try:
        spec = parse_columns(columns)
    except ColumnSpecError as exc:
        raise ImportFormatError(name, None, str(exc)) from exc
    try:
        axis_map = parse_mapping(mapping, DEVICE_AXES)
    except MappingError as exc:
        raise ImportFormatError(name, None, str(exc)) from exc
    fast = _arrow_import(raw, name, spec, axis_map)
    if fast is not None:
        return fast
    text = decode_text(whole_input(raw, name), name)
    first = text.split("\n", 1)[0]
    delimiter = _delimiter(spec, first)
    rows = list(csv.reader(io.StringIO(text), delimiter=delimiter))
    header = [c.strip() for c in rows[0]]
    numeric, valid_col = _columns_of(spec, header, name)

    body = [(ln, r) for ln, r in enumerate(rows[1:], start=2) if any(c.strip() for c in r)]
    if not body:
        raise ImportFormatError(name, 1, "no data rows after the header")
    width = max([*numeric, valid_col or 0]) + 1
    fast_values = _fast_values(body, numeric, valid_col, width)
    if fast_values is not None:
        values, valid = fast_values
    else:
        values, valid = _scan_values(body, numeric, valid_col, width, header, name)
    lines = np.array([ln for ln, _ in body])
    return _build(values, valid, lambda k: int(lines[k]), spec, axis_map, name)


def _delimiter(spec: dict[str, str], first: str) -> str:
    sep = spec.get("sep")
    if sep:
        return _SEPARATORS[sep]
    if "\t" in first:
        return "\t"
    return ";" if first.count(";") > first.count(",") else ","


def _columns_of(spec: dict[str, str], header: list[str], name: str) -> tuple[list[int], int | None]:
    """The file's column indices for the numbers (t, then position/orientation) and valid."""
    lookup = {c: j for j, c in enumerate(header)}
    lookup_ci = {c.lower(): j for j, c in enumerate(header)}

    def col(key: str) -> int:
        wanted = spec[key]
        j = lookup.get(wanted, lookup_ci.get(wanted.lower()))
        if j is None:
            raise ImportFormatError(
                name, 1, f"no column {wanted!r} (for {key}); the header has: {', '.join(header)}"
            )
        return j

    kind = spec["_kind"]
    if kind == "matrix":
        start = col("matrix")
        if start + 16 > len(header):
            raise ImportFormatError(
                name, 1, f"matrix= needs 16 columns from {spec['matrix']!r}, the header ends first"
            )
        numeric = [col("t"), *range(start, start + 16)]
    else:
        rot_keys = ("qw", "qx", "qy", "qz") if kind == "quaternion" else ("rx", "ry", "rz")
        numeric = [col(k) for k in ("t", "x", "y", "z", *rot_keys)]
    return numeric, (col("valid") if "valid" in spec else None)


class _RescanError(Exception):
    """The fast path met a problem; the exact reader will say which and where."""


def _arrow_import(
    raw: Source, name: str, spec: dict[str, str], axis_map: AxisMapping
) -> ImportResult | None:
    """The import with Arrow's CSV reader, or None when the exact reader must look.

    Only a clean file takes this path: every row as wide as the header, no blank row,
    every number one Arrow parses, every validity flag known, and no rule broken. The
    file is parsed in pieces (read one at a time from a ``Path`` or an open file), each piece's
    numbers copied straight into one preallocated table.
    """
    import pyarrow as pa

    try:
        return _arrow_pieces(raw, name, spec, axis_map)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, ValueError, LineTooLongError, OSError):
        return None


def _arrow_pieces(
    raw: Source, name: str, spec: dict[str, str], axis_map: AxisMapping
) -> ImportResult | None:
    import pyarrow as pa
    import pyarrow.csv as pacsv

    # glibc's allocator, not Arrow's default pool (mimalloc gives memory back to the
    # system and faults it in again, which cost more than the parse here)
    pool = pa.system_memory_pool()
    size = size_of(raw)
    values: GrowingRows | None = None
    flags: list[np.ndarray] = []
    names: list[str] = []
    wanted: list[str] = []
    types: dict[str, Any] = {}
    valid_col: int | None = None
    for piece in line_pieces(raw):
        a = np.frombuffer(piece, dtype=np.uint8)
        if len(a) and a.min() == 0:
            return None  # a NUL byte: the exact reader names its line
        skip = 0
        if values is None:  # the first piece: the header line
            cut = bytes(piece[: min(len(piece), 1 << 20)]).find(b"\n")
            if cut <= 0:
                return None
            try:
                first = bytes(piece[:cut]).decode("utf-8").removeprefix("\ufeff").rstrip("\r")
            except UnicodeDecodeError:
                return None
            delimiter = _delimiter(spec, first)
            try:
                header = [c.strip() for c in next(csv.reader([first], delimiter=delimiter))]
                numeric, valid_col = _columns_of(spec, header, name)
            except (ImportFormatError, csv.Error, StopIteration):
                return None
            names = [f"c{j}" for j in range(len(header))]
            wanted = [names[j] for j in numeric]
            types = dict.fromkeys(wanted, pa.float64())
            if valid_col is not None:
                types[names[valid_col]] = pa.string()
            # rows in the file, estimated from the first piece's bytes per row
            rows_here = max(bytes(piece).count(b"\n"), 1)
            est = int(rows_here * size / max(len(piece), 1) * 1.1) + 64
            # time, position, orientation apart (each its own array, made the frames in
            # place by ``_build``), or time and the 16 matrix entries
            bounds = (0, 1, 4, len(wanted)) if spec["_kind"] != "matrix" else (0, 1, len(wanted))
            pairs = list(itertools.pairwise(bounds))
            tables = [GrowingRows(est, b - a) for a, b in pairs]
            slots = [(i, j - a) for i, (a, b) in enumerate(pairs) for j in range(a, b)]
            values = tables[0]
            skip = 1
        table = pacsv.read_csv(
            pa.py_buffer(piece),
            read_options=pacsv.ReadOptions(
                column_names=names,
                skip_rows=skip,
                use_threads=False,
                block_size=max(len(piece) + 1, 1 << 16),
            ),
            parse_options=pacsv.ParseOptions(delimiter=delimiter, newlines_in_values=False),
            convert_options=pacsv.ConvertOptions(
                column_types=types,
                include_columns=list(dict.fromkeys([*wanted, *types])),
                null_values=[""],
                strings_can_be_null=False,
            ),
            memory_pool=pool,
        )
        k = table.num_rows
        if k == 0:
            continue
        outs = [tb.reserve(k) for tb in tables]
        for (i, j), c in zip(slots, wanted, strict=True):  # one copy per column, into place
            outs[i][:, j] = table.column(c).to_numpy()
        for tb in tables:
            tb.commit(k)
        del outs
        if valid_col is not None:
            cells = table.column(names[valid_col])
            digits = _digit_flags(cells)
            if digits is not None:
                flags.append(digits)
            else:  # other spellings (" OK", "True"): trimmed and lower-cased, then looked up
                import pyarrow.compute as pc

                cells = pc.utf8_lower(
                    pc.utf8_trim_whitespace(cells, memory_pool=pool), memory_pool=pool
                )
                is_true = pc.is_in(cells, value_set=pa.array(sorted(_TRUE))).to_numpy()
                is_false = pc.is_in(cells, value_set=pa.array(sorted(_FALSE))).to_numpy()
                if not (is_true | is_false).all():
                    return None
                flags.append(np.asarray(is_true, dtype=bool))
        del table
    if values is None or values.n == 0:
        return None
    parts = [t.take() for t in tables]
    del tables
    n = len(parts[0])
    valid = np.ones(n, dtype=bool) if valid_col is None else np.concatenate(flags)
    flags.clear()
    # the exact reader's rules: a time in every row, finite numbers in the valid ones
    if not np.isfinite(parts[0]).all():
        return None
    for part in parts[1:]:
        if valid.all():
            if not np.isfinite(part).all():
                return None
        elif not np.isfinite(part[valid]).all():
            return None
    numbers: np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray] = (
        (parts[0][:, 0], parts[1], parts[2]) if len(parts) == 3 else np.hstack(parts)
    )
    del parts

    def line_of(k: int) -> int:
        raise _RescanError

    try:
        return _build(numbers, valid, line_of, spec, axis_map, name)
    except _RescanError:
        return None


def _digit_flags(cells: Any) -> np.ndarray | None:
    """The flags of a string column holding only ``0`` and ``1`` (the usual spelling),
    read from its buffers without a string kernel; None when any cell is spelt otherwise."""
    parts = []
    for chunk in cells.chunks:
        n = len(chunk)
        if n == 0:
            continue
        if chunk.null_count:
            return None
        _, offsets_buf, data_buf = chunk.buffers()
        offsets = np.frombuffer(offsets_buf, dtype=np.int32, count=n + 1, offset=4 * chunk.offset)
        if not (np.diff(offsets) == 1).all():
            return None
        chars = np.frombuffer(data_buf, dtype=np.uint8)[offsets[:-1]]
        if not ((chars == ord("0")) | (chars == ord("1"))).all():
            return None
        parts.append(chars == ord("1"))
    return np.concatenate(parts) if parts else np.zeros(0, dtype=bool)


#: Rows computed at a time where a whole-table temporary would cost memory, not speed.
_ROWS_AT_A_TIME = 1 << 16


def _scaled(block: np.ndarray, factor: float) -> np.ndarray:
    """``block * factor`` as a new contiguous array, computed in place."""
    out = np.array(block, dtype=float)
    if factor != 1.0:
        out *= factor
    return out


def _negative_zero(a: np.ndarray) -> bool:
    zero = a == 0.0
    return bool(zero.any() and np.signbit(a[zero]).any())


def _row_norms(rot: np.ndarray, rot_ok: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(np.where(rot_ok[:, None], rot, 0.0), axis=1)``, the same numbers,
    computed a block of rows at a time instead of with two whole-table temporaries."""
    out = np.empty(len(rot))
    for s in range(0, len(rot), _ROWS_AT_A_TIME):
        part = slice(s, s + _ROWS_AT_A_TIME)
        block = rot[part] if rot_ok[part].all() else np.where(rot_ok[part, None], rot[part], 0.0)
        # the squares summed in the reduction's own order, a column at a time
        acc = block[:, 0] * block[:, 0]
        for j in range(1, block.shape[1]):
            acc += block[:, j] * block[:, j]
        out[part] = np.sqrt(acc)
    return out


def _build(
    values: np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray],
    valid: np.ndarray,
    line_of: Callable[[int], int],
    spec: dict[str, str],
    axis_map: AxisMapping,
    name: str,
) -> ImportResult:
    """Frames from the parsed numbers, checking the rules; ``line_of(k)`` locates row k.

    ``values`` is the (n, columns) table, or (for the quaternion and Euler layouts) its
    time, position and orientation columns as three arrays of the caller's that may be
    overwritten: the frames are then made in them, without a copy.
    """
    kind = spec["_kind"]
    owned = isinstance(values, tuple)
    if isinstance(values, tuple):
        t_raw, pos_raw, rot = values
    else:
        t_raw, pos_raw, rot = values[:, 0], values[:, 1:4], values[:, 4:]
    factor = 1e-3 if spec.get("time_unit") == "ms" else 1.0
    if owned:
        t_s = t_raw
        if factor != 1.0:
            t_s *= factor
    else:
        t_s = t_raw * factor
    if not np.isfinite(t_s).all():
        k = int(np.argmax(~np.isfinite(t_s)))
        raise ImportFormatError(name, line_of(k), "time must be a finite number")
    if np.any(np.diff(t_s) < 0):
        k = int(np.argmax(np.diff(t_s) < 0)) + 1
        raise ImportFormatError(name, line_of(k), "time goes backwards")
    to_mm = _UNIT_TO_MM[spec.get("unit", "mm")]

    n = len(t_s)
    if kind == "matrix":
        assert not isinstance(values, tuple)
        quat = np.full((n, 4), np.nan)
        mats = values[:, 1:].reshape(n, 4, 4)
        pos = mats[:, :3, 3] * to_mm
        ok, reflection = check_rotation_matrices(mats[:, :3, :3])
        bad = valid & ~ok
        if bad.any():
            k = int(np.argmax(bad))
            why = "a reflection (det < 0)" if reflection[k] else "not a rotation"
            raise ImportFormatError(name, line_of(k), f"the 4x4 matrix is {why}")
        rot_ok = ok
        if ok.any():
            quat[ok] = quat_wxyz_from_matrices(mats[:, :3, :3] if ok.all() else mats[ok, :3, :3])
    else:
        if owned:
            pos = pos_raw
            if to_mm != 1.0:
                pos *= to_mm
        else:
            pos = _scaled(pos_raw, to_mm)
        rot_ok = np.isfinite(rot).all(axis=1)
        if kind == "quaternion":
            norm = _row_norms(rot, rot_ok)
            bad = valid & (np.abs(norm - 1.0) > QUAT_NORM_TOL)
            if bad.any():
                k = int(np.argmax(bad))
                raise ImportFormatError(name, line_of(k), f"quaternion norm {norm[k]:.6g} is not 1")
            rot_ok &= norm > 0
            if owned:  # normalised in place: the orientation columns become the quaternions
                quat = rot
                np.divide(rot, norm[:, None], out=quat, where=rot_ok[:, None])
                quat[~rot_ok] = np.nan
            else:
                quat = np.full((n, 4), np.nan)
                np.divide(rot, norm[:, None], out=quat, where=rot_ok[:, None])
        else:
            quat = np.full((n, 4), np.nan)
            seq = spec.get("euler", "xyz")
            if rot_ok.any():
                r = Rotation.from_euler(seq, rot[rot_ok], degrees=True)
                quat[rot_ok] = r.as_quat()[:, [3, 0, 1, 2]]
    position_mm = pos
    # ``p @ I`` is ``p`` itself for finite numbers, except that a -0.0 beside a
    # non-negative number becomes +0.0: only then, or with NaN (which the product spreads
    # over the row), or for a real mapping is the product taken, in place, a block of
    # rows at a time (each row's product is independent of the others)
    if not (axis_map.is_identity and np.isfinite(pos).all() and not _negative_zero(pos)):
        for s in range(0, n, _ROWS_AT_A_TIME):
            position_mm[s : s + _ROWS_AT_A_TIME] = axis_map.apply_positions(
                pos[s : s + _ROWS_AT_A_TIME]
            )
    if not axis_map.is_identity and rot_ok.any():
        r = Rotation.from_quat(quat[rot_ok][:, [1, 2, 3, 0]])
        quat[rot_ok] = axis_map.apply_rotations(r).as_quat()[:, [3, 0, 1, 2]]
    frames = FrameSet(t_s=t_s, position_mm=position_mm, quat_wxyz=quat, valid=valid)
    warnings = (axis_map.warning,) if axis_map.warning else ()
    return ImportResult(
        frames=frames,
        n_invalid=int((~valid).sum()),
        warnings=warnings,
        meta={"columns": {k: v for k, v in spec.items() if not k.startswith("_")}},
    )


def _fast_values(
    body: list[tuple[int, list[str]]], numeric: list[int], valid_col: int | None, width: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """All cells converted in one numpy call, or None when anything needs a precise error."""
    if any(len(r) < width for _, r in body):
        return None
    cells = np.array([[r[j].strip() for j in numeric] for _, r in body], dtype=str)
    if valid_col is None:
        valid = np.ones(len(body), dtype=bool)
    else:
        flags = np.char.lower(np.array([r[valid_col].strip() for _, r in body], dtype=str))
        if not np.isin(flags, list(_TRUE | _FALSE)).all():
            return None
        valid = np.isin(flags, list(_TRUE))
    empty = cells == ""
    if (empty & valid[:, None]).any() or empty[:, 0].any():
        return None
    try:
        values = np.where(empty, "nan", cells).astype(float)
    except ValueError:
        return None
    if not np.isfinite(values[valid]).all():
        return None
    return values, valid


def _scan_values(
    body: list[tuple[int, list[str]]],
    numeric: list[int],
    valid_col: int | None,
    width: int,
    header: list[str],
    name: str,
) -> tuple[np.ndarray, np.ndarray]:
    """Row by row, raising the precise error for the first bad cell."""
    values = np.full((len(body), len(numeric)), np.nan)
    valid = np.ones(len(body), dtype=bool)
    for k, (ln, r) in enumerate(body):
        if len(r) < width:
            raise ImportFormatError(
                name, ln, f"row has {len(r)} fields, expected at least {width} (truncated?)"
            )
        if valid_col is not None:
            v = _parse_valid(r[valid_col])
            if v is None:
                raise ImportFormatError(
                    name,
                    ln,
                    f"column {header[valid_col]!r}: {r[valid_col].strip()!r} is not a validity "
                    "flag (1/0, true/false, ok/invalid)",
                )
            valid[k] = v
        for q, j in enumerate(numeric):
            cell = r[j].strip()
            if not cell and not valid[k] and q > 0:
                continue
            try:
                values[k, q] = float(cell)
            except ValueError:
                raise ImportFormatError(
                    name, ln, f"column {header[j]!r}: {cell!r} is not a number"
                ) from None
            if not np.isfinite(values[k, q]) and valid[k]:
                raise ImportFormatError(name, ln, f"column {header[j]!r}: {cell!r} in a valid row")
    return values, valid
