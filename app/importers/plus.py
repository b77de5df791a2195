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
from collections.abc import Callable
from typing import Any

import numpy as np

from app.core.data import FrameSet
from app.core.transforms import check_rotation_matrices, quat_wxyz_from_matrices
from app.importers import ImportFormatError, ImportResult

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


def import_plus(raw: bytes, name: str, *, transform: str | None = None) -> ImportResult:
    """Read one transform of a PLUS sequence metafile into frames.

    ``transform`` is the name without the ``Transform`` suffix (``ProbeToTracker``); a
    trailing ``Transform`` is accepted too. Without it, the file's
    ``DefaultFrameTransformName`` is used, or the only transform the file has.

    The header is tokenised by Arrow's CSV reader (``=`` as the delimiter) and its fields
    are parsed column by column in C++; anything unusual (a duplicated or missing frame,
    a bad number, a broken rule) sends the file to the exact line-by-line reader, which
    says what and where.
    """
    fast = _import_plus_fast(raw, name, transform)
    if fast is not None:
        return fast
    return _import_plus_exact(raw, name, transform=transform)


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
        mats,
        t_s,
        device_frame,
        status,
        lambda kind, i: located[kind][i],
        first_frame_line,
    )


class _RescanError(Exception):
    """The fast path met something the exact reader must judge (and locate)."""


#: Bytes of the header Arrow tokenises at a time: memory stays bounded by the columns.
FAST_BLOCK_BYTES = 16 * 1024 * 1024
_FRAME_KEY_RE2 = r"^Seq_Frame(?P<i>[0-9]+)_(?P<f>[0-9A-Za-z_]+)$"


class _Field:
    """One per-frame field gathered over the batches: frame indices and parsed values."""

    def __init__(self) -> None:
        self.index: list[np.ndarray] = []
        self.values: list[np.ndarray] = []
        self.ok = True  # every value parsed


def _numbers_of(values: Any, count: int, pool: Any) -> np.ndarray | None:
    """``count`` finite numbers per row of an Arrow string array, or None."""
    import pyarrow as pa
    import pyarrow.compute as pc

    parts = pc.utf8_split_whitespace(values, memory_pool=pool)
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


def _import_plus_fast(raw: bytes, name: str, transform: str | None) -> ImportResult | None:
    """The whole import through Arrow, or None when the exact reader must look."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.csv as pacsv

    match = _end_line(raw)
    if match is None:
        return None
    end = match[0]
    if end == 0 or raw.find(b"\x00", 0, end) >= 0:
        return None
    if int(np.frombuffer(raw, dtype=np.uint8, count=end).max()) >= 128:
        return None  # not ASCII
    try:
        # glibc's allocator, not Arrow's default pool: mimalloc hands the batches' memory
        # back to the system and faults it in again, which doubled the CPU time here
        pool = pa.system_memory_pool()
        reader = pacsv.open_csv(
            pa.py_buffer(memoryview(raw)[:end]),
            read_options=pacsv.ReadOptions(
                column_names=["key", "value"], use_threads=False, block_size=FAST_BLOCK_BYTES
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
        header: dict[str, tuple[int, str]] = {}
        fields: dict[str, _Field] = {}
        seen = 0
        first_frame = -1
        for batch in reader:
            key = pc.utf8_trim_whitespace(batch.column(0), memory_pool=pool)
            value = pc.utf8_trim_whitespace(batch.column(1), memory_pool=pool)
            if pc.any(pc.equal(pc.utf8_length(key), 0)).as_py():
                return None
            ext = pc.extract_regex(key, _FRAME_KEY_RE2, memory_pool=pool)
            is_frame = pc.is_valid(ext).to_numpy(zero_copy_only=False)
            rest = np.flatnonzero(~is_frame)
            if len(rest):
                ks = key.take(pa.array(rest)).to_pylist()
                vs = value.take(pa.array(rest)).to_pylist()
                for j, k, v in zip(rest, ks, vs, strict=True):
                    header[k] = (seen + int(j), v)
            if is_frame.any():
                if first_frame < 0:
                    first_frame = seen + int(np.argmax(is_frame))
                mask = pa.array(is_frame)
                fr = pc.filter(ext, mask, memory_pool=pool)
                idx = pc.cast(fr.field("i"), pa.int64()).to_numpy(zero_copy_only=False)
                vals = pc.filter(value, mask, memory_pool=pool)
                enc = pc.dictionary_encode(fr.field("f"))
                codes = enc.indices.to_numpy(zero_copy_only=False)
                for code, fname in enumerate(enc.dictionary.to_pylist()):
                    sel = codes == code
                    f = fields.setdefault(fname, _Field())
                    f.index.append(idx[sel])
                    if not f.ok:
                        continue
                    v = pc.filter(vals, pa.array(sel), memory_pool=pool)
                    if fname.endswith(_SUFFIX) and fname != _SUFFIX:
                        parsed = _numbers_of(v, 16, pool)
                    elif fname in ("Timestamp", "FrameNumber"):
                        parsed = _numbers_of(v, 1, pool)
                    elif fname.endswith(_SUFFIX + "Status"):
                        upper = pc.utf8_upper(v)
                        ok = pc.equal(upper, "OK").to_numpy(zero_copy_only=False)
                        bad = pc.equal(upper, "INVALID").to_numpy(zero_copy_only=False)
                        parsed = ok if (ok | bad).all() else None
                    else:
                        continue
                    if parsed is None:
                        f.ok = False
                    else:
                        f.values.append(parsed)
            seen += batch.num_rows
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, ValueError):
        return None
    if not fields:
        return None
    index = {k: np.concatenate(f.index) for k, f in fields.items()}
    n = max(int(i.max()) for i in index.values()) + 1
    covered = np.zeros(n, dtype=bool)
    for i in index.values():
        if i.min() < 0 or (len(i) > 1 and not (np.diff(i) > 0).all()):
            return None  # duplicated or out of order: the exact reader says which
        covered[i] = True
    if not covered.all():
        return None
    names = available_transforms(fields)  # type: ignore[arg-type]
    chosen = _choose_transform(name, header, names, transform)
    tfield = chosen + _SUFFIX

    def column(fname: str) -> np.ndarray | None:
        f = fields.get(fname)
        if f is None or not f.ok or len(index[fname]) != n:
            return None
        out = np.concatenate(f.values)
        f.values.clear()  # the batches' parts are not kept beside the whole column
        return out

    mats = column(tfield)
    t_s = column("Timestamp")
    if mats is None or t_s is None:
        return None
    device_frame = np.arange(n, dtype=float)
    if "FrameNumber" in fields:
        numbers = column("FrameNumber")
        if numbers is None:
            return None
        device_frame = numbers[:, 0]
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

    try:
        return _finish(
            name,
            header,
            names,
            chosen,
            mats.reshape(n, 4, 4),
            t_s[:, 0].copy(),
            device_frame,
            status,
            line_of,
            first_frame,
        )
    except _RescanError:
        return None


def _finish(
    name: str,
    header: dict[str, tuple[int, str]],
    names: list[str],
    chosen: str,
    mats: np.ndarray,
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
    bottom_bad = np.abs(mats[:, 3, :] - [0.0, 0.0, 0.0, 1.0]).max(axis=1) > 1e-6
    ok, reflection = check_rotation_matrices(mats[:, :3, :3])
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
    quat = np.full((n, 4), np.nan)
    if ok.any():
        quat[ok] = quat_wxyz_from_matrices(mats[:, :3, :3] if ok.all() else mats[ok, :3, :3])
    frames = FrameSet(
        t_s=t_s,
        position_mm=mats[:, :3, 3].copy(),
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
