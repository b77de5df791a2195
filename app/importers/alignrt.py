"""AlignRT real-time deltas (``RealTimeDeltas_*.txt``).

The vendor does not publish the format; this is the best public reading (method notes §5):

* header lines ``Key:, value`` (11 of them in the files seen), then a CSV header;
* columns ``Elapsed Time (sec)``, ``D.VRT (cm)``, ``D.LNG (cm)``, ``D.LAT (cm)``,
  ``D.Rtn (deg)``, ``D.Roll (deg)``, ``D.Pitch (deg)``, ``XRayState``, whose names carry
  leading spaces; older files give the translations in ``(mm)``;
* a value of magnitude ≥ 999 marks a row where the surface was not tracked.

The CSV header is found by its ``Elapsed Time`` column rather than by counting lines, and
each translation column is converted by the unit in its own name. Invalid rows are kept,
with ``valid = 0`` and their values as recorded.

A surface system reports the motion of the surface relative to its reference, so the
frames are that motion directly (``δ_AM = 0``, ``R_AM = I`` at the reference).

**Assumed rotation convention** (not published): Pitch is about LAT, Roll about LNG and
Rtn (couch rotation) about VRT, composed as scipy's extrinsic ``"xyz"`` sequence
``[Pitch, Roll, Rtn]`` in the device axes ``(LAT, LNG, VRT)``, the same convention as the
phantom's ``[pitch, roll, yaw]``. The device axes are then mapped to ``x, y, z`` by the
per-device :mod:`~app.importers.mapping` (default ``x=LAT,y=LNG,z=VRT``); for the
sub-degree to few-degree deltas of QA, the composition order changes the result by far
less than the system's noise, and the calibration absorbs any fixed rotation.
"""

from __future__ import annotations

import csv
import io
import re
from typing import NoReturn

import numpy as np
from scipy.spatial.transform import Rotation

from app.core.data import FrameSet
from app.importers import ImportFormatError, ImportResult, decode_text
from app.importers.mapping import AxisMapping, MappingError, parse_mapping

#: The device's translation axes, in the order the mapping refers to them.
DEVICE_AXES: tuple[str, ...] = ("LAT", "LNG", "VRT")
#: Rotation columns in the order of the assumed Euler sequence (about LAT, LNG, VRT).
ROTATION_COLUMNS: tuple[str, ...] = ("PITCH", "ROLL", "RTN")
INVALID_THRESHOLD = 999.0
EXPECTED_HEADER_LINES = 11
_UNIT_TO_MM = {"mm": 1.0, "cm": 10.0}
_COLUMN = re.compile(r"^\s*D\.(\w+)\s*\(\s*(\w+)\s*\)\s*$", re.IGNORECASE)
_TIME = re.compile(r"^\s*elapsed\s+time\s*\(\s*(sec|s|ms)\s*\)\s*$", re.IGNORECASE)


def import_alignrt(
    raw: bytes, name: str, *, mapping: str | dict[str, str] | AxisMapping | None = None
) -> ImportResult:
    text = decode_text(raw, name)
    try:
        axis_map = parse_mapping(mapping, DEVICE_AXES)
    except MappingError as exc:
        raise ImportFormatError(name, None, str(exc)) from exc

    rows = list(csv.reader(io.StringIO(text)))
    header_row = next(
        (i for i, r in enumerate(rows) if any(_TIME.match(c) for c in r)),
        None,
    )
    if header_row is None:
        raise ImportFormatError(
            name, None, "no CSV header with an 'Elapsed Time (sec)' column: not AlignRT deltas"
        )
    meta: dict[str, str] = {}
    for i, r in enumerate(rows[:header_row]):
        if not any(c.strip() for c in r):
            continue
        key = r[0].strip().rstrip(":").strip()
        if not key:
            raise ImportFormatError(name, i + 1, "header line has no key")
        meta[key] = ",".join(c.strip() for c in r[1:]).strip()

    header = rows[header_row]
    hline = header_row + 1
    time_col = next(j for j, c in enumerate(header) if _TIME.match(c))
    time_unit = header[time_col].split("(")[-1].rstrip(" )").strip().lower()
    time_scale = 1e-3 if time_unit == "ms" else 1.0
    cols: dict[str, tuple[int, float]] = {}
    for j, c in enumerate(header):
        m = _COLUMN.match(c)
        if not m:
            continue
        axis, unit = m.group(1).upper(), m.group(2).lower()
        if axis in cols:
            raise ImportFormatError(name, hline, f"column D.{m.group(1)} appears twice")
        if axis in DEVICE_AXES:
            if unit not in _UNIT_TO_MM:
                raise ImportFormatError(
                    name, hline, f"column {c.strip()!r}: unit {unit!r} is not cm or mm"
                )
            cols[axis] = (j, _UNIT_TO_MM[unit])
        elif axis in ROTATION_COLUMNS:
            if unit not in ("deg", "degree", "degrees"):
                raise ImportFormatError(
                    name, hline, f"column {c.strip()!r}: unit {unit!r} is not deg"
                )
            cols[axis] = (j, 1.0)
    missing = [a for a in DEVICE_AXES + ROTATION_COLUMNS if a not in cols]
    if missing:
        names = ", ".join(f"D.{a.capitalize() if a in ROTATION_COLUMNS else a}" for a in missing)
        raise ImportFormatError(name, hline, f"missing column(s) {names}")

    needed = [time_col] + [cols[a][0] for a in DEVICE_AXES + ROTATION_COLUMNS]
    width = max(needed) + 1
    body = [(ln, r) for ln, r in enumerate(rows[header_row + 1 :], start=header_row + 2) if r]
    body = [(ln, r) for ln, r in body if any(c.strip() for c in r)]
    if not body:
        raise ImportFormatError(name, hline, "no data rows after the column header")
    short = next(((ln, len(r)) for ln, r in body if len(r) < width), None)
    if short is not None:
        raise ImportFormatError(
            name, short[0], f"row has {short[1]} fields, expected at least {width} (truncated?)"
        )
    try:  # one numpy conversion; the row-by-row scan below only locates a failure
        values = np.array([[r[j] for j in needed] for _, r in body], dtype=float)
    except ValueError:
        values = None
    if values is None or not np.isfinite(values).all():
        _locate_bad_cell(body, needed, header, name)
    assert values is not None

    t_s = values[:, 0] * time_scale
    lines = np.array([ln for ln, _ in body])
    if np.any(np.diff(t_s) < 0):
        k = int(np.argmax(np.diff(t_s) < 0)) + 1
        raise ImportFormatError(name, int(lines[k]), "elapsed time goes backwards")
    deltas = values[:, 1:]
    valid = ~(np.abs(deltas) >= INVALID_THRESHOLD).any(axis=1)
    scale = np.array([cols[a][1] for a in DEVICE_AXES])
    pos_dev_mm = deltas[:, :3] * scale
    rot_dev = Rotation.from_euler("xyz", deltas[:, 3:], degrees=True)
    position_mm = axis_map.apply_positions(pos_dev_mm)
    xyzw = axis_map.apply_rotations(rot_dev).as_quat()
    quat = xyzw[:, [3, 0, 1, 2]]

    warnings = [axis_map.warning] if axis_map.warning else []
    if len(meta) != EXPECTED_HEADER_LINES:
        warnings.append(
            f"{len(meta)} header lines before the column header, not the usual "
            f"{EXPECTED_HEADER_LINES}: check that this is a real-time deltas file"
        )
    units = {a: ("cm" if cols[a][1] == 10.0 else "mm") for a in DEVICE_AXES}
    frames = FrameSet(t_s=t_s, position_mm=position_mm, quat_wxyz=quat, valid=valid)
    return ImportResult(
        frames=frames,
        n_invalid=int((~valid).sum()),
        warnings=tuple(warnings),
        meta={"header": meta, "units": units, "mapping": axis_map.spec},
    )


def _locate_bad_cell(
    body: list[tuple[int, list[str]]], needed: list[int], header: list[str], name: str
) -> NoReturn:
    """Raise the precise error for the first cell that is not a finite number."""
    for ln, r in body:
        for j in needed:
            cell = r[j].strip()
            try:
                v = float(cell)
            except ValueError:
                raise ImportFormatError(
                    name, ln, f"column {header[j].strip()!r}: {cell!r} is not a number"
                ) from None
            if not np.isfinite(v):
                raise ImportFormatError(
                    name, ln, f"column {header[j].strip()!r}: {cell!r} is not a finite number"
                )
    raise AssertionError("unreachable: no bad cell found")  # pragma: no cover
