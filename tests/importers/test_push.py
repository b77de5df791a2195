"""HTTP-push batch parsing and validation."""

from __future__ import annotations

import copy
import json
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.importers import ImportFormatError
from app.importers.push import SCHEMA, parse_push_batch


def _batch(n: int = 5, seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    q = Rotation.random(n, random_state=rng).as_quat()[:, [3, 0, 1, 2]]
    p = rng.uniform(-100, 100, (n, 3))
    frames = [
        {
            "t_s": 10.0 + 0.125 * i,
            "x_mm": p[i, 0],
            "y_mm": p[i, 1],
            "z_mm": p[i, 2],
            "qw": q[i, 0],
            "qx": q[i, 1],
            "qy": q[i, 2],
            "qz": q[i, 3],
            "valid": 1,
            "device_frame": 100 + i,
        }
        for i in range(n)
    ]
    return {"schema": SCHEMA, "device": "polaris-1", "frames": frames}


def test_a_good_batch_round_trips() -> None:
    doc = _batch()
    fs = parse_push_batch(json.dumps(doc).encode(), received_at_s=1234.5)
    assert len(fs) == 5 and fs.valid.all()
    np.testing.assert_array_equal(fs.t_s, [f["t_s"] for f in doc["frames"]])
    np.testing.assert_array_equal(
        fs.position_mm, [[f["x_mm"], f["y_mm"], f["z_mm"]] for f in doc["frames"]]
    )
    np.testing.assert_allclose(
        fs.quat_wxyz, [[f["qw"], f["qx"], f["qy"], f["qz"]] for f in doc["frames"]], atol=1e-15
    )
    np.testing.assert_array_equal(fs.device_frame, np.arange(100, 105))
    np.testing.assert_array_equal(fs.host_time_s, np.full(5, 1234.5))


def test_invalid_frames_may_omit_the_pose() -> None:
    doc = _batch(3)
    doc["frames"][1] = {"t_s": doc["frames"][1]["t_s"], "valid": 0, "x_mm": None, "device_frame": 1}
    fs = parse_push_batch(doc)
    assert fs.valid.tolist() == [True, False, True]
    assert np.isnan(fs.position_mm[1]).all() and np.isnan(fs.quat_wxyz[1]).all()
    assert fs.host_time_s is None


def _err(doc: Any, **kw: Any) -> str:
    data = doc if isinstance(doc, bytes | str) else json.dumps(doc)
    with pytest.raises(ImportFormatError) as exc:
        parse_push_batch(data, **kw)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("push")
    return msg


def _with(change) -> dict[str, Any]:  # type: ignore[no-untyped-def]
    doc = copy.deepcopy(_batch())
    change(doc)
    return doc


def test_rejections_are_precise() -> None:
    good = json.dumps(_batch())
    assert "not valid JSON" in _err(good[:-3])
    assert "NaN is not allowed" in _err(good.replace('"x_mm": ', '"x_mm": NaN, "_": ', 1))
    assert _err(good.replace('"y_mm": ', '"y_mm": 1e999, "_y": ', 1)).startswith("push:frames[0]")
    doc = _batch()
    doc["frames"][2]["z_mm"] = 1e999
    assert (
        _err(json.dumps(doc).replace("Infinity", "1e999")) == "push:frames[2].z_mm: must be finite"
    )
    assert (
        _err(_with(lambda d: d["frames"][3].update(x_mm="12")))
        == 'push:frames[3].x_mm: must be a number, got str "12"'
    )
    assert "must be a number, got bool" in _err(_with(lambda d: d["frames"][0].update(qw=True)))
    assert "must be a number, got null" in _err(_with(lambda d: d["frames"][0].update(qw=None)))
    assert (
        _err(_with(lambda d: d["frames"][1].pop("qz")))
        == "push:frames[1]: qz is missing from a valid frame"
    )
    assert "unknown key 'x'" in _err(_with(lambda d: d["frames"][1].update(x=1.0)))
    assert "unknown key 'extra'" in _err(_with(lambda d: d.update(extra=1)))
    assert "must be 0, 1, true or false" in _err(_with(lambda d: d["frames"][0].update(valid=2)))
    assert "is empty" in _err({"frames": []})
    assert "must be a list" in _err({"frames": {}})
    assert "must be a JSON object" in _err([1, 2])
    assert "expected 'trackqa.push/1'" in _err(_with(lambda d: d.update(schema="v0")))
    assert "device_frame is missing" in _err(_with(lambda d: d["frames"][4].pop("device_frame")))


def test_range_and_order() -> None:
    assert "quaternion norm 2 is not 1" in _err(
        _with(lambda d: d["frames"][2].update(qw=2.0, qx=0.0, qy=0.0, qz=0.0))
    )
    assert "beyond ±10000 mm (wrong unit?)" in _err(
        _with(lambda d: d["frames"][1].update(x_mm=25_000.0))
    )
    assert "out of range" in _err(_with(lambda d: d["frames"][1].update(t_s=1e12)))
    msg = _err(_with(lambda d: d["frames"][3].update(t_s=10.0)))
    assert msg.startswith("push:frames[3].t_s: 10 s does not follow 10.25 s")
    assert "does not follow" in _err(_with(lambda d: d["frames"][1].update(t_s=10.0)))
    assert "not after the previous batch" in _err(_batch(), after_t_s=10.0)
    parse_push_batch(_batch(), after_t_s=9.99)  # continuing is fine


def test_size_limits() -> None:
    assert "more than the limit of 3 per batch" in _err(_batch(5), max_frames=3)
    assert "more than the limit of 100" in _err(_batch(5), max_bytes=100)


def test_clean_batches_take_the_column_path_and_equal_the_scan() -> None:
    from app.importers import push

    rng = np.random.default_rng(4)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    frames = [
        {"t_s": 0.1 * i, "x_mm": float(rng.normal()), "y_mm": 2, "z_mm": -3.5,
         "qw": float(q[i, 0]), "qx": float(q[i, 1]), "qy": float(q[i, 2]), "qz": float(q[i, 3]),
         "valid": i % 7 != 3, "device_frame": i}
        for i in range(50)
    ]  # fmt: skip
    # valid as true/false, as 0/1, and invalid frames with null poses (what a tracker
    # sends when it loses the marker): all on the column path, equal to the scan
    variants = [frames, [{**f, "valid": int(f["valid"])} for f in frames]]
    nulls = [dict(f) for f in variants[1]]
    for f in nulls:
        if not f["valid"]:
            f.update(dict.fromkeys(push.POSE_KEYS))
    variants.append(nulls)
    for batch in variants:
        cols = push._clean_columns(batch)
        assert cols is not None
        scanned = push._scan_frames(batch, "push")
        for a, b in zip(cols, scanned, strict=True):
            np.testing.assert_array_equal(a, b)
    assert np.isnan(push._clean_columns(nulls)[1][3]).all()  # frame 3 is invalid
    got = parse_push_batch({"frames": frames})
    assert got.valid.sum() == 50 - 7 and got.device_frame.tolist() == list(range(50))
    # what the scan refuses never passes the column path
    refused = [
        [{**nulls[0], "x_mm": None}, *nulls[1:]],  # null in a valid frame
        [{**nulls[0], "t_s": None}, *nulls[1:]],
        [{**nulls[0], "valid": None}, *nulls[1:]],
        [{**nulls[0], "device_frame": None}, *nulls[1:]],
        [{**nulls[0], "x_mm": True}, *nulls[1:]],  # a bool where a number belongs
        [{**nulls[0], "valid": 2}, *nulls[1:]],
        [{**nulls[0], "qw": "1"}, *nulls[1:]],
        [{**nulls[0], "z_mm": 10**400}, *nulls[1:]],
        [{**nulls[3], "z_mm": 10**400}, *nulls[:3], *nulls[4:]],  # even in an invalid one
    ]
    for batch in refused:
        assert push._clean_columns(batch) is None
        with pytest.raises(ImportFormatError):
            push._scan_frames(batch, "push")


def test_a_flawed_batch_still_names_the_frame_and_field() -> None:
    good = {"t_s": 0.0, "x_mm": 1, "y_mm": 2, "z_mm": 3, "qw": 1, "qx": 0, "qy": 0, "qz": 0}
    cases = [
        ({**good, "x_mm": "1"}, "frames[1].x_mm"),
        ({**good, "x_mm": None}, "frames[1].x_mm"),
        ({**good, "valid": 2}, "frames[1].valid"),
        ({**good, "t_s": 10**400}, "frames[1].t_s"),
    ]
    for bad, where in cases:
        batch = {"frames": [good, {**bad, "t_s": bad["t_s"] if bad["t_s"] else 1.0}]}
        with pytest.raises(ImportFormatError) as ei:
            parse_push_batch(json.dumps(batch))
        assert str(ei.value).startswith(f"push:{where}:"), str(ei.value)


@pytest.mark.parametrize(
    "text",
    [
        '{"a": "[[[[", "b": [1, [2, {"c": "}}"}]]}',
        '{"a": "x\\\\"[[[", "b": [[[]]]}',
        '[[["\\\\\\\\"]]]',
        '{"frames": []}',
        "[" * 50 + "]" * 50,
        '"[[[["',
    ],
)
def test_nesting_depth_ignores_brackets_in_strings(text: str) -> None:
    from app.importers import push

    data = text.encode()
    want_brackets = push._JSON_STRING_RE.sub(b"", data).translate(None, push._NON_BRACKETS)
    want = 0
    depth = 0
    for c in want_brackets:
        depth += 1 if c in b"[{" else -1
        want = max(want, depth)
    assert push.json_nesting_depth(text) == want
    try:
        json.loads(text)
    except ValueError:
        return
    assert want >= 0


def test_push_batches_parse_the_same_through_orjson_and_json() -> None:
    frames = [
        {"t_s": i * 0.5, "x_mm": 1e-300, "y_mm": -0.0, "z_mm": 1234,
         "qw": 1, "qx": 0.0, "qy": 0, "qz": 0e0, "valid": 1}
        for i in range(5)
    ]  # fmt: skip
    text = json.dumps({"frames": frames, "device": "caf\u00e9"})
    got = parse_push_batch(text)
    want = parse_push_batch(json.loads(text))
    for col in ("t_s", "position_mm", "quat_wxyz", "valid"):
        np.testing.assert_array_equal(getattr(got, col), getattr(want, col))


def test_frames_with_other_keys_of_the_same_count_leave_the_column_path() -> None:
    from app.importers import push

    good = {"t_s": 0.0, "x_mm": 1, "y_mm": 2, "z_mm": 3, "qw": 1, "qx": 0, "qy": 0, "qz": 0}
    swapped = {k: v for k, v in good.items() if k != "qz"} | {"t_s": 1.0, "device_frame": 7}
    extra = {**good, "t_s": 1.0, "device_frame": 7}
    reordered = dict(reversed(list({**good, "t_s": 1.0}.items())))
    assert push._clean_columns([good, swapped]) is None  # same count, qz swapped out
    assert push._clean_columns([good, extra]) is None  # one key more
    assert "push:frames[1]: qz is missing from a valid frame" in _err({"frames": [good, swapped]})
    assert "frames[0]: device_frame is missing" in _err({"frames": [good, extra]})
    # the same keys in another order are still clean, and read by name
    cols = push._clean_columns([good, reordered])
    assert cols is not None
    np.testing.assert_array_equal(cols[1][1], [1, 2, 3, 1, 0, 0, 0])


@pytest.mark.parametrize("where", ["frame value", "device", "extra key", "schema"])
def test_a_deep_batch_is_refused_for_its_depth_even_when_it_parses(where: str) -> None:
    """orjson reads the batch first; a deep one still gets the depth answer, never another."""
    deep = "[" * 20 + "1" + "]" * 20
    frame = '{"t_s": 1.0, "x_mm": 1, "y_mm": 2, "z_mm": 3, "qw": 1, "qx": 0, "qy": 0, "qz": 0}'
    texts = {
        "frame value": '{"frames": [' + frame.replace('"x_mm": 1', f'"x_mm": {deep}') + "]}",
        "device": '{"device": ' + deep + ', "frames": [' + frame + "]}",
        "extra key": '{"bogus": ' + deep + ', "frames": [' + frame + "]}",
        "schema": '{"schema": ' + deep + ', "frames": [' + frame + "]}",
    }
    json.loads(texts[where])  # valid JSON: only the depth is wrong
    with pytest.raises(ImportFormatError, match="nested deeper than 8 levels"):
        parse_push_batch(texts[where])
    shallow = '{"schema": "trackqa.push/1", "device": "d", "frames": [' + frame + "]}"
    assert len(parse_push_batch(shallow)) == 1
