"""Lossless, compact binary encoding of a :class:`FrameSet` (one blob per pose block).

Layout (little-endian)::

    magic  b"TQF1"
    flags  uint8   bit0 zlib, bit1 host_time_s present, bit2 device_frame present,
                   bit3 frame_status present
    n      uint64  number of frames
    body   (zlib-compressed if bit0) the byte planes of the float64 columns
           t_s, x, y, z, qw, qx, qy, qz, [host_time_s], [device_frame], [frame_status]
           then valid as n uint8

Every float64 column is stored bit for bit (NaN payloads, signed zeros and all). To make
it compress, each column is XOR-ed with its predecessor (slowly varying signals share
their sign, exponent and leading mantissa bits, which cancel to zero) and the eight bytes
of every value are split into eight planes, so those zeros line up into long runs for
zlib. Both steps are exact bit permutations / involutions, vectorised with numpy.
"""

from __future__ import annotations

import struct
import zlib
from typing import Any

import numpy as np
from numpy.typing import NDArray
from zlib_ng import zlib_ng

from app.core.data import FrameSet
from app.core.vocab import FRAME_STATUSES

MAGIC = b"TQF1"
_HEADER = struct.Struct("<4sBQ")
_ZLIB, _HOST, _DEVICE, _STATUS = 1, 2, 4, 8
_OPTIONAL = ((_HOST, "host_time_s"), (_DEVICE, "device_frame"), (_STATUS, "frame_status"))
#: zlib level. The byte planes leave zlib little to find beyond the runs of equal bytes:
#: level 1 writes a blob 1% larger than level 6 in half the time (a third of an import's
#: storage CPU). Decoding does not depend on it, so blobs of either level read alike.
#: zlib-ng writes them: the same format, read by the stdlib's zlib, in 0.35 s of CPU for
#: a million frames where the stdlib took 0.81 s (the blob is 6% larger).
ZLIB_LEVEL = 1


class RawCodecError(ValueError):
    """A blob that is not a valid encoded frame set."""


def _columns(frames: FrameSet) -> list[NDArray[np.float64]]:
    cols = [frames.t_s, *frames.position_mm.T, *frames.quat_wxyz.T]
    cols += [getattr(frames, name) for _, name in _OPTIONAL if getattr(frames, name) is not None]
    return [np.ascontiguousarray(c, dtype="<f8") for c in cols]


def encode_frames(frames: FrameSet, compress: bool = True) -> bytes:
    """Encode ``frames`` losslessly; see the module docstring for the layout."""
    n = len(frames)
    flags = _ZLIB if compress else 0
    for bit, name in _OPTIONAL:
        flags |= bit if getattr(frames, name) is not None else 0
    cols = _columns(frames)
    bits = np.stack([c.view("<u8") for c in cols]) if n else np.zeros((len(cols), 0), "<u8")
    delta = bits.copy()
    delta[:, 1:] ^= bits[:, :-1]
    # (k, n) uint64 -> (k, n, 8) bytes -> planes (k, 8, n)
    planes = delta.view(np.uint8).reshape(len(cols), n, 8).transpose(0, 2, 1)
    valid = np.ascontiguousarray(frames.valid, dtype=bool).view(np.uint8)
    body = np.ascontiguousarray(planes).tobytes() + valid.tobytes()
    if compress:
        body = zlib_ng.compress(body, ZLIB_LEVEL)
    return _HEADER.pack(MAGIC, flags, n) + body


def decode_frames(blob: bytes) -> FrameSet:
    """The exact inverse of :func:`encode_frames`."""
    if len(blob) < _HEADER.size:
        raise RawCodecError(f"frame blob too short ({len(blob)} bytes)")
    magic, flags, n = _HEADER.unpack_from(blob)
    if magic != MAGIC:
        raise RawCodecError(f"not a trackqa frame blob (magic {magic!r})")
    body = blob[_HEADER.size :]
    if flags & _ZLIB:
        try:
            body = zlib.decompress(body)
        except zlib.error as exc:
            raise RawCodecError(f"corrupt frame blob: {exc}") from None
    if flags & ~KNOWN_FLAGS:
        raise RawCodecError(f"frame blob has unknown flags {flags:#04x}")
    k = 8 + sum(bool(flags & bit) for bit, _ in _OPTIONAL)
    expected = k * n * 8 + n
    if len(body) != expected:
        raise RawCodecError(f"frame blob holds {len(body)} bytes, expected {expected}")
    planes = np.frombuffer(body, dtype=np.uint8, count=k * n * 8).reshape(k, 8, n)
    delta = np.ascontiguousarray(planes.transpose(0, 2, 1)).view("<u8").reshape(k, n)
    bits = np.bitwise_xor.accumulate(delta, axis=1) if n else delta
    cols = bits.view("<f8").astype(np.float64)
    valid_raw = np.frombuffer(body, dtype=np.uint8, offset=k * n * 8, count=n)
    if np.any(valid_raw > 1):
        raise RawCodecError("frame blob has a valid flag other than 0 or 1")
    extra = iter(cols[8:])
    host = next(extra).copy() if flags & _HOST else None
    device = next(extra).copy() if flags & _DEVICE else None
    status = next(extra).copy() if flags & _STATUS else None
    if status is not None and not np.isin(status, np.arange(len(FRAME_STATUSES))).all():
        raise RawCodecError("frame blob has a frame status that is not a known code")
    return FrameSet(
        t_s=cols[0].copy(),
        position_mm=np.ascontiguousarray(cols[1:4].T),
        quat_wxyz=np.ascontiguousarray(cols[4:8].T),
        valid=valid_raw.astype(bool),
        host_time_s=host,
        device_frame=device,
        frame_status=status,
    )


#: Every flag a blob may carry.
KNOWN_FLAGS = _ZLIB | _HOST | _DEVICE | _STATUS


def body_bytes(flags: int, n: int) -> int:
    """The size of an uncompressed body of ``n`` frames with these ``flags``."""
    return (8 + sum(bool(flags & bit) for bit, _ in _OPTIONAL)) * n * 8 + n


#: Bytes of a blob's header: enough for :func:`optional_columns`.
HEADER_BYTES = _HEADER.size


def optional_columns(header: bytes) -> tuple[str, ...]:
    """The optional FrameSet columns a blob holds, read from its first HEADER_BYTES only."""
    if len(header) < _HEADER.size:
        raise RawCodecError(f"frame blob too short ({len(header)} bytes)")
    magic, flags, _ = _HEADER.unpack_from(header)
    if magic != MAGIC:
        raise RawCodecError(f"not a trackqa frame blob (magic {magic!r})")
    return tuple(name for bit, name in _OPTIONAL if flags & bit)


def same_frames(blob: bytes, other: bytes) -> bool:
    """Whether two blobs hold the same frames, bit for bit, whatever zlib level wrote them.

    A blob stored by an earlier version (another level) is re-encoded at today's level,
    which is exact, so equal frames give equal bytes.
    """
    return blob == other or encode_frames(decode_frames(blob)) == encode_frames(
        decode_frames(other)
    )


#: What a pose block records beside its frames. A runner's ``PoseRecord``, the room
#: agent's upload and its checked ``Block`` all carry these attributes, and
#: ``repository.save_pose_block`` and the agent's ``block_body`` take them as keywords.
POSE_BLOCK_FIELDS = (
    "pose_id",
    "phase",
    "intended",
    "achieved",
    "t_start_s",
    "t_end_s",
    "dwell_end",
    "t_move_s",
    "t_settled_s",
)


def pose_block_fields(record: object) -> dict[str, Any]:
    """``record``'s :data:`POSE_BLOCK_FIELDS` as keyword arguments, passed on as they are."""
    return {name: getattr(record, name) for name in POSE_BLOCK_FIELDS}
