"""HTTP-push batches: a tracker-side program posts frames as JSON; this validates them.

The batch format (``trackqa.push/1``, docs/importers.md)::

    {
      "schema": "trackqa.push/1",          // optional
      "device": "polaris-1",               // optional, free text
      "frames": [
        {"t_s": 12.250, "x_mm": 1.0, "y_mm": 2.0, "z_mm": 3.0,
         "qw": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0,
         "valid": 1, "device_frame": 4711}    // valid defaults to 1; device_frame optional
      ]
    }

``t_s`` is the tracker's clock; the receiving service stamps ``host_time_s`` itself.
A valid frame needs all seven pose numbers, finite, in range, with a unit quaternion
(normalised when within 1e-3 of unit); an invalid frame may give ``null`` for them, which
becomes NaN. Times must increase strictly, within the batch and after the previous batch
(``after_t_s``). Unknown keys are refused, so a misspelt field never passes silently.
Every refusal is an :class:`~app.importers.ImportFormatError` naming the frame and field.
"""

from __future__ import annotations

import json
import math
import operator
import re
from typing import Any

import numpy as np
import orjson

from app.core.data import FrameSet
from app.core.text import check_text
from app.importers import ImportFormatError

SCHEMA = "trackqa.push/1"
MAX_BATCH_BYTES = 4 * 1024 * 1024
MAX_FRAMES = 10_000
#: No tracker sees further than this from its origin; beyond it a unit is surely wrong.
MAX_ABS_POSITION_MM = 10_000.0
#: Covers both session-relative seconds and Unix time.
MAX_ABS_TIME_S = 1e10
QUAT_NORM_TOL = 1e-3
POSE_KEYS: tuple[str, ...] = ("x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz")
FRAME_KEYS: frozenset[str] = frozenset(("t_s", "valid", "device_frame", *POSE_KEYS))
BATCH_KEYS: frozenset[str] = frozenset(("schema", "device", "frames"))
#: A batch is three levels deep (batch, frames list, frame); anything much deeper is an
#: attack on the JSON parser's recursion, refused before parsing.
MAX_DEPTH = 8

_JSON_STRING_RE = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_NON_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")
_NON_STRUCTURE = bytes(b for b in range(256) if b not in b'[]{}"\\')


def json_nesting_depth(raw: bytes | str) -> int:
    """How deeply arrays and objects nest in a JSON text, found without parsing it.

    Brackets inside strings do not count. Linear in the length and small in memory, so a
    megabyte of ``[`` is refused before ``json.loads`` recurses into it.
    """
    data = raw.encode("utf-8", "surrogatepass") if isinstance(raw, str) else bytes(raw)
    structure = data.translate(None, _NON_STRUCTURE)
    if b"\\" not in structure:
        # No escapes: every quote opens or closes a string, so what lies between the odd
        # and even quotes is string text (the common case, without a regex over the text).
        brackets = b"".join(structure.split(b'"')[::2])
    else:
        brackets = _JSON_STRING_RE.sub(b"", data).translate(None, _NON_BRACKETS)
    if not brackets:
        return 0
    codes = np.frombuffer(brackets, dtype=np.uint8)
    step = np.where((codes == 0x5B) | (codes == 0x7B), 1, -1)
    return int(np.cumsum(step).max())


def _reject_constant(token: str) -> float:
    raise ValueError(f"{token} is not allowed (JSON numbers must be finite)")


def _number(value: Any, where: str, name: str, *, nullable: bool) -> float:
    if value is None and nullable:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, int | float):
        got = "null" if value is None else f"{type(value).__name__} {json.dumps(value)[:30]}"
        raise ImportFormatError(name, where, f"must be a number, got {got}")
    try:
        v = float(value)
    except OverflowError:  # an integer beyond any float
        v = math.inf
    if not math.isfinite(v):
        raise ImportFormatError(name, where, "must be finite")
    return v


def parse_push_batch(
    data: bytes | str | dict[str, Any],
    *,
    received_at_s: float | None = None,
    after_t_s: float | None = None,
    max_frames: int = MAX_FRAMES,
    max_bytes: int = MAX_BATCH_BYTES,
    name: str = "push",
) -> FrameSet:
    """Validate one pushed batch and return its frames.

    ``received_at_s`` (host clock) becomes every frame's ``host_time_s``; ``after_t_s`` is
    the last ``t_s`` already accepted for this session, so batches cannot overlap.
    """
    fast: tuple[np.ndarray, ...] | None = None
    if isinstance(data, dict):
        doc: Any = data
    else:
        raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
        if len(raw) > max_bytes:
            raise ImportFormatError(
                name, None, f"batch is {len(raw)} bytes, more than the limit of {max_bytes}"
            )
        # orjson stops at 1024 levels by itself, so it may read first. A clean batch is
        # three levels deep by construction; anything else is measured before it can get
        # any other answer, so the deep batch is refused for its depth, as always.
        try:
            doc = orjson.loads(raw)
        except orjson.JSONDecodeError:
            doc = None  # the standard parser says why, or reads what orjson refuses
        fast = _shallow_columns(doc, max_frames)
        if fast is None and json_nesting_depth(raw) > MAX_DEPTH:
            raise ImportFormatError(name, None, f"batch is nested deeper than {MAX_DEPTH} levels")
        try:
            if doc is None:
                doc = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
        except RecursionError:
            raise ImportFormatError(name, None, "batch is nested too deeply") from None
        except UnicodeDecodeError as exc:
            raise ImportFormatError(name, None, f"batch is not UTF-8 (offset {exc.start})") from exc
        except ValueError as exc:
            raise ImportFormatError(name, None, f"batch is not valid JSON: {exc}") from exc
    if not isinstance(doc, dict):
        raise ImportFormatError(name, None, "batch must be a JSON object with a 'frames' list")
    unknown = sorted(set(doc) - BATCH_KEYS)
    if unknown:
        raise ImportFormatError(name, None, f"unknown key {unknown[0]!r} in the batch")
    if "schema" in doc and doc["schema"] != SCHEMA:
        raise ImportFormatError(name, "schema", f"expected {SCHEMA!r}, got {doc['schema']!r}")
    if "device" in doc:
        if not isinstance(doc["device"], str) or len(doc["device"]) > 100:
            raise ImportFormatError(name, "device", "must be a string of at most 100 characters")
        try:
            check_text(doc["device"])
        except ValueError as exc:
            raise ImportFormatError(name, "device", str(exc)) from None
    frames = doc.get("frames")
    if not isinstance(frames, list):
        raise ImportFormatError(name, "frames", "must be a list of frame objects")
    n = len(frames)
    if n == 0:
        raise ImportFormatError(name, "frames", "is empty")
    if n > max_frames:
        raise ImportFormatError(
            name, "frames", f"has {n} frames, more than the limit of {max_frames} per batch"
        )

    if fast is None:
        fast = _clean_columns(frames)
    if fast is not None:
        t_s, pose, valid, device_frame, has_device_frame = fast
    else:
        t_s, pose, valid, device_frame, has_device_frame = _scan_frames(frames, name)
    return _checked(
        t_s, pose, valid, device_frame, has_device_frame, received_at_s, after_t_s, name
    )


def _shallow_columns(doc: Any, max_frames: int) -> tuple[np.ndarray, ...] | None:
    """The clean columns of a parsed batch, when they also prove it three levels deep.

    The batch's own values other than ``frames`` are scalars and every frame is an object
    of numbers (:func:`_clean_columns`), so nothing nests further. None otherwise.
    """
    if not isinstance(doc, dict):
        return None
    frames = doc.get("frames")
    if not isinstance(frames, list) or not 0 < len(frames) <= max_frames:
        return None
    if any(isinstance(v, list | dict) for k, v in doc.items() if k != "frames"):
        return None
    return _clean_columns(frames)


_NUMBER_TYPES = frozenset((int, float))
_POSE_TYPES = frozenset((int, float, type(None)))  # null: only in an invalid frame
_VALID_TYPES = frozenset((int, bool))


def _clean_columns(frames: list[Any]) -> tuple[np.ndarray, ...] | None:
    """The columns of a batch in one go, or None when the frame-by-frame scan must look.

    Clean means: every frame an object with the same known keys, ``t_s`` and all seven
    pose numbers among them, every value a finite JSON number, ``valid`` 0, 1, true or
    false, and ``null`` only for the pose numbers of an invalid frame — exactly what the
    scan accepts without a message. The columns are checked by type (C-level ``map``
    over each column) and converted by numpy, never frame by frame in Python.
    """
    first = frames[0]
    if not isinstance(first, dict):
        return None
    keys = tuple(first)
    if not (set(keys) <= FRAME_KEYS and "t_s" in keys and all(k in keys for k in POSE_KEYS)):
        return None
    if set(map(type, frames)) != {dict}:
        return None
    # Every frame holds the first frame's keys (a missing one is a KeyError below) and no
    # more of them (same length), so all key sets are equal. One list per column, not a
    # tuple per frame: ten thousand small tracked objects would wake the garbage collector.
    if set(map(len, frames)) != {len(keys)}:
        return None
    n = len(frames)
    try:
        col: dict[str, np.ndarray] = {}
        nulls = False
        for k in keys:
            values = list(map(operator.itemgetter(k), frames))
            types = set(map(type, values))
            allowed = _POSE_TYPES if k in POSE_KEYS else _VALID_TYPES if k == "valid" else None
            if not types <= (allowed or _NUMBER_TYPES):
                return None
            # numpy turns a null into NaN itself, in the same C loop as the numbers
            nulls = nulls or type(None) in types
            col[k] = np.array(values, dtype=float)
    except (KeyError, OverflowError, TypeError, ValueError):
        return None
    if "valid" in col:
        v = col["valid"]
        if not ((v == 0) | (v == 1)).all():
            return None
        valid = v == 1
    else:
        valid = np.ones(n, dtype=bool)
    t_s = col["t_s"]
    if not np.isfinite(t_s).all() or (np.abs(t_s) > MAX_ABS_TIME_S).any():
        return None
    pose = np.column_stack([col[k] for k in POSE_KEYS])
    finite = np.isfinite(pose)
    # orjson and the standard parser refuse NaN and Infinity, so a NaN here was a null
    # (allowed in an invalid frame) and an infinity an overflowing number (refused)
    if nulls:
        if np.isinf(pose).any() or not finite[valid].all():
            return None
    elif not finite.all():
        return None
    has = "device_frame" in col
    if has and not np.isfinite(col["device_frame"]).all():
        return None
    device_frame = col["device_frame"] if has else np.full(n, np.nan)
    return t_s, pose, valid, device_frame, np.full(n, has)


def _scan_frames(frames: list[Any], name: str) -> tuple[np.ndarray, ...]:
    """Frame by frame, raising the precise error for the first bad field."""
    n = len(frames)
    t_s = np.empty(n)
    pose = np.empty((n, 7))
    valid = np.ones(n, dtype=bool)
    device_frame = np.full(n, np.nan)
    has_device_frame = np.zeros(n, dtype=bool)
    for i, f in enumerate(frames):
        at = f"frames[{i}]"
        if not isinstance(f, dict):
            raise ImportFormatError(name, at, "must be an object")
        unknown = sorted(set(f) - FRAME_KEYS)
        if unknown:
            allowed = ", ".join(sorted(FRAME_KEYS))
            raise ImportFormatError(name, at, f"unknown key {unknown[0]!r}; allowed: {allowed}")
        v = f.get("valid", 1)
        if v not in (0, 1) or v is None:
            raise ImportFormatError(name, f"{at}.valid", f"must be 0, 1, true or false, got {v!r}")
        valid[i] = bool(v)
        if "t_s" not in f:
            raise ImportFormatError(name, at, "t_s is missing")
        t_s[i] = _number(f["t_s"], f"{at}.t_s", name, nullable=False)
        if abs(t_s[i]) > MAX_ABS_TIME_S:
            raise ImportFormatError(name, f"{at}.t_s", f"{t_s[i]:g} s is out of range")
        for q, key in enumerate(POSE_KEYS):
            if key not in f and valid[i]:
                raise ImportFormatError(name, at, f"{key} is missing from a valid frame")
            pose[i, q] = _number(f.get(key), f"{at}.{key}", name, nullable=not valid[i])
        if "device_frame" in f:
            device_frame[i] = _number(f["device_frame"], f"{at}.device_frame", name, nullable=False)
            has_device_frame[i] = True
    return t_s, pose, valid, device_frame, has_device_frame


def _checked(
    t_s: np.ndarray,
    pose: np.ndarray,
    valid: np.ndarray,
    device_frame: np.ndarray,
    has_device_frame: np.ndarray,
    received_at_s: float | None,
    after_t_s: float | None,
    name: str,
) -> FrameSet:
    """The rules across frames (range, unit quaternion, time order) and the FrameSet."""
    n = len(t_s)
    if has_device_frame.any() and not has_device_frame.all():
        i = int(np.argmin(has_device_frame))
        raise ImportFormatError(
            name, f"frames[{i}]", "device_frame is missing (give it in every frame or none)"
        )
    position = pose[:, :3]
    far = valid & (np.abs(position) > MAX_ABS_POSITION_MM).any(axis=1)
    if far.any():
        i = int(np.argmax(far))
        raise ImportFormatError(
            name,
            f"frames[{i}]",
            f"position {np.round(position[i], 3).tolist()} mm is beyond ±{MAX_ABS_POSITION_MM:g} "
            "mm (wrong unit?)",
        )
    quat = pose[:, 3:]
    norm = np.linalg.norm(quat, axis=1)
    bad = valid & ~(np.abs(norm - 1.0) <= QUAT_NORM_TOL)
    if bad.any():
        i = int(np.argmax(bad))
        raise ImportFormatError(
            name, f"frames[{i}]", f"quaternion norm {norm[i]:.6g} is not 1 (qw, qx, qy, qz)"
        )
    step = np.diff(t_s)
    if np.any(step <= 0):
        i = int(np.argmax(step <= 0)) + 1
        raise ImportFormatError(
            name,
            f"frames[{i}].t_s",
            f"{t_s[i]:.9g} s does not follow {t_s[i - 1]:.9g} s (frames must be sorted by time)",
        )
    if after_t_s is not None and t_s[0] <= after_t_s:
        raise ImportFormatError(
            name,
            "frames[0].t_s",
            f"{t_s[0]:.9g} s is not after the previous batch's last frame ({after_t_s:.9g} s)",
        )
    with np.errstate(invalid="ignore", divide="ignore"):
        quat = np.where((norm > 0)[:, None], quat / norm[:, None], np.nan)
    host = None if received_at_s is None else np.full(n, float(received_at_s))
    return FrameSet(
        t_s=t_s,
        position_mm=position.copy(),
        quat_wxyz=quat,
        valid=valid,
        host_time_s=host,
        device_frame=device_frame if has_device_frame.all() else None,
    )
