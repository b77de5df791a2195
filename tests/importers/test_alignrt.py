"""AlignRT real-time deltas, from files these tests write in the documented layout."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.importers import ImportFormatError, import_frames

HEADER_KEYS = (
    "Patient Name",
    "Patient ID",
    "Plan",
    "Site",
    "Field",
    "Date",
    "Time",
    "Camera Unit",
    "Reference Surface",
    "ROI",
    "Software Version",
)


def alignrt_text(
    t_s: np.ndarray, deltas: np.ndarray, unit: str = "cm", invalid_rows: tuple[int, ...] = ()
) -> str:
    """Write deltas given in mm ``[VRT, LNG, LAT, Rtn, Roll, Pitch]`` as a deltas file."""
    lines = [f"{k}:, value {i}" for i, k in enumerate(HEADER_KEYS)]
    assert len(lines) == 11
    lines.append(
        f" Elapsed Time (sec), D.VRT ({unit}), D.LNG ({unit}), D.LAT ({unit}),"
        " D.Rtn (deg), D.Roll (deg), D.Pitch (deg), XRayState"
    )
    scale = 0.1 if unit == "cm" else 1.0
    for i, (t, d) in enumerate(zip(t_s, deltas, strict=True)):
        vals = [d[0] * scale, d[1] * scale, d[2] * scale, d[3], d[4], d[5]]
        if i in invalid_rows:
            vals = [999.0] * 6
        lines.append(f" {t:.3f}, " + ", ".join(f"{v:.5f}" for v in vals) + ", 0")
    return "\r\n".join(lines) + "\r\n"


@pytest.fixture
def truth() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(5)
    t = np.arange(40) * 0.25
    d = np.column_stack([rng.uniform(-10, 10, (40, 3)), rng.uniform(-2, 2, (40, 3))])
    return t, np.round(d, 4)


def test_cm_and_mm_files_give_the_same_frames(truth) -> None:  # type: ignore[no-untyped-def]
    t, d = truth
    cm = import_frames("alignrt", alignrt_text(t, d, "cm"), name="cm.txt")
    mm = import_frames("alignrt", alignrt_text(t, d, "mm"), name="mm.txt")
    assert cm.meta["units"] == {"LAT": "cm", "LNG": "cm", "VRT": "cm"}
    assert mm.meta["units"]["VRT"] == "mm"
    assert cm.meta["header"]["Patient Name"] == "value 0" and len(cm.meta["header"]) == 11
    assert cm.warnings == ()
    shorter = alignrt_text(t, d, "cm").split("\r\n", 2)[2]  # two header lines fewer
    res = import_frames("alignrt", shorter, name="s.txt")
    assert len(res.frames) == 40 and "9 header lines" in res.warnings[0]
    for res in (cm, mm):
        f = res.frames
        assert len(f) == 40 and res.n_invalid == 0
        np.testing.assert_allclose(f.t_s, t)
        # default mapping x=LAT, y=LNG, z=VRT
        np.testing.assert_allclose(f.position_mm, d[:, [2, 1, 0]], atol=1e-4)
        # assumed convention: extrinsic xyz of [Pitch, Roll, Rtn]
        expect = Rotation.from_euler("xyz", d[:, [5, 4, 3]], degrees=True)
        got = Rotation.from_quat(f.quat_wxyz[:, [1, 2, 3, 0]])
        assert np.degrees((expect.inv() * got).magnitude()).max() < 1e-6


def test_999_rows_are_invalid_and_kept(truth) -> None:  # type: ignore[no-untyped-def]
    t, d = truth
    res = import_frames("alignrt", alignrt_text(t, d, "cm", invalid_rows=(3, 4, 17)), name="a.txt")
    assert len(res.frames) == 40 and res.n_invalid == 3
    assert np.flatnonzero(~res.frames.valid).tolist() == [3, 4, 17]
    np.testing.assert_allclose(res.frames.position_mm[3], [9990.0] * 3)  # as recorded, in mm


def test_mapping_flips_and_warns_on_reflection(truth) -> None:  # type: ignore[no-untyped-def]
    t, d = truth
    text = alignrt_text(t, d, "mm")
    res = import_frames("alignrt", text, mapping="x=-LAT,y=LNG,z=VRT", name="a.txt")
    np.testing.assert_allclose(res.frames.position_mm[:, 0], -d[:, 2], atol=1e-4)
    assert len(res.warnings) == 1 and "reflection" in res.warnings[0]
    assert "calibration cannot absorb" in res.warnings[0]
    # a proper mapping (a 90° turn about VRT) warns about nothing and turns orientations too
    turned = import_frames("alignrt", text, mapping="x=LNG,y=-LAT,z=VRT", name="a.txt")
    assert turned.warnings == ()
    np.testing.assert_allclose(
        turned.frames.position_mm[:, :2], np.c_[d[:, 1], -d[:, 2]], atol=1e-4
    )
    m = np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1.0]])
    plain = import_frames("alignrt", text, name="a.txt").frames
    r0 = Rotation.from_quat(plain.quat_wxyz[:, [1, 2, 3, 0]]).as_matrix()
    r1 = Rotation.from_quat(turned.frames.quat_wxyz[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(r1, m @ r0 @ m.T, atol=1e-9)


def test_bad_mapping_is_an_import_error(truth) -> None:  # type: ignore[no-untyped-def]
    t, d = truth
    with pytest.raises(ImportFormatError, match="LAT is used twice"):
        import_frames("alignrt", alignrt_text(t, d), mapping="x=LAT,y=-LAT,z=VRT", name="a.txt")


def _broken(truth, old: str, new: str) -> str:  # type: ignore[no-untyped-def]
    text = alignrt_text(*truth)
    assert old in text
    return text.replace(old, new, 1)


def test_malformed_files(truth) -> None:  # type: ignore[no-untyped-def]
    cases = [
        (_broken(truth, "D.LNG (cm)", "D.LNG (in)"), "a.txt:12: column 'D.LNG (in)': unit 'in'"),
        (_broken(truth, " D.Roll (deg),", ""), "a.txt:12: missing column(s) D.Roll"),
        (_broken(truth, " Elapsed Time (sec),", " Time,"), "no CSV header with an 'Elapsed Time"),
    ]
    text = alignrt_text(*truth)
    lines = text.split("\r\n")
    bad = lines.copy()
    bad[14] = bad[14].replace(", ", ", x", 1)  # a bad number in the third data row
    cases.append(("\r\n".join(bad), "a.txt:15: column 'D.VRT (cm)': 'x"))
    cases.append(("\r\n".join(lines[:20]) + "\r\n 4.250, 0.1", "a.txt:21: row has 2 fields"))
    back = lines.copy()
    back[20] = back[20].replace(" 2.000,", " 0.100,")
    cases.append(("\r\n".join(back), "a.txt:21: elapsed time goes backwards"))
    cases.append(("\r\n".join(lines[:12]), "a.txt:12: no data rows"))
    nan = lines.copy()
    parts = nan[13].split(",")
    parts[1] = " nan"  # D.VRT of the second data row
    nan[13] = ",".join(parts)
    cases.append(("\r\n".join(nan), "a.txt:14: column 'D.VRT (cm)': 'nan' is not a finite"))
    cases.append(("", "a.txt: file is empty"))
    for content, expected in cases:
        with pytest.raises(ImportFormatError) as exc:
            import_frames("alignrt", content, name="a.txt")
        assert expected in str(exc.value), (expected, str(exc.value))
        assert "\n" not in str(exc.value)


def test_binary_junk_is_refused() -> None:
    junk = bytes(np.random.default_rng(2).integers(0, 256, 3000, dtype=np.uint8))
    with pytest.raises(ImportFormatError, match=r"^j\.bin(:\d+)?: (binary data|not UTF-8)"):
        import_frames("alignrt", junk, name="j.bin")
