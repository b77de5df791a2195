"""Generic CSV with a column mapping."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.importers import ImportFormatError, import_frames

RNG = np.random.default_rng(11)
N = 25
T = np.arange(N) * 0.05
P = RNG.uniform(-50, 50, (N, 3))
R = Rotation.random(N, random_state=RNG)


def _csv(header: list[str], cols: list[np.ndarray], sep: str = ",") -> str:
    data = np.column_stack(cols)
    rows = [sep.join(header)] + [sep.join(f"{v:.12g}" for v in row) for row in data]
    return "\n".join(rows) + "\n"


def _angle_deg(a: np.ndarray, b: Rotation) -> float:
    return float(np.degrees((Rotation.from_quat(a[:, [1, 2, 3, 0]]).inv() * b).magnitude()).max())


def test_quaternion_columns_with_names_and_spaces() -> None:
    q = R.as_quat()  # x y z w
    text = _csv(
        ["Time", " PosX", " PosY", " PosZ", " Q0", " Qx", " Qy", " Qz"],
        [T, P, q[:, [3]], q[:, :3]],
    )
    spec = "t=Time,x=PosX,y=PosY,z=PosZ,qw=Q0,qx=Qx,qy=Qy,qz=Qz"
    res = import_frames("csv", text, columns=spec, name="g.csv")
    np.testing.assert_allclose(res.frames.t_s, T)
    np.testing.assert_allclose(res.frames.position_mm, P, atol=1e-9)
    assert _angle_deg(res.frames.quat_wxyz, R) < 1e-8
    assert res.frames.valid.all() and res.n_invalid == 0


def test_euler_cm_ms_semicolon_and_validity_column() -> None:
    ang = R.as_euler("zyx", degrees=True)
    valid = np.where(np.arange(N) % 7 == 3, 0.0, 1.0)
    text = _csv(
        ["ms", "X", "Y", "Z", "A", "B", "C", "ok"],
        [T * 1000, P / 10, ang, valid],
        sep=";",
    )
    spec = "t=ms,time_unit=ms,x=X,y=Y,z=Z,rx=A,ry=B,rz=C,euler=zyx,unit=cm,valid=ok"
    res = import_frames("csv", text, columns=spec, name="g.csv")
    np.testing.assert_allclose(res.frames.t_s, T, atol=1e-12)
    np.testing.assert_allclose(res.frames.position_mm, P, atol=1e-8)
    assert _angle_deg(res.frames.quat_wxyz, R) < 1e-8
    assert res.n_invalid == 4 and np.flatnonzero(~res.frames.valid).tolist() == [3, 10, 17, 24]


def test_matrix_columns_and_mapping() -> None:
    mats = np.tile(np.eye(4), (N, 1, 1))
    mats[:, :3, :3] = R.as_matrix()
    mats[:, :3, 3] = P
    header = ["t"] + [f"m{i}{j}" for i in range(4) for j in range(4)]
    text = _csv(header, [T, mats.reshape(N, 16)], sep="\t")
    res = import_frames("csv", text, columns="t=t,matrix=m00", mapping="x=Y,y=-X,z=Z", name="g.csv")
    m = np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(res.frames.position_mm, P @ m.T, atol=1e-9)
    expect = Rotation.from_matrix(m @ R.as_matrix() @ m.T)
    assert _angle_deg(res.frames.quat_wxyz, expect) < 1e-8
    assert res.warnings == ()


def test_default_columns_read_trackqa_like_names() -> None:
    q = R.as_quat()
    text = _csv(
        ["t_s", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz"], [T, P, q[:, [3]], q[:, :3]]
    )
    assert len(import_frames("csv", text, name="g.csv").frames) == N


@pytest.mark.parametrize(
    ("spec", "problem"),
    [
        ("x=X,y=Y,z=Z,qw=A,qx=B,qy=C,qz=D", "the time column t= is required"),
        ("t=T,x=X,y=Y,z=Z", "give exactly one orientation"),
        ("t=T,x=X,y=Y,z=Z,qw=A,rx=B,ry=C,rz=D,qx=E,qy=F,qz=G", "quaternion and euler"),
        ("t=T,x=X,y=Y,qw=A,qx=B,qy=C,qz=D", "missing z"),
        ("t=T,x=X,y=Y,z=Z,rx=A,ry=B,rz=C,unit=inch", "unit='inch'"),
        ("t=T,x=X,y=Y,z=Z,rx=A,ry=B,rz=C,euler=abc", "euler='abc'"),
        ("t=T,matrix=M,x=X", "position comes from the matrix"),
        ("t=T,colour=red,matrix=M", "unknown key 'colour'"),
        ("t=T,t=U,matrix=M", "t is given twice"),
    ],
)
def test_column_spec_errors(spec: str, problem: str) -> None:
    with pytest.raises(ImportFormatError) as exc:
        import_frames("csv", "T,X\n1,2\n", columns=spec, name="g.csv")
    assert problem in str(exc.value)
    assert str(exc.value).startswith("g.csv: column spec")


def test_data_errors_name_the_row() -> None:
    q = R.as_quat()
    header = ["t_s", "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz"]
    good = _csv(header, [T, P, q[:, [3]], q[:, :3]]).split("\n")
    spec = "t=t_s,x=x_mm,y=y_mm,z=z_mm,qw=qw,qx=qx,qy=qy,qz=qz"

    def err(lines: list[str], columns: str = spec) -> str:
        with pytest.raises(ImportFormatError) as exc:
            import_frames("csv", "\n".join(lines), columns=columns, name="g.csv")
        return str(exc.value)

    bad = good.copy()
    bad[4] = bad[4].replace(",", ",abc", 1)
    assert err(bad).startswith("g.csv:5: column 'x_mm': 'abc")
    bad = good.copy()
    bad[6] = "0.3,1,2,3,2,0,0,0"
    assert err(bad) == "g.csv:7: quaternion norm 2 is not 1"
    bad = good.copy()
    bad[6] = "0.0001,1,2,3,1,0,0,0"
    assert err(bad) == "g.csv:7: time goes backwards"
    bad = good.copy()
    bad[3] = "0.1,1,2"
    assert err(bad).startswith("g.csv:4: row has 3 fields")
    bad = good.copy()
    bad[3] = "0.1,nan,2,3,1,0,0,0"
    assert err(bad) == "g.csv:4: column 'x_mm': 'nan' in a valid row"
    assert err(good, spec.replace("qz=qz", "qz=quat_z")).startswith(
        "g.csv:1: no column 'quat_z' (for qz); the header has: t_s, x_mm"
    )
    assert err(good[:1]) == "g.csv:1: no data rows after the header"


def test_reflected_matrix_is_refused() -> None:
    mats = np.tile(np.eye(4), (N, 1, 1))
    mats[5, 2, 2] = -1
    header = ["t"] + [f"m{i}" for i in range(16)]
    text = _csv(header, [T, mats.reshape(N, 16)])
    with pytest.raises(ImportFormatError, match=r"^g\.csv:7: the 4x4 matrix is a reflection"):
        import_frames("csv", text, columns="t=t,matrix=m0", name="g.csv")


def test_empty_cells_allowed_only_in_invalid_rows() -> None:
    text = "t,x,y,z,qw,qx,qy,qz,state\n0,1,2,3,1,0,0,0,OK\n0.1,,,,,,,,MISSING\n"
    spec = "t=t,x=x,y=y,z=z,qw=qw,qx=qx,qy=qy,qz=qz,valid=state"
    f = import_frames("csv", text, columns=spec, name="g.csv").frames
    assert f.valid.tolist() == [True, False] and np.isnan(f.position_mm[1]).all()
    with pytest.raises(ImportFormatError, match=r"g\.csv:3: column 'state': 'maybe'"):
        import_frames("csv", text.replace("MISSING", "maybe"), columns=spec, name="g.csv")


def _exact(raw: bytes, spec: str, mapping: str | None = None):
    """The import with the Arrow path switched off: the exact reader alone."""
    from app.importers import generic

    saved = generic._arrow_import
    generic._arrow_import = lambda *a: None
    try:
        return generic.import_generic_csv(raw, "g.csv", columns=spec, mapping=mapping)
    finally:
        generic._arrow_import = saved


def _quat_csv(with_state: bool = False) -> str:
    """T, P and R as a quaternion CSV; with a ``state`` column, every fifth frame from the
    third on flagged ``invalid``."""
    q = R.as_quat()
    text = _csv(["t", "x", "y", "z", "qw", "qx", "qy", "qz"], [T, P, q[:, [3]], q[:, :3]])
    if not with_state:
        return text
    valid = np.where(np.arange(N) % 5 == 2, "invalid", "OK")
    lines = text.splitlines()
    return "\n".join(
        [lines[0] + ",state"] + [f"{ln},{v}" for ln, v in zip(lines[1:], valid, strict=True)]
    )


def test_the_arrow_path_equals_the_exact_reader() -> None:
    from app.importers import generic

    quat_text, with_flags = _quat_csv(), _quat_csv(with_state=True)
    mats = np.tile(np.eye(4), (N, 1, 1))
    mats[:, :3, :3] = R.as_matrix()
    mats[:, :3, 3] = P
    matrix_text = _csv(["t"] + [f"m{i}" for i in range(16)], [T, mats.reshape(N, 16)], sep="\t")
    euler_text = _csv(["t", "x", "y", "z", "a", "b", "c"], [T, P, R.as_euler("xyz", True)])
    # the usual 0/1 flags (read as they are), and 0/1 beside other spellings (trimmed)
    digits = with_flags.replace(",invalid", ",0").replace(",OK", ",1")
    mixed = digits.replace(",1\n", ", True \n", 3)
    assert mixed.count(" True ") == 3 and ",0\n" in digits
    cases = [
        (quat_text, "t=t,x=x,y=y,z=z,qw=qw,qx=qx,qy=qy,qz=qz", None),
        (with_flags, "t=t,x=x,y=y,z=z,qw=qw,qx=qx,qy=qy,qz=qz,valid=state", "x=-Y,y=X,z=Z"),
        (digits, "t=t,x=x,y=y,z=z,qw=qw,qx=qx,qy=qy,qz=qz,valid=state", None),
        (mixed, "t=t,x=x,y=y,z=z,qw=qw,qx=qx,qy=qy,qz=qz,valid=state", None),
        (matrix_text, "t=t,matrix=m0,unit=cm", None),
        (euler_text, "t=t,x=x,y=y,z=z,rx=a,ry=b,rz=c,time_unit=ms", None),
    ]
    for text, spec, mapping in cases:
        raw = text.encode()
        parsed = generic.parse_columns(spec)
        axis_map = generic.parse_mapping(mapping, generic.DEVICE_AXES)
        fast = generic._arrow_import(raw, "g.csv", parsed, axis_map)
        assert fast is not None, spec
        exact = _exact(raw, spec, mapping)
        for col in ("t_s", "position_mm", "quat_wxyz", "valid"):
            np.testing.assert_array_equal(getattr(fast.frames, col), getattr(exact.frames, col))
        assert fast.meta == exact.meta and fast.warnings == exact.warnings


def test_a_flawed_csv_gets_the_exact_readers_message() -> None:
    q = R.as_quat()
    text = _csv(["t", "x", "y", "z", "qw", "qx", "qy", "qz"], [T, P, q[:, [3]], q[:, :3]])
    lines = text.splitlines()
    spec = "t=t,x=x,y=y,z=z,qw=qw,qx=qx,qy=qy,qz=qz"
    variants = {
        "bad number": [*lines[:5], lines[5].replace(",", ",x", 1), *lines[6:]],
        "backwards": [*lines[:5], lines[3], *lines[5:]],
        "short row": [*lines[:5], "1,2,3", *lines[5:]],
        "not unit": [*lines[:5], "9," + ",".join(["2"] * 7), *lines[6:]],
    }
    for what, ls in variants.items():
        raw = ("\n".join(ls) + "\n").encode()
        with pytest.raises(ImportFormatError) as got:
            import_frames("csv", raw, columns=spec, name="g.csv")
        with pytest.raises(ImportFormatError) as want:
            _exact(raw, spec)
        assert str(got.value) == str(want.value), what
        assert isinstance(got.value.row, int), (what, str(got.value))


def test_a_file_read_in_pieces_equals_the_exact_reader(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """From disk in small pieces (and from memory): the same frames as the exact reader,
    and a flaw in a later piece still gets the exact reader's message."""
    from app.importers import pieces

    monkeypatch.setattr(pieces, "PIECE_BYTES", 200)
    text = _quat_csv(with_state=True)
    spec = "t=t,x=x,y=y,z=z,qw=qw,qx=qx,qy=qy,qz=qz,valid=state"
    for mapping in (None, "x=-Y,y=X,z=Z"):
        path = tmp_path / "g.csv"
        path.write_text(text)
        exact = _exact(text.encode(), spec, mapping)
        for source in (path, text.encode()):
            got = import_frames("csv", source, columns=spec, mapping=mapping, name="g.csv")
            for col in ("t_s", "position_mm", "quat_wxyz", "valid"):
                np.testing.assert_array_equal(getattr(got.frames, col), getattr(exact.frames, col))
    lines = text.split("\n")
    for what, bad in {
        "bad number": lines[20].replace(",", ",x", 1),
        "NUL": lines[20] + "\x00",
        "unknown flag": lines[20].replace(",OK", ",maybe"),
    }.items():
        path.write_text("\n".join([*lines[:20], bad, *lines[21:]]))
        with pytest.raises(ImportFormatError) as got_err:
            import_frames("csv", path, columns=spec, name="g.csv")
        with pytest.raises(ImportFormatError) as want:
            _exact(path.read_bytes(), spec)
        assert str(got_err.value) == str(want.value), what
        assert got_err.value.row == 21, (what, str(got_err.value))


def test_a_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ImportFormatError, match=r"nope\.csv: cannot read file"):
        import_frames("csv", tmp_path / "nope.csv")
    with pytest.raises(ImportFormatError, match=r"nope\.mha: cannot read file"):
        import_frames("plus", tmp_path / "nope.mha")


def test_digit_flags_are_read_from_the_buffers_or_declined() -> None:
    """0/1 cells are read from the string column's buffers (sliced chunks too); any other
    spelling, a longer cell or a null sends the column to the trimming lookup (None)."""
    import pyarrow as pa

    from app.importers.generic import _digit_flags

    sliced = pa.array(["0", "1", "0", "0"]).slice(1, 2)
    col = pa.chunked_array([pa.array(["1", "0", "1"]), sliced, pa.array([], pa.string())])
    assert _digit_flags(col).tolist() == [True, False, True, True, False]
    for cells in (["1", "ok"], ["1", "2"], ["1", "10"], ["1", " 1"], ["1", None], ["", "1"]):
        assert _digit_flags(pa.chunked_array([pa.array(cells, pa.string())])) is None, cells
    assert _digit_flags(pa.chunked_array([], pa.string())).tolist() == []
