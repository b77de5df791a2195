"""Line-aligned pieces of a recording: from memory, from a file, and into one reused buffer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.importers.pieces import LineTooLongError, line_pieces


def _text(seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    lines = [b"x" * int(n) for n in rng.integers(0, 300, 400)]
    lines[100] = b"y" * 2500  # longer than a piece, shorter than the limit
    return b"\n".join(lines) + b"\nno newline at the end"


@pytest.mark.parametrize("piece_bytes", [1000, 1024, 4096, 1 << 20])
def test_reused_pieces_are_the_fresh_pieces(tmp_path: Path, piece_bytes: int) -> None:
    """Each piece read into the one buffer holds the bytes a fresh read gives, cut at
    the same newlines, and together they are the file."""
    raw = _text(piece_bytes)
    path = tmp_path / "f.txt"
    path.write_bytes(raw)
    fresh = [bytes(p) for p in line_pieces(path, piece_bytes)]
    reused = [bytes(p) for p in line_pieces(path, piece_bytes, reuse=True)]
    assert reused == fresh
    assert b"".join(reused) == raw
    assert all(p.endswith(b"\n") for p in reused[:-1])
    with path.open("rb") as f:  # an open file, from its start wherever it stands
        f.seek(123)
        assert [bytes(p) for p in line_pieces(f, piece_bytes, reuse=True)] == fresh


def test_a_line_past_the_limit_stops_the_reused_reader_too(tmp_path: Path) -> None:
    path = tmp_path / "long.txt"
    path.write_bytes(b"a\n" + b"z" * 5000 + b"\nb\n")
    for reuse in (False, True):
        with pytest.raises(LineTooLongError):
            list(line_pieces(path, 1000, reuse=reuse))


def test_a_stream_without_readinto_is_read_fresh(tmp_path: Path) -> None:
    """A file-like object that only has ``read`` (and ``seek``) still gives its pieces."""
    raw = _text(5)

    class ReadOnly:
        def __init__(self, data: bytes) -> None:
            self.data, self.pos = data, 0

        def seek(self, pos: int, whence: int = 0) -> int:
            self.pos = pos
            return pos

        def read(self, n: int) -> bytes:
            out = self.data[self.pos : self.pos + n]
            self.pos += len(out)
            return out

    got = [bytes(p) for p in line_pieces(ReadOnly(raw), 1000, reuse=True)]  # type: ignore[arg-type]
    assert b"".join(got) == raw and all(p.endswith(b"\n") for p in got[:-1])
