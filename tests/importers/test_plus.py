"""PLUS sequence metafiles: the real files from the PLUS toolkit, and broken copies of them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.importers import ImportFormatError, import_frames

PLUS_DIR = Path(__file__).resolve().parents[1] / "data" / "plus"
PROSTATE = PLUS_DIR / "Prostate10_tracker.igs.mha"
SLIDING = PLUS_DIR / "SlidingProbeTrackingData.igs.mha"
SYNTHETIC = PLUS_DIR / "SyntheticTrackerBuffer20.igs.mha"


def _matrix(values: str) -> np.ndarray:
    return np.array(values.split(), dtype=float).reshape(4, 4)


def test_the_real_files_are_there() -> None:
    # a missing data directory must fail loudly, never skip
    for f in (PROSTATE, SLIDING, SYNTHETIC, PLUS_DIR / "LICENSE"):
        assert f.is_file(), f"missing test data {f}"


def test_prostate_frames_first_style() -> None:
    res = import_frames("plus", PROSTATE)
    f = res.frames
    assert res.meta["header_style"] == "frames-first"
    assert res.meta["transform"] == "ToolToTracker"  # from DefaultFrameTransformName
    assert len(f) == 10 and res.n_invalid == 0 and f.valid.all()
    np.testing.assert_array_equal(f.t_s, 1.0 + 0.5 * np.arange(10))
    np.testing.assert_array_equal(f.device_frame, np.arange(1, 11))  # FrameNumber
    # frame 0, read by hand from line 17 of the file
    m0 = _matrix(
        "-0.208747 -0.972904 0.0993168 229.828 0.481211 -0.190655 -0.855521 -44.6484 "
        "0.851242 -0.130739 0.50794 -25.0031 0 0 0 1"
    )
    np.testing.assert_array_equal(f.position_mm[0], [229.828, -44.6484, -25.0031])
    r0 = Rotation.from_quat(f.quat_wxyz[0, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(r0, m0[:3, :3], atol=5e-4)  # 6 printed digits
    np.testing.assert_array_equal(f.position_mm[9], [231.725, -45.0949, -23.7923])


def test_synthetic_buffer_exact_rotation() -> None:
    f = import_frames("plus", SYNTHETIC).frames
    assert len(f) == 20
    np.testing.assert_array_equal(f.position_mm[0], [10, 20, 30])
    np.testing.assert_array_equal(f.position_mm[19], [10, 20, 31])
    np.testing.assert_array_equal(f.t_s[[0, 19]], [1.0, 10.5])
    # frame 3: [[.36 .48 -.8] [-.8 .6 0] [.48 .64 .6]] is exactly q = (0.8, 0.2, -0.4, -0.4)
    np.testing.assert_allclose(f.quat_wxyz[3], [0.8, 0.2, -0.4, -0.4], atol=1e-12)
    np.testing.assert_allclose(f.quat_wxyz[0], [1, 0, 0, 0], atol=1e-12)


def test_sliding_probe_dimsize_first_style_with_several_transforms() -> None:
    res = import_frames("plus", SLIDING, transform="ProbeToTracker")
    f = res.frames
    assert res.meta["header_style"] == "dimsize-first"
    assert res.meta["available_transforms"] == [
        "NeedleToTracker",
        "ProbeToTracker",
        "ReferenceToTracker",
    ]
    assert len(f) == 85 and f.valid.all()
    np.testing.assert_array_equal(
        f.position_mm[0], [91.98129272460938, -50.49953842163086, -10.98241710662842]
    )
    assert f.position_mm[84, 0] == 96.98129272460938
    assert f.t_s[0] == 167.1779999999853 and f.t_s[84] == 184.2749999999942
    np.testing.assert_array_equal(f.device_frame, np.arange(85))  # no FrameNumber: index
    needle = import_frames("plus", SLIDING, transform="NeedleToTrackerTransform").frames
    np.testing.assert_array_equal(
        needle.position_mm[0], [84, -7.193397998809815, -6.94658374786377]
    )
    ref = import_frames("plus", SLIDING, transform="ReferenceToTracker").frames
    np.testing.assert_allclose(ref.quat_wxyz, np.tile([1.0, 0, 0, 0], (85, 1)))


def test_transform_choice_errors_list_the_names() -> None:
    with pytest.raises(ImportFormatError) as exc:
        import_frames("plus", SLIDING)
    assert "NeedleToTracker, ProbeToTracker, ReferenceToTracker" in str(exc.value)
    with pytest.raises(ImportFormatError) as exc:
        import_frames("plus", SLIDING, transform="StylusToTracker")
    msg = str(exc.value)
    assert msg.startswith("SlidingProbeTrackingData.igs.mha: no transform named 'StylusToTracker'")
    assert "ProbeToTracker" in msg and "\n" not in msg


def _edit(path: Path, old: str, new: str) -> bytes:
    text = path.read_text()
    assert old in text
    return text.replace(old, new, 1).encode()


def test_invalid_status_maps_to_valid_0() -> None:
    raw = _edit(
        PROSTATE,
        "Seq_Frame0002_ToolToTrackerTransformStatus = OK",
        "Seq_Frame0002_ToolToTrackerTransformStatus = INVALID",
    )
    res = import_frames("plus", raw, name="p.mha")
    assert res.n_invalid == 1
    assert res.frames.valid.tolist() == [i != 2 for i in range(10)]


def test_invalid_frame_may_hold_a_non_rotation() -> None:
    raw = _edit(
        SYNTHETIC,
        "Seq_Frame0004_ToolToTrackerTransformStatus = OK",
        "Seq_Frame0004_ToolToTrackerTransformStatus = INVALID",
    )
    key = b"Seq_Frame0004_ToolToTrackerTransform = "
    old = key + b"0.36 0.48 -0.8 10  -0.8 0.6 0 20  0.48 0.64 0.6 34"
    assert old in raw
    raw = raw.replace(old, key + b"0 0 0 10  0 0 0 20  0 0 0 34")  # all-zero rotation part
    f = import_frames("plus", raw, name="s.mha").frames
    assert not f.valid[4] and np.isnan(f.quat_wxyz[4]).all()
    np.testing.assert_array_equal(f.position_mm[4], [10, 20, 34])


def test_binary_data_after_the_header_is_not_read() -> None:
    raw = PROSTATE.read_bytes() + bytes(range(256)) * 4
    assert len(import_frames("plus", raw, name="b.mha").frames) == 10


def _line_of(raw: bytes, needle: bytes) -> int:
    return raw[: raw.index(needle)].count(b"\n") + 1


@pytest.mark.parametrize(
    ("make", "expected"),
    [
        (lambda t: t[: len(t) // 2], "truncated"),
        (lambda t: b"", "file is empty"),
        (lambda t: b"   \n\n", "file is empty"),
        (
            lambda t: bytes(np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8)),
            "not a PLUS sequence metafile",
        ),
        (lambda t: b"hello world\n", "not a PLUS sequence metafile"),
    ],
    ids=["truncated", "empty", "blank", "binary-junk", "text-junk"],
)
def test_malformed_files(make, expected: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ImportFormatError) as exc:
        import_frames("plus", make(PROSTATE.read_bytes()), name="x.mha")
    assert expected in str(exc.value)
    assert str(exc.value).startswith("x.mha") and "\n" not in str(exc.value)


def test_bad_number_names_the_line() -> None:
    raw = _edit(PROSTATE, "229.828", "229.8x8")
    with pytest.raises(ImportFormatError) as exc:
        import_frames("plus", raw, name="p.mha")
    assert exc.value.row == _line_of(raw, b"229.8x8") == 17
    assert str(exc.value) == (
        "p.mha:17: frame 0000 ToolToTrackerTransform: '229.8x8' is not a number"
    )


def test_short_matrix_and_missing_frame() -> None:
    raw = _edit(
        PROSTATE, " 0 0 0 1 \nSeq_Frame0000_Unfiltered", " 0 0 1 \nSeq_Frame0000_Unfiltered"
    )
    with pytest.raises(ImportFormatError, match="has 15 numbers, expected 16"):
        import_frames("plus", raw, name="p.mha")
    text = PROSTATE.read_text()
    dropped = "\n".join(ln for ln in text.split("\n") if not ln.startswith("Seq_Frame0004_"))
    with pytest.raises(ImportFormatError, match="frame 0004 is missing"):
        import_frames("plus", dropped, name="p.mha")
    last_dropped = "\n".join(ln for ln in text.split("\n") if not ln.startswith("Seq_Frame0009_"))
    with pytest.raises(
        ImportFormatError, match="DimSize declares 10 frames but the header holds 9"
    ):
        import_frames("plus", last_dropped, name="p.mha")


def test_reflection_and_shear_are_errors_naming_the_frame() -> None:
    row = "Seq_Frame0001_ToolToTrackerTransform = 1 0 0 10  0 1 0 20  0 0 1 31"
    raw = _edit(SYNTHETIC, row, row.replace("0 0 1 31", "0 0 -1 31"))
    with pytest.raises(ImportFormatError) as exc:
        import_frames("plus", raw, name="s.mha")
    assert "frame 0001" in str(exc.value) and "reflection" in str(exc.value)
    assert exc.value.row == _line_of(raw, b"Seq_Frame0001_ToolToTrackerTransform =")
    raw = _edit(SYNTHETIC, row, row.replace("1 0 0 10", "1 0.3 0 10"))
    with pytest.raises(ImportFormatError, match="frame 0001 ToolToTrackerTransform is not a rot"):
        import_frames("plus", raw, name="s.mha")


def test_unknown_status_and_backwards_time() -> None:
    raw = _edit(
        PROSTATE,
        "Seq_Frame0003_ToolToTrackerTransformStatus = OK",
        "Seq_Frame0003_ToolToTrackerTransformStatus = MAYBE",
    )
    with pytest.raises(ImportFormatError, match="status 'MAYBE': expected OK or INVALID"):
        import_frames("plus", raw, name="p.mha")
    raw = _edit(PROSTATE, "Seq_Frame0005_Timestamp = 3.5", "Seq_Frame0005_Timestamp = 0.5")
    with pytest.raises(ImportFormatError, match=r"frame 0005 Timestamp 0\.5 s is earlier"):
        import_frames("plus", raw, name="p.mha")


def test_non_ascii_header_is_refused_precisely() -> None:
    raw = PROSTATE.read_bytes().replace(b"AnatomicalOrientation = RAI", b"Anatomical\xe9 = RAI")
    with pytest.raises(ImportFormatError) as exc:
        import_frames("plus", raw, name="p.mha")
    assert exc.value.row == 9 and "0xe9" in str(exc.value)


# --------------------------------------------------------------------------- fast path

FAST_CASES = [
    ("SyntheticTrackerBuffer20.igs.mha", None),
    ("Prostate10_tracker.igs.mha", None),
    ("SlidingProbeTrackingData.igs.mha", "ProbeToTracker"),
    ("SlidingProbeTrackingData.igs.mha", "NeedleToTracker"),
    ("SlidingProbeTrackingData.igs.mha", "ReferenceToTracker"),
]


@pytest.mark.parametrize(("name", "transform"), FAST_CASES)
def test_the_arrow_parse_equals_the_exact_reader(name: str, transform: str | None) -> None:
    from app.importers import plus

    raw = (PLUS_DIR / name).read_bytes()
    fast = plus._import_plus_fast(raw, name, transform)
    assert fast is not None, "the shipped recordings are clean: the fast path must take them"
    exact = plus._import_plus_exact(raw, name, transform=transform)
    for col in ("t_s", "position_mm", "quat_wxyz", "valid", "device_frame"):
        np.testing.assert_array_equal(getattr(fast.frames, col), getattr(exact.frames, col))
    assert fast.meta == exact.meta and fast.n_invalid == exact.n_invalid


def test_a_broken_file_gets_the_exact_readers_message() -> None:
    """Each flaw makes the fast path step aside; the message names the line as before."""
    from app.importers import plus

    text = (PLUS_DIR / "SyntheticTrackerBuffer20.igs.mha").read_text()
    lines = text.split("\n")
    at = next(i for i, ln in enumerate(lines) if "Frame0003_ToolToTrackerTransform =" in ln)
    variants = {
        "bad number": [*lines[:at], lines[at].replace("33", "3x3"), *lines[at + 1 :]],
        "duplicated": [*lines[: at + 1], lines[at], *lines[at + 1 :]],
        "backwards": [
            ln.replace("Timestamp = 2.5", "Timestamp = 0.5") if "Frame0003_Timestamp" in ln else ln
            for ln in lines
        ],
        "bad status": [
            ln.replace("Status = OK", "Status = MAYBE") if "Frame0004_" in ln else ln
            for ln in lines
        ],
    }
    for what, ls in variants.items():
        raw = "\n".join(ls).encode()
        assert plus._import_plus_fast(raw, "f.mha", None) is None, what
        with pytest.raises(ImportFormatError) as fast_err:
            import_frames("plus", raw, name="f.mha")
        with pytest.raises(ImportFormatError) as exact_err:
            plus._import_plus_exact(raw, "f.mha")
        assert str(fast_err.value) == str(exact_err.value), what
        assert isinstance(fast_err.value.row, int), (what, str(fast_err.value))


def test_end_of_header_found_as_the_regular_expression_finds_it() -> None:
    """``_end_line`` jumps with ``bytes.find``; it must pick the line the regex picks."""
    import re

    from app.importers import plus

    regex = re.compile(rb"(?m)^[ \t]*ElementDataFile[ \t]*=[^\n]*")
    decoy = b"Comment = see ElementDataFile = LOCAL below\n"
    cases = [
        b"ObjectType = Image\nElementDataFile = LOCAL\n\x00\x01",
        b"ObjectType = Image\n  \tElementDataFile\t= LOCAL\r\nrest",
        b"A = 1\n" + decoy + b"ElementDataFileX = 1\nElementDataFile = LOCAL",
        b"ElementDataFile = LOCAL",
        b"A = ElementDataFile\nB = 2\n",  # never at a line start
        b"ElementDataFile LOCAL\nElementDataFile = LOCAL\n",  # the first has no '='
        decoy * (plus._END_TRIES + 5) + b" ElementDataFile = LOCAL\nmore",  # the fallback
        decoy * (plus._END_TRIES + 5),
        b"A = 1\nElementDataF",  # cut short
        b" x\n" * (plus._END_TRIES + 5) + b"ElementDataF",  # cut short, past the tries
        b"",
    ]
    for raw in cases:
        m = regex.search(raw)
        want = None if m is None else (m.start(), m.end())
        assert plus._end_line(raw) == want, raw[:80]
        # the pieces' search tries only the lines that can start with the key
        piece = memoryview(raw)
        assert plus._end_in_piece(raw, len(raw), plus._newlines(piece)) == want, raw[:80]
        # bytes past the piece's end (left in a reused buffer) are not looked at, even
        # where they would finish a cut line
        for more in (b"\nElementDataFile = LOCAL\n", b"ile = LOCAL\n"):
            stale = bytearray(raw + more)
            got = plus._end_in_piece(stale, len(raw), plus._newlines(piece))
            assert got == want, raw[:80]
        if want is not None and want[0] > 0:  # a piece ending before it does not see it
            cut = raw.rfind(b"\n", 0, want[0]) + 1
            nl = plus._newlines(piece[:cut])
            assert plus._end_in_piece(raw, cut, nl) is None, raw[:80]


def _one_space_recording(n: int, seed: int = 3) -> str:
    """A recording in the layout PLUS writes (one space apart), with an INVALID frame
    holding zeros, a field met only halfway (its keys go to the regular expression), a
    spacing the suffix match does not expect, and frame indices of four and five digits."""
    rng = np.random.default_rng(seed)
    mats = np.tile(np.eye(4), (n, 1, 1))
    mats[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    mats[:, :3, 3] = rng.uniform(-300, 300, (n, 3))
    mats[7] = 0.0
    lines = [
        "ObjectType = Image",
        "NDims = 3",
        f"DimSize = 1 1 {n}",
        "DefaultFrameTransformName = ToolToTrackerTransform",
    ]
    for i in range(n):
        f = f"Seq_Frame{i:04d}"  # five digits from frame 10000 on
        mat = " ".join(f"{v:.9g}" for v in mats[i].ravel())
        lines.append(f"{f}_FrameNumber = {i + 9990}")
        lines.append(f"{f}_ToolToTrackerTransform = {mat}")
        lines.append(f"{f}_ToolToTrackerTransformStatus = {'INVALID' if i == 7 else 'OK'}")
        if i == 11:
            lines.append(f"{f}_Timestamp= {i / 60:.6f}")  # no space before '='
        else:
            lines.append(f"{f}_Timestamp = {i / 60:.6f}")
        if i >= n // 2:
            lines.append(f"{f}_UnfilteredTimestamp = {i / 60:.6f}")
    lines.append("ElementDataFile = LOCAL")
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("piece_bytes", [97, 1000, 1 << 24])
def test_the_fast_path_from_disk_in_pieces_equals_the_exact_reader(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, piece_bytes: int
) -> None:
    """A file is read in pieces (lines cut nowhere): the frames are the exact reader's,
    from the real recordings and from one in PLUS's one-space layout."""
    from app.importers import plus

    monkeypatch.setattr(plus, "FAST_BLOCK_BYTES", piece_bytes)
    generated = tmp_path / "generated.igs.mha"
    generated.write_text(_one_space_recording(10_050 if piece_bytes > 1000 else 300))
    cases = [*((PLUS_DIR / name, t) for name, t in FAST_CASES), (generated, None)]
    for path, transform in cases:
        raw = path.read_bytes()
        exact = plus._import_plus_exact(raw, path.name, transform=transform)
        for source in (path, raw):
            fast = plus._import_plus_fast(source, path.name, transform)
            assert fast is not None, (path.name, type(source))
            for col in ("t_s", "position_mm", "quat_wxyz", "valid", "device_frame"):
                np.testing.assert_array_equal(
                    getattr(fast.frames, col), getattr(exact.frames, col), err_msg=col
                )
            assert fast.meta == exact.meta and fast.n_invalid == exact.n_invalid
    # the generated file's INVALID frame of zeros: kept, with a NaN orientation
    got = import_frames("plus", generated)
    assert not got.frames.valid[7] and np.isnan(got.frames.quat_wxyz[7]).all()


def test_keys_that_only_look_like_frame_keys_stay_header_keys(tmp_path: Path) -> None:
    """``Seq_Frame+1_...`` or ``Seq_FrameX_...`` are not frame keys for the exact reader;
    the vectorised key check must not read them as frames either."""
    from app.importers import plus

    text = _one_space_recording(40)
    odd = "Seq_Frame+1_Timestamp = 5\nSeq_Frame1a_Timestamp = 5\nSeq_Frame_Timestamp = 5\n"
    text = text.replace("ElementDataFile", odd + "ElementDataFile")
    raw = text.encode()
    fast = plus._import_plus_fast(raw, "odd.mha", None)
    exact = plus._import_plus_exact(raw, "odd.mha")
    assert fast is not None
    np.testing.assert_array_equal(fast.frames.t_s, exact.frames.t_s)
    np.testing.assert_array_equal(fast.frames.quat_wxyz, exact.frames.quat_wxyz)


def test_a_flaw_in_a_later_piece_gets_the_exact_readers_message(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from app.importers import plus

    monkeypatch.setattr(plus, "FAST_BLOCK_BYTES", 512)
    lines = _one_space_recording(60).split("\n")
    at = next(i for i, ln in enumerate(lines) if ln.startswith("Seq_Frame0050_ToolToTracker"))
    variants = {
        "bad number": lines[at].replace(" 0 0 0 1", " 0 0 0 x1"),
        "short matrix": lines[at].replace(" 0 0 0 1", " 0 0 1"),
        "two spaces": lines[at].replace(" 0 0 0 1", "  0 0 0 1.5"),
        "non-ascii": lines[at].replace(" 0 0 0 1", " 0 0 0 1\u00e9"),
    }
    for what, line in variants.items():
        path = tmp_path / "f.mha"
        path.write_bytes("\n".join([*lines[:at], line, *lines[at + 1 :]]).encode())
        with pytest.raises(ImportFormatError) as got:
            import_frames("plus", path, name="f.mha")
        with pytest.raises(ImportFormatError) as want:
            plus._import_plus_exact(path.read_bytes(), "f.mha")
        assert str(got.value) == str(want.value), what
        assert got.value.row == at + 1, (what, str(got.value))


def test_an_open_file_is_read_in_pieces_from_its_start(tmp_path: Path) -> None:
    """An upload's spooled file, wherever its position: the same frames as from bytes."""
    import tempfile

    from app.importers import plus

    raw = SLIDING.read_bytes()
    want = import_frames("plus", raw, transform="ProbeToTracker", name="s.mha")
    with tempfile.SpooledTemporaryFile(max_size=1024) as f:
        f.write(raw)  # past max_size: on disk, like a large upload
        got = import_frames("plus", f, transform="ProbeToTracker", name="s.mha")
        np.testing.assert_array_equal(got.frames.quat_wxyz, want.frames.quat_wxyz)
        f.seek(0)
        f.write(
            raw.replace(
                b"ProbeToTrackerTransformStatus = OK", b"ProbeToTrackerTransformStatus = NO", 1
            )
        )
        with pytest.raises(ImportFormatError) as err:
            import_frames("plus", f, transform="ProbeToTracker", name="s.mha")
        with pytest.raises(ImportFormatError) as exact:
            plus._import_plus_exact(
                raw.replace(
                    b"ProbeToTrackerTransformStatus = OK", b"ProbeToTrackerTransformStatus = NO", 1
                ),
                "s.mha",
                transform="ProbeToTracker",
            )
        assert str(err.value) == str(exact.value)


def _frames_read_regularly(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Frames each call of the regular-layout reader took (a spy on the real method)."""
    from app.importers import plus

    taken: list[int] = []
    real = plus._FastState._read_frames

    def spy(self: plus._FastState, *args: object) -> int:
        n = real(self, *args)  # type: ignore[arg-type]
        taken.append(n)
        return n

    monkeypatch.setattr(plus._FastState, "_read_frames", spy)
    return taken


def _assert_same_as_exact(source: object, raw: bytes, name: str) -> None:
    from app.importers import plus

    fast = plus._import_plus_fast(source, name, None)  # type: ignore[arg-type]
    exact = plus._import_plus_exact(raw, name)
    assert fast is not None, name
    for col in ("t_s", "position_mm", "quat_wxyz", "valid", "device_frame"):
        np.testing.assert_array_equal(
            getattr(fast.frames, col), getattr(exact.frames, col), err_msg=col
        )
    assert fast.meta == exact.meta and fast.n_invalid == exact.n_invalid


def test_frames_in_plus_layout_are_read_as_rows_and_equal_the_exact_reader(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A recording as PLUS writes it goes to the one-row-per-frame reader, across piece
    ends and the step from four to five digits, and gives the exact reader's frames."""
    from app.importers import plus

    monkeypatch.setattr(plus, "FAST_BLOCK_BYTES", 64 * 1024)
    taken = _frames_read_regularly(monkeypatch)
    text = _one_space_recording(12_000).replace(
        "Seq_Frame0011_Timestamp=", "Seq_Frame0011_Timestamp ="
    )
    text = text.replace("_UnfilteredTimestamp", "_Unfiltered")  # still in every later frame
    path = tmp_path / "regular.igs.mha"
    path.write_text(text)
    _assert_same_as_exact(path, text.encode(), "regular.igs.mha")
    # the first half as rows; the second half (one more field) line by line
    assert sum(taken) >= 6_000 - 1, sum(taken)


IRREGULAR = {
    # still in the layout, but the last row is not the "0 0 0 1" the reader joins unread
    "a last row written 0 0 0 1.0": (
        " 0 0 0 1\nSeq_Frame0039_ToolToTrackerTransformStatus",
        " 0 0 0 1.0\nSeq_Frame0039_ToolToTrackerTransformStatus",
    ),
    "no space before '='": ("Seq_Frame0040_Timestamp =", "Seq_Frame0040_Timestamp="),
    "two spaces after '='": ("Seq_Frame0041_Timestamp = ", "Seq_Frame0041_Timestamp =  "),
    "a trailing space": (
        "Seq_Frame0042_ToolToTrackerTransformStatus = OK",
        "Seq_Frame0042_ToolToTrackerTransformStatus = OK ",
    ),
    "a lower-case status": (
        "Seq_Frame0043_ToolToTrackerTransformStatus = OK",
        "Seq_Frame0043_ToolToTrackerTransformStatus = ok",
    ),
    "a tab between numbers": (
        "Seq_Frame0044_ToolToTrackerTransform = ",
        "Seq_Frame0044_ToolToTrackerTransform =\t",
    ),
    "fields swapped": (
        "Seq_Frame0045_ToolToTrackerTransformStatus = OK\nSeq_Frame0045_Timestamp = 0.750000\n",
        "Seq_Frame0045_Timestamp = 0.750000\nSeq_Frame0045_ToolToTrackerTransformStatus = OK\n",
    ),
    "a header key between frames": (
        "Seq_Frame0046_FrameNumber",
        "Comment = between frames\nSeq_Frame0046_FrameNumber",
    ),
    "an empty line": ("Seq_Frame0047_Timestamp", "\nSeq_Frame0047_Timestamp"),
    "a key with a sign": (
        "Seq_Frame0048_FrameNumber",
        "Seq_Frame+0048_FrameNumber = 1\nSeq_Frame0048_FrameNumber",
    ),
    "CR LF": ("Seq_Frame0049_Timestamp = 0.816667\n", "Seq_Frame0049_Timestamp = 0.816667\r\n"),
}


@pytest.mark.parametrize("what", sorted(IRREGULAR))
def test_frames_out_of_the_layout_import_as_the_exact_reader_reads_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, what: str
) -> None:
    """A frame that is not in the layout the first frame showed is read line by line
    (the rows before and after it still as rows): the frames are the exact reader's."""
    from app.importers import plus

    monkeypatch.setattr(plus, "FAST_BLOCK_BYTES", 4096)
    taken = _frames_read_regularly(monkeypatch)
    text = _one_space_recording(200).replace(
        "Seq_Frame0011_Timestamp=", "Seq_Frame0011_Timestamp ="
    )
    old, new = IRREGULAR[what]
    assert text.count(old) == 1, what
    raw = text.replace(old, new).encode()
    path = tmp_path / "odd.igs.mha"
    path.write_bytes(raw)
    _assert_same_as_exact(path, raw, "odd.igs.mha")
    assert sum(taken) >= 50, (what, sum(taken))


def test_tokens_that_look_like_keys_or_equals_signs_are_not_read_as_rows(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A field no one reads whose value is a key, or '=', could shift a frame's tokens
    into the wrong columns: such frames go line by line (a second '=' on a line, to the
    exact reader), and the frames are the exact reader's."""
    from app.importers import plus

    text = _one_space_recording(100).replace(
        "Seq_Frame0011_Timestamp=", "Seq_Frame0011_Timestamp ="
    )
    monkeypatch.setattr(plus, "FAST_BLOCK_BYTES", 1 << 20)
    # without such a token frames 0-50 are read as rows (then each has a field more)
    for value, rows in (("x", 51), ("Seq_Frame0030_Timestamp", 0), ("=", None)):
        out = []
        for ln in text.split("\n"):
            out.append(ln)
            if "_ToolToTrackerTransformStatus = " in ln:
                i = ln[len("Seq_Frame") : ln.index("_", len("Seq_Frame"))]
                out.append(f"Seq_Frame{i}_Note = {value if i == '0030' else 'x'}")
        raw = "\n".join(out).encode()
        path = tmp_path / "tokens.igs.mha"
        path.write_bytes(raw)
        taken = _frames_read_regularly(monkeypatch)
        if rows is None:
            got = import_frames("plus", path, name="tokens.igs.mha")
            want = plus._import_plus_exact(raw, "tokens.igs.mha")
            np.testing.assert_array_equal(got.frames.quat_wxyz, want.frames.quat_wxyz)
            np.testing.assert_array_equal(got.frames.t_s, want.frames.t_s)
        else:
            _assert_same_as_exact(path, raw, "tokens.igs.mha")
            assert taken[0] == rows, (value, taken)


def test_frames_whose_digit_count_changes_every_frame_do_not_cost_a_read_each(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each change of digit count starts a new run of rows; a file that changes it at
    every frame must not make one CSV call per frame: past a few runs a piece goes line
    by line. The frames are still the exact reader's."""
    import re

    from app.importers import plus

    monkeypatch.setattr(plus, "FAST_BLOCK_BYTES", 64 * 1024)
    text = _one_space_recording(3000).replace(
        "Seq_Frame0011_Timestamp=", "Seq_Frame0011_Timestamp ="
    )
    text = re.sub(
        r"Seq_Frame(\d+)_",
        lambda m: f"Seq_Frame{int(m.group(1)):0{1 + int(m.group(1)) % 7}d}_",
        text,
    )
    path = tmp_path / "digits.igs.mha"
    path.write_text(text)
    taken = _frames_read_regularly(monkeypatch)
    _assert_same_as_exact(path, text.encode(), "digits.igs.mha")
    # a call per frame would be 1,500 (the first half; then a field more per frame)
    assert len(taken) < 3000 // 8, len(taken)
    assert sum(taken) > 0


HEADERS = [
    b"ObjectType = Image\nNDims = 3\nDimSize = 1 1 20\n",
    b"  Spaced Key\t=\t value with  spaces \t\n\n\nElementType=MET_UCHAR\nNDims = 3\nNDims = 4",
    b"Comment = \nEmpty =\n",
    b"Two = equals = signs\n",  # Arrow's reader refuses it
    b"No equals sign\n",
    b" = no key\n",
    b"CR = LF\r\nNext = 1\r\n",  # not plain: Arrow reads it
    b"Vertical = tab\x0b\n",  # not plain either
]


@pytest.mark.parametrize("text", HEADERS)
def test_header_lines_read_in_python_as_arrows_reader_reads_them(
    text: bytes, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A few plain header lines are read without Arrow; what they give (the keys, values
    and line counts, or a refusal) is what the Arrow reader gives."""
    import pyarrow as pa

    from app.importers import plus

    def read(state: plus._FastState) -> object:
        try:
            return state._read_lines(memoryview(text), pa.system_memory_pool())
        except pa.ArrowInvalid:
            return "refused"

    plain = plus._FastState(len(text), None)
    got = read(plain)
    arrow = plus._FastState(len(text), None)
    monkeypatch.setattr(plus._FastState, "_plain_header", lambda self, piece: None)
    want = read(arrow)
    assert got == want, text
    if want is True:
        assert plain.header == arrow.header and plain.seen == arrow.seen, text


def test_long_field_names_do_not_make_the_key_windows_outgrow_the_piece(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every line's window is as long as the longest key: with many fields and one very
    long name, the windows of a piece would be hundreds of times the piece. The reader
    declines such frames (read line by line) and the frames are the exact reader's."""
    import tracemalloc

    from app.importers import plus

    monkeypatch.setattr(plus, "FAST_BLOCK_BYTES", 1 << 20)
    lines = ["ObjectType = Image"]
    long_name = "L" * 8000
    for i in range(40):
        f = f"Seq_Frame{i:04d}"
        lines.append(f"{f}_ToolToTrackerTransform = 1 0 0 {i} 0 1 0 0 0 0 1 0 0 0 0 1")
        lines.append(f"{f}_Timestamp = {i / 10}")
        lines += [f"{f}_F{k} = {k}" for k in range(200)]
        lines.append(f"{f}_{long_name} = x")
    lines.append("ElementDataFile = LOCAL")
    raw = ("\n".join(lines) + "\n").encode()
    path = tmp_path / "long.igs.mha"
    path.write_bytes(raw)
    tracemalloc.start()
    try:
        _assert_same_as_exact(path, raw, "long.igs.mha")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # unbounded, the windows of 203 lines of 8 kB per frame took 75 MB here
    assert peak < 40 * len(raw), (peak, len(raw))
