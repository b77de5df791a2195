"""A recording read in line-aligned pieces, from memory or straight from disk.

The fast importers hand each piece to Arrow's CSV reader on its own, so a file on disk is
never held whole in memory beside the columns parsed from it (a PLUS recording's text is
several times the size of its numbers), and an upload already in memory is sliced
without a copy.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np

#: Bytes read (or sliced) at a time.
PIECE_BYTES = 4 * 1024 * 1024
#: A line longer than this many pieces ends the fast path (the exact reader judges it).
MAX_LINE_PIECES = 4


class LineTooLongError(Exception):
    """A line longer than ``MAX_LINE_PIECES`` pieces: not for the fast path."""


@contextlib.contextmanager
def no_hugepage_advice() -> Iterator[None]:
    """numpy's huge-page advice off while an import fills its arrays, then as it was.

    With the kernel's usual ``transparent_hugepage/defrag = madvise`` a fault in memory
    so advised waits for a synchronous compaction when no huge page is free (numpy issue
    31590): on a busy machine that cost an import of a million frames over a second of
    system time, a third of the whole. The console script switches the advice off for
    good (``app.cli``); this does the same for the importers called as a library. The
    setting is process-wide: a concurrent thread may see it off meanwhile, which only
    changes how its memory is faulted in. ``NUMPY_MADVISE_HUGEPAGE`` set keeps the
    user's choice.
    """
    if "NUMPY_MADVISE_HUGEPAGE" in os.environ:
        yield
        return
    try:
        from numpy._core.multiarray import (  # type: ignore[attr-defined]
            _set_madvise_hugepage,
        )
    except ImportError:  # another numpy: its own default stands
        yield
        return
    previous = _set_madvise_hugepage(False)
    try:
        yield
    finally:
        if previous:
            _set_madvise_hugepage(True)


def is_ascii_text(piece: memoryview) -> bool:
    """No NUL byte and nothing above 127 (two vectorised passes)."""
    if not len(piece):
        return True
    a = np.frombuffer(piece, dtype=np.uint8)
    return bool(a.min() > 0 and a.max() < 128)


#: What the fast importers read: bytes in memory, a file on disk, or an open binary file
#: (an upload's spooled temporary file), read from its start.
Source = bytes | Path | BinaryIO


def is_stream(data: object) -> bool:
    """An open binary file (not bytes, text or a path)."""
    return not isinstance(data, bytes | bytearray | memoryview | str | Path) and callable(
        getattr(data, "read", None)
    )


def size_of(data: Source) -> int:
    """Bytes in ``data`` (a file's size)."""
    if isinstance(data, Path):
        return data.stat().st_size
    if isinstance(data, bytes):
        return len(data)
    pos = data.tell()
    end = data.seek(0, os.SEEK_END)
    data.seek(pos)
    return end


def line_pieces(
    data: Source, piece_bytes: int | None = None, end: int | None = None, reuse: bool = False
) -> Iterator[memoryview]:
    """``data`` in pieces that each end just after a newline (the last one may not).

    ``end`` stops in-memory data there, as if it ended there.
    Bytes in memory are sliced (memoryviews, no copy); a file is read piece by piece,
    with ``reuse`` into one buffer: each piece is then valid only until the next is
    asked for (no new memory to fault in for every piece of a large file).
    Raises :class:`LineTooLongError` for a line longer than ``MAX_LINE_PIECES`` pieces and lets
    ``OSError`` through.
    """
    if piece_bytes is None:
        piece_bytes = PIECE_BYTES
    longest = MAX_LINE_PIECES * piece_bytes
    if isinstance(data, bytes):
        view = memoryview(data)
        n = len(data) if end is None else end
        pos = 0
        while pos < n:
            stop = pos + piece_bytes
            if stop >= n:
                stop = n
            else:
                stop = data.rfind(b"\n", pos, stop) + 1
                if stop <= pos:  # a line longer than a piece
                    stop = data.find(b"\n", pos, pos + longest) + 1
                    if stop <= 0:
                        if n - pos > longest:
                            raise LineTooLongError
                        stop = n
            yield view[pos:stop]
            pos = stop
        return
    read = _reused_pieces if reuse else _file_pieces
    if isinstance(data, Path):
        with data.open("rb") as f:
            yield from read(f, piece_bytes, longest)
    else:
        data.seek(0)
        yield from read(data, piece_bytes, longest)


def _file_pieces(f: BinaryIO, piece_bytes: int, longest: int) -> Iterator[memoryview]:
    carry = b""
    while True:
        block = f.read(piece_bytes)
        if not block:
            if carry:
                yield memoryview(carry)
            return
        buf = carry + block if carry else block
        cut = buf.rfind(b"\n") + 1
        if cut == 0:
            if len(buf) > longest:
                raise LineTooLongError
            carry = buf
            continue
        carry = buf[cut:]
        yield memoryview(buf)[:cut]


class GrowingRows:
    """A growing (n, width) float array filled in place, so no concatenation doubles it.

    Its capacity starts at an estimate of the file's rows (at most ``MAX_FIRST_ROWS``);
    pages never written are never faulted in, so an estimate on the high side costs address
    space, not memory.
    """

    MAX_FIRST_ROWS = 1 << 24

    def __init__(self, capacity: int, width: int) -> None:
        self.data = np.empty((min(max(capacity, 16), self.MAX_FIRST_ROWS), width))
        self.n = 0

    def reserve(self, k: int) -> np.ndarray:
        """The next ``k`` rows, to be filled and then counted with :meth:`commit`."""
        if self.n + k > len(self.data):
            grown = np.empty((max(2 * len(self.data), self.n + k), self.data.shape[1]))
            grown[: self.n] = self.data[: self.n]
            self.data = grown
        return self.data[self.n : self.n + k]

    def commit(self, k: int) -> None:
        self.n += k

    def view(self) -> np.ndarray:
        """The rows filled so far (a view)."""
        return self.data[: self.n]

    def take(self) -> np.ndarray:
        """The rows filled, as the table's own array cut to size (no copy: the unused
        capacity is handed back). The table is not used afterwards."""
        data, self.data = self.data, np.empty((0, self.data.shape[1]))
        # no view of ``data`` is left (``reserve``'s are gone), so it may shrink in place
        data.resize((self.n, data.shape[1]), refcheck=False)
        return data


def _reused_pieces(f: BinaryIO, piece_bytes: int, longest: int) -> Iterator[memoryview]:
    """``_file_pieces`` read into one buffer, the cut line moved to its front."""
    if not callable(getattr(f, "readinto", None)):  # a stream that only reads
        yield from _file_pieces(f, piece_bytes, longest)
        return
    buf = bytearray(2 * piece_bytes)
    have = 0  # bytes at the front carried over from the last read
    while True:
        if len(buf) - have < piece_bytes:  # a line longer than a piece: a larger buffer
            grown = bytearray(2 * (have + piece_bytes))
            grown[:have] = buf[:have]
            buf = grown
        n = f.readinto(memoryview(buf)[have : have + piece_bytes])  # type: ignore[attr-defined]
        if not n:
            if have:
                yield memoryview(buf)[:have]
            return
        total = have + n
        cut = buf.rfind(b"\n", 0, total) + 1
        if cut == 0:
            if total > longest:
                raise LineTooLongError
            have = total
            continue
        yield memoryview(buf)[:cut]
        buf[: total - cut] = buf[cut:total]
        have = total - cut
