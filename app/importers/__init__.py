"""Importers: tracker recordings in the field's formats, turned into a :class:`FrameSet`.

One entry point, :func:`import_frames`, serves the CLI (``trackqa import-frames``) and the
service's upload endpoint. Every problem with the input raises :class:`ImportFormatError`,
whose message is a single line ``FILE:ROW: problem``; the raw input is never modified.

Formats (docs/importers.md):

* ``plus``: PLUS toolkit sequence metafiles (``.igs.mha``), :mod:`app.importers.plus`;
* ``alignrt``: AlignRT real-time deltas, :mod:`app.importers.alignrt`;
* ``csv``: generic CSV with a column mapping, :mod:`app.importers.generic`;
* ``trackqa``: the project's own ``frames.csv``, :mod:`app.importers.csvfiles`;
* ``ndi``: NDI Track and NDI sample-application CSV exports, :mod:`app.importers.ndi_csv`.

HTTP-push batches are validated by :func:`app.importers.push.parse_push_batch`.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from app.core.data import FrameSet

FORMATS: tuple[str, ...] = ("plus", "alignrt", "csv", "trackqa", "ndi")
#: An error message quotes at most this many characters of the input.
MAX_MESSAGE_CHARS = 240


class ImportFormatError(ValueError):
    """Input that cannot be imported, with where it went wrong.

    ``str(exc)`` is one line: ``FILE:ROW: problem`` (``FILE: problem`` when no row applies).
    ``row`` is a 1-based line number for text files, or a locator such as ``frames[3]``.
    """

    def __init__(self, file: str, row: int | str | None, msg: str) -> None:
        self.file = file
        self.row = row
        # always one line, and short: the input quoted in it may be a megabyte-long line
        text = " ".join(str(msg)[: 4 * MAX_MESSAGE_CHARS].split())
        self.msg = text if len(text) <= MAX_MESSAGE_CHARS else text[: MAX_MESSAGE_CHARS - 1] + "…"
        where = file if row is None else f"{file}:{row}"
        super().__init__(f"{where}: {self.msg}")

    @property
    def message(self) -> str:
        """The problem without its place (``msg``)."""
        return self.msg


@dataclass(frozen=True)
class ImportResult:
    """What an importer produced: the frames, how many are invalid, and non-fatal notes."""

    frames: FrameSet
    n_invalid: int
    warnings: tuple[str, ...] = ()
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.frames)


def read_input(data: bytes | str | Path, name: str | None) -> tuple[bytes, str]:
    """The raw bytes of ``data`` and the name to use in messages.

    A :class:`~pathlib.Path` is read from disk; ``str`` is the file's text itself (as an
    upload delivers it), not a path.
    """
    if isinstance(data, Path):
        label = name or data.name
        try:
            return data.read_bytes(), label
        except OSError as exc:
            raise ImportFormatError(
                label, None, f"cannot read file: {exc.strerror or exc}"
            ) from exc
    if isinstance(data, str):
        label = name or "<text>"
        if "\n" not in data and len(data) < 4096 and Path(data).is_file():
            # a one-line string naming an existing file is surely a path passed by mistake
            raise ImportFormatError(
                label, None, f"{data!r} is a file name; pass pathlib.Path({data!r}) to read it"
            )
        return data.encode("utf-8"), label
    if isinstance(data, bytes | bytearray | memoryview):
        return bytes(data), name or "<upload>"
    raise TypeError(f"data must be bytes, str or Path, not {type(data).__name__}")


def whole_input(data: bytes | Path | BinaryIO, name: str) -> bytes:
    """All of ``data``, for an exact (whole-file) reader after the fast path declined: a
    file through :func:`read_input` (its message when it cannot be read), an open file
    from its start."""
    if isinstance(data, Path):
        return read_input(data, name)[0]
    if isinstance(data, bytes):
        return data
    data.seek(0)
    return data.read()


def decode_text(raw: bytes, name: str) -> str:
    """Decode a text format strictly: binary junk gets a message naming the line."""
    if not raw.strip():
        raise ImportFormatError(name, None, "file is empty")
    if b"\x00" in raw:
        line = raw[: raw.index(b"\x00")].count(b"\n") + 1
        raise ImportFormatError(name, line, "binary data (NUL byte) where text was expected")
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ImportFormatError(
            name, line, f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})"
        ) from exc


def import_frames(
    fmt: str,
    data: bytes | str | Path | BinaryIO,
    *,
    transform: str | None = None,
    mapping: str | dict[str, str] | None = None,
    columns: str | dict[str, str] | None = None,
    name: str | None = None,
) -> ImportResult:
    """Import tracker frames from a recorded file.

    ``fmt`` is one of :data:`FORMATS`. ``transform`` picks the PLUS transform by name,
    without the ``Transform`` suffix (``"ProbeToTracker"``), or an NDI export's tool by its
    port handle (``"0A"``). ``mapping`` is the per-device
    axis and sign mapping (``"x=-LAT,y=LNG,z=VRT"``, :mod:`app.importers.mapping`) for the
    surface-system and generic formats; ``columns`` is the generic CSV column mapping.
    ``name`` labels messages (defaults to the file name). Raises :class:`ImportFormatError`.

    ``data`` may also be an open binary file (an upload's spooled file), read from its
    start: the ``plus`` and ``csv`` formats read it (as a ``Path``) in pieces, the others
    whole.
    """
    from app.importers.pieces import no_hugepage_advice

    with no_hugepage_advice():
        return _import_frames(
            fmt, data, transform=transform, mapping=mapping, columns=columns, name=name
        )


def _import_frames(
    fmt: str,
    data: bytes | str | Path | BinaryIO,
    *,
    transform: str | None,
    mapping: str | dict[str, str] | None,
    columns: str | dict[str, str] | None,
    name: str | None,
) -> ImportResult:
    from app.importers.pieces import is_stream

    fmt = fmt.strip().lower()
    if isinstance(data, Path) and fmt in ("plus", "csv"):
        # these read a file in pieces: the whole text is never held beside its columns
        label = name or data.name
        try:
            data.open("rb").close()
        except OSError as exc:
            raise ImportFormatError(
                label, None, f"cannot read file: {exc.strerror or exc}"
            ) from exc
        raw: bytes | Path | BinaryIO = data
    elif is_stream(data) and fmt in ("plus", "csv"):
        label = name or "<upload>"
        raw = data  # type: ignore[assignment]
    elif is_stream(data):
        data.seek(0)  # type: ignore[union-attr]
        raw, label = read_input(data.read(), name)  # type: ignore[union-attr]
    else:
        raw, label = read_input(data, name)  # type: ignore[arg-type]
    if fmt not in FORMATS:
        raise ImportFormatError(
            label, None, f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}"
        )
    if transform is not None and fmt not in ("plus", "ndi"):
        raise ImportFormatError(
            label, None, "--transform only applies to the plus format (and ndi's tool)"
        )
    if columns is not None and fmt != "csv":
        raise ImportFormatError(label, None, "a column mapping only applies to the csv format")
    if fmt == "plus":
        if mapping is not None:
            raise ImportFormatError(
                label,
                None,
                "an axis mapping does not apply to PLUS files (transforms are used as recorded)",
            )
        from app.importers.plus import import_plus

        return import_plus(raw, label, transform=transform)
    if fmt == "ndi":
        if mapping is not None:
            raise ImportFormatError(label, None, "an axis mapping does not apply to NDI exports")
        from app.importers.ndi_csv import import_ndi_csv

        assert isinstance(raw, bytes)
        try:
            return import_ndi_csv(raw, label, tool=transform)
        except csv.Error as exc:
            raise ImportFormatError(label, None, f"not a readable CSV file ({exc})") from None
    try:
        if fmt == "alignrt":
            from app.importers.alignrt import import_alignrt

            assert isinstance(raw, bytes)
            return import_alignrt(raw, label, mapping=mapping)
        if fmt == "csv":
            from app.importers.generic import import_generic_csv

            return import_generic_csv(raw, label, columns=columns, mapping=mapping)
    except csv.Error as exc:  # e.g. a field over the csv module's limit: one huge line
        raise ImportFormatError(label, None, f"not a readable CSV file ({exc})") from None
    # the project's own format
    assert isinstance(raw, bytes)
    if mapping is not None:
        raise ImportFormatError(label, None, "an axis mapping does not apply to trackqa frames")
    from app.importers.csvfiles import load_frames_csv

    try:
        frames = load_frames_csv(raw, name=label)
    except ImportFormatError:
        decode_text(raw, label)  # empty and binary input get this module's messages
        raise
    return ImportResult(frames=frames, n_invalid=int((~frames.valid).sum()))


__all__ = ["FORMATS", "ImportFormatError", "ImportResult", "import_frames"]
