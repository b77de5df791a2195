"""CSV exports of NDI Track and of NDI's sample application (Combined API).

One row per tool per camera frame. The columns trackqa reads (names compared without
case, spaces, ``#`` or ``_``; the first of a repeated name counts, since the sample
application repeats ``Tx,Ty,Tz`` for each marker):

* ``Frame#`` (the camera's frame number) and ``PortHandle`` (the tool);
* ``Q0, Qx, Qy, Qz`` and ``Tx, Ty, Tz`` (mm): the tool's pose in the camera's frame;
* optional: ``Error`` (RMS, mm; read for its check only), the status (``Status``,
  ``TransformStatus`` or ``State``: ``OK``/``Valid``/``Enabled``, ``Missing``,
  ``Disabled``, ``Out of Volume``, ``Partially Out of Volume``) and ``PortStatus`` (hex,
  bits 0x40 and 0x80 as in a BX reply).

As from the ``ndi://`` source: a frame is valid only when its status is OK and neither
port-status bit is set; ``frame_status`` keeps why; ``device_frame`` is the frame number
and ``t_s`` is derived from it at 60 Hz (``(frame − first frame) / 60``). The tool is
chosen with ``transform`` (its port handle) when the file holds several. Every problem is
an :class:`ImportFormatError` naming the file and line.
"""

from __future__ import annotations

import csv
import io
import itertools
import math

import numpy as np

from app.core.data import FrameSet
from app.core.vocab import FRAME_STATUSES, FrameStatus
from app.importers import ImportFormatError, ImportResult, decode_text

FRAME_RATE_HZ = 60.0
REQUIRED = ("frame", "porthandle", "q0", "qx", "qy", "qz", "tx", "ty", "tz")
STATUS_COLUMNS = ("status", "transformstatus", "state")
MAX_ROWS = 5_000_000
MAX_FIELD_CHARS = 200
QUAT_NORM_TOLERANCE = 1e-3
_STATUS_WORDS = {
    "ok": FrameStatus.OK,
    "valid": FrameStatus.OK,
    "enabled": FrameStatus.OK,
    "tracking": FrameStatus.OK,
    "missing": FrameStatus.MISSING,
    "disabled": FrameStatus.DISABLED,
    "outofvolume": FrameStatus.OUT_OF_VOLUME,
    "partiallyoutofvolume": FrameStatus.PARTIALLY_IN_VOLUME,
    "partiallyinvolume": FrameStatus.PARTIALLY_IN_VOLUME,
}
_MISSING_VALUES = ("", "nan", "missing", "disabled", "-")


def _key(name: str) -> str:
    return "".join(c for c in name.strip().lower() if c not in " #_")


def _handle(text: str) -> int | None:
    t = text.strip().lower().removeprefix("0x")
    try:
        value = int(t, 16)
    except ValueError:
        return None
    return value if 0 <= value <= 0xFF else None


def import_ndi_csv(raw: bytes, name: str, *, tool: str | None = None) -> ImportResult:
    text = decode_text(raw, name)
    reader = csv.reader(io.StringIO(text, newline=""))
    header: list[str] | None = None
    line = 0
    for row in reader:
        line = reader.line_num
        if any(cell.strip() for cell in row):
            header = row
            break
    if header is None:
        raise ImportFormatError(name, None, "file is empty")
    cols: dict[str, int] = {}
    for i, cell in enumerate(header):
        cols.setdefault(_key(cell), i)
    missing = [
        c for c in REQUIRED if c not in cols and not (c == "frame" and "framenumber" in cols)
    ]
    if missing:
        raise ImportFormatError(
            name, line,
            "not an NDI CSV export: no column " + ", ".join(missing)
            + " (expected Frame#, PortHandle, Q0, Qx, Qy, Qz, Tx, Ty, Tz)",
        )  # fmt: skip
    frame_col = cols.get("frame", cols.get("framenumber"))
    assert frame_col is not None
    status_col = next((cols[c] for c in STATUS_COLUMNS if c in cols), None)
    port_col = cols.get("portstatus")
    want = None
    if tool is not None:
        want = _handle(tool)
        if want is None:
            raise ImportFormatError(name, None, f"tool {tool[:20]!r} is not a port handle (hex)")
    per_tool: dict[int, list[tuple[int, int, str, list[float]]]] = {}
    width = max(cols.values()) + 1
    for row in reader:
        line = reader.line_num
        if not any(cell.strip() for cell in row):
            continue
        if sum(len(v) for v in per_tool.values()) >= MAX_ROWS:
            raise ImportFormatError(name, line, f"more than {MAX_ROWS} rows")
        if len(row) < width:
            raise ImportFormatError(name, line, f"{len(row)} fields, the header has {len(header)}")
        if any(len(cell) > MAX_FIELD_CHARS for cell in row):
            raise ImportFormatError(name, line, f"a field longer than {MAX_FIELD_CHARS} characters")
        handle = _handle(row[cols["porthandle"]])
        if handle is None:
            raise ImportFormatError(
                name, line, f"PortHandle {row[cols['porthandle']][:20]!r} is not a port handle"
            )
        if want is not None and handle != want:
            continue
        frame_text = row[frame_col].strip()
        if not frame_text.isdigit() or int(frame_text) >= 1 << 32:
            raise ImportFormatError(
                name, line, f"Frame# {frame_text[:20]!r} is not a frame number (0..2^32-1)"
            )
        status = _row_status(row, status_col, port_col, name, line)
        values = _row_pose(row, cols, status, name, line)
        per_tool.setdefault(handle, []).append((line, int(frame_text), status, values))
    if not per_tool:
        raise ImportFormatError(
            name, None,
            f"no row of tool {want:02X}" if want is not None else "no frame rows after the header",
        )  # fmt: skip
    if len(per_tool) > 1:
        listed = ", ".join(f"{h:02X}" for h in sorted(per_tool))
        raise ImportFormatError(
            name, None, f"the file holds tools {listed}: pick one (its port handle, e.g. "
            f"--transform {min(per_tool):02X})",
        )  # fmt: skip
    ((handle, rows),) = per_tool.items()
    return _result(rows, handle, name)


def _row_status(
    row: list[str], status_col: int | None, port_col: int | None, name: str, line: int
) -> str:
    status = FrameStatus.OK
    if status_col is not None:
        word = _key(row[status_col]).replace("-", "")
        if word not in _STATUS_WORDS:
            raise ImportFormatError(
                name, line, f"status {row[status_col][:30]!r} is not one NDI writes "
                "(OK, Missing, Disabled, Out of Volume, Partially Out of Volume)",
            )  # fmt: skip
        status = _STATUS_WORDS[word]
    if port_col is not None and row[port_col].strip():
        text = row[port_col].strip().lower().removeprefix("0x")
        try:
            port = int(text, 16)
        except ValueError:
            raise ImportFormatError(
                name, line, f"PortStatus {row[port_col][:20]!r} is not hexadecimal"
            ) from None
        if status not in (FrameStatus.DISABLED, FrameStatus.MISSING) or port & 0xC0:
            if port & 0x40:
                status = FrameStatus.OUT_OF_VOLUME
            elif port & 0x80:
                status = FrameStatus.PARTIALLY_IN_VOLUME
    return status


def _row_pose(
    row: list[str], cols: dict[str, int], status: str, name: str, line: int
) -> list[float]:
    values: list[float] = []
    for c in ("q0", "qx", "qy", "qz", "tx", "ty", "tz"):
        cell = row[cols[c]].strip()
        if cell.lower() in _MISSING_VALUES:
            values.append(math.nan)
            continue
        try:
            v = float(cell)
        except ValueError:
            raise ImportFormatError(
                name, line, f"{c.upper()} {cell[:20]!r} is not a number"
            ) from None
        if not math.isfinite(v):
            raise ImportFormatError(name, line, f"{c.upper()} is {cell[:20]!r}")
        values.append(v)
    if status == FrameStatus.OK:
        if any(math.isnan(v) for v in values):
            raise ImportFormatError(name, line, "a frame with status OK has no pose")
        norm = math.sqrt(sum(v * v for v in values[:4]))
        if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
            raise ImportFormatError(
                name, line, f"quaternion norm is {norm:.6g}, expected 1 (Q0, Qx, Qy, Qz)"
            )
    if "error" in cols:
        cell = row[cols["error"]].strip()
        if cell.lower() not in _MISSING_VALUES:
            try:
                err = float(cell)
            except ValueError:
                raise ImportFormatError(
                    name, line, f"Error {cell[:20]!r} is not a number"
                ) from None
            if not (math.isfinite(err) and err >= 0):
                raise ImportFormatError(name, line, f"Error {cell[:20]!r} is not an RMS in mm")
    return values


def _result(rows: list[tuple[int, int, str, list[float]]], handle: int, name: str) -> ImportResult:
    for (_, f0, _, _), (line, f1, _, _) in itertools.pairwise(rows):
        if f1 == f0:
            raise ImportFormatError(name, line, f"frame {f1} of tool {handle:02X} again")
        if f1 < f0:
            raise ImportFormatError(name, line, f"frame numbers go backwards: {f1} after {f0}")
    frame = np.array([r[1] for r in rows], dtype=float)
    pose = np.array([r[3] for r in rows], dtype=float).reshape(-1, 7)
    codes = np.array([FRAME_STATUSES.index(FrameStatus(r[2])) for r in rows], dtype=float)
    valid = (codes == 0) & np.isfinite(pose).all(axis=1)
    frames = FrameSet(
        t_s=(frame - frame[0]) / FRAME_RATE_HZ,
        position_mm=np.ascontiguousarray(pose[:, 4:7]),
        quat_wxyz=np.ascontiguousarray(pose[:, :4]),
        valid=valid,
        device_frame=frame,
        frame_status=codes,
    )
    n_invalid = int((~valid).sum())
    counts = {
        s: int((codes == i).sum()) for i, s in enumerate(FRAME_STATUSES) if (codes == i).any()
    }
    warnings: tuple[str, ...] = ()
    gaps = int((np.diff(frame) - 1).sum())
    if gaps:
        warnings = (f"{gaps} camera frame(s) between the first and last are not in the file",)
    return ImportResult(
        frames=frames,
        n_invalid=n_invalid,
        warnings=warnings,
        meta={"tool": f"{handle:02X}", "frame_rate_hz": FRAME_RATE_HZ, "frame_status": counts},
    )
