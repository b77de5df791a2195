"""The frame blob codec is lossless to the bit, NaN payloads included."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from app.core.data import FrameSet
from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.storage.rawcodec import RawCodecError, decode_frames, encode_frames


def _bits(a: np.ndarray | None) -> bytes | None:
    return None if a is None else np.ascontiguousarray(a, dtype="<f8").tobytes()


def assert_bit_exact(a: FrameSet, b: FrameSet) -> None:
    assert len(a) == len(b)
    for name in ("t_s", "position_mm", "quat_wxyz", "host_time_s", "device_frame", "frame_status"):
        assert _bits(getattr(a, name)) == _bits(getattr(b, name)), name
    assert b.valid.dtype == np.bool_
    np.testing.assert_array_equal(a.valid, b.valid)


def _nasty_frames(n: int, host: bool, device: bool, seed: int = 0) -> FrameSet:
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.1, 0.2, n))
    pos = rng.normal(0, 10, (n, 3))
    quat = rng.normal(0, 1, (n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    valid = rng.random(n) > 0.2
    # Invalid frames carry NaNs with distinct payloads (and a negative-signed one), plus
    # special values elsewhere: all must survive bit for bit.
    payloads = np.array([0x7FF8000000000001, 0x7FF00000DEADBEEF, 0xFFF8000000000123], "<u8")
    bad = np.flatnonzero(~valid)
    pos.view("<u8")[bad, 0] = payloads[bad % 3]
    quat.view("<u8")[bad, 2] = payloads[(bad + 1) % 3]
    if n > 3:
        pos[1, 1] = -0.0
        pos[2, 2] = np.inf
        t[3] = np.nextafter(t[3], np.inf)
    return FrameSet(
        t_s=t,
        position_mm=pos,
        quat_wxyz=quat,
        valid=valid,
        host_time_s=t + 1e6 + rng.normal(0, 1e-3, n) if host else None,
        device_frame=np.arange(n, dtype=float) * 3 if device else None,
    )


@pytest.mark.parametrize("host", [False, True])
@pytest.mark.parametrize("device", [False, True])
@pytest.mark.parametrize("compress", [False, True])
def test_round_trip_is_bit_exact(host: bool, device: bool, compress: bool) -> None:
    frames = _nasty_frames(500, host, device)
    blob = encode_frames(frames, compress=compress)
    back = decode_frames(blob)
    assert_bit_exact(frames, back)
    # the NaN payloads really are there (not canonical NaNs)
    assert set(back.position_mm.view("<u8")[~back.valid, 0]) == {
        0x7FF8000000000001,
        0x7FF00000DEADBEEF,
        0xFFF8000000000123,
    }
    assert np.signbit(back.position_mm[1, 1]) and back.position_mm[1, 1] == 0


@pytest.mark.parametrize("n", [0, 1, 2])
def test_tiny_frame_sets(n: int) -> None:
    frames = _nasty_frames(n, True, False)
    assert_bit_exact(frames, decode_frames(encode_frames(frames)))


def test_simulated_session_compresses() -> None:
    sim = simulate_session(get_protocol("paper-2016"), "polaris-like", seed=3)
    blob = encode_frames(sim.frames)
    raw = len(sim.frames) * (9 * 8 + 1)
    print(
        f"\npaper-2016 polaris-like: {len(sim.frames)} frames, {raw} B raw, {len(blob)} B encoded"
    )
    assert_bit_exact(sim.frames, decode_frames(blob))
    assert len(blob) < 0.6 * raw


def test_corrupt_blobs_are_refused() -> None:
    blob = encode_frames(_nasty_frames(10, False, False))
    with pytest.raises(RawCodecError, match="magic"):
        decode_frames(b"XXXX" + blob[4:])
    with pytest.raises(RawCodecError, match="too short"):
        decode_frames(blob[:5])
    with pytest.raises(RawCodecError, match="corrupt"):
        decode_frames(blob[:20] + b"\x00" * 10)
    # a well-formed zlib stream of the wrong length
    with pytest.raises(RawCodecError, match="expected"):
        decode_frames(blob[:13] + zlib.compress(b"\x00" * 7))


def test_blobs_of_another_zlib_level_hold_the_same_frames(monkeypatch: pytest.MonkeyPatch) -> None:
    """A blob an earlier version wrote at level 6 reads the same and compares equal."""
    from app.storage import rawcodec

    sim = simulate_session(get_protocol("paper-2016"), "polaris-like", seed=5)
    today = encode_frames(sim.frames)
    monkeypatch.setattr(rawcodec, "ZLIB_LEVEL", 6)
    earlier = encode_frames(sim.frames)
    monkeypatch.undo()
    assert earlier != today  # other bytes ...
    assert_bit_exact(decode_frames(earlier), decode_frames(today))  # ... the same frames
    assert rawcodec.same_frames(earlier, today) and rawcodec.same_frames(today, earlier)
    nasty = _nasty_frames(50, True, True)
    assert rawcodec.same_frames(encode_frames(nasty), encode_frames(nasty, compress=False))
    other = _nasty_frames(50, True, True, seed=1)
    assert not rawcodec.same_frames(encode_frames(nasty), encode_frames(other))


def test_a_blob_is_a_standard_zlib_stream() -> None:
    """zlib-ng writes the blobs; the stdlib's zlib (and any other zlib) reads them."""
    frames = _nasty_frames(5000, host=True, device=True, seed=3)
    blob = encode_frames(frames)
    plain = encode_frames(frames, compress=False)
    assert blob[:4] == plain[:4] == b"TQF1" and blob[5:13] == plain[5:13]
    assert zlib.decompress(blob[13:]) == plain[13:]
    assert len(blob) < len(plain)
    assert_bit_exact(frames, decode_frames(blob))


def test_frame_statuses_round_trip_and_unknown_codes_or_flags_are_refused() -> None:
    import dataclasses
    import struct

    from app.storage.rawcodec import HEADER_BYTES, optional_columns

    base = _nasty_frames(50, host=True, device=True, seed=3)
    codes = np.where(base.valid, 0.0, np.arange(50) % 4 + 1.0)
    frames = dataclasses.replace(base, frame_status=codes)
    for compress in (True, False):
        blob = encode_frames(frames, compress=compress)
        back = decode_frames(blob)
        assert_bit_exact(frames, back)
        assert back.frame_status is not None
        np.testing.assert_array_equal(back.frame_status, codes)
        assert optional_columns(blob[:HEADER_BYTES]) == (
            "host_time_s", "device_frame", "frame_status",
        )  # fmt: skip
    # a blob of the previous layout (no frame_status) reads as before
    assert decode_frames(encode_frames(base)).frame_status is None
    bad = encode_frames(dataclasses.replace(frames, frame_status=codes + 10), compress=False)
    with pytest.raises(RawCodecError, match="frame status that is not a known code"):
        decode_frames(bad)
    blob = encode_frames(frames, compress=False)
    magic, flags, n = struct.unpack_from("<4sBQ", blob)
    forged = struct.pack("<4sBQ", magic, flags | 0x40, n) + blob[HEADER_BYTES:]
    with pytest.raises(RawCodecError, match="unknown flags"):
        decode_frames(forged)
