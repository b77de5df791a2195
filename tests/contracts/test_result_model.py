"""The result document's pydantic model: it reads real documents without changing a byte,
refuses broken ones, and its published JSON Schema is the one the code makes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from app.cli import main as cli_main
from app.cli.schema import result_schema_text
from app.contracts.result import ResultDocument, result_json_schema
from app.core.protocols import get_protocol
from app.core.simulator import drop_frames, simulate_session
from app.qa import TrackingQA
from app.records import canonical_json

ROOT = Path(__file__).resolve().parents[2]


def _doc(**kw: object) -> dict:
    s = simulate_session(get_protocol("daily-quick"), "polaris-like", seed=11)
    frames = s.frames
    if kw.pop("drop_pose", False):
        # Drop every frame of the first evaluation pose's dwell: it is lost, its values null.
        ev = int(np.flatnonzero(s.poses.mask("evaluation"))[0])
        t0, t1 = s.poses.t_start_s[ev], s.poses.t_end_s[ev]
        frames = drop_frames(frames, (frames.t_s >= t0) & (frames.t_s <= t1))
    res = TrackingQA(s.poses, frames).analyze(**kw)  # type: ignore[arg-type]
    return json.loads(json.dumps(res.to_dict()))


@pytest.mark.parametrize(
    "kw",
    [{}, {"method": "sequential", "profile": "conventional"}, {"drop_pose": True}],
    ids=["joint", "sequential", "lost-pose"],
)
def test_a_real_document_reads_back_byte_for_byte(kw: dict) -> None:
    doc = _doc(**kw)
    model = ResultDocument.model_validate(doc)
    assert canonical_json(model.to_dict()) == canonical_json(doc)
    assert model.verdict.status == doc["verdict"]["status"]
    assert [p.pose_id for p in model.evaluation.poses] == [
        p["pose_id"] for p in doc["evaluation"]["poses"]
    ]
    if kw.get("drop_pose"):
        lost = model.evaluation.poses[0]
        assert lost.tracked is False and lost.error.lr_mm is None
        assert lost.pose_id in model.evaluation.untracked


def test_integers_stay_integers_and_extra_keys_stay() -> None:
    doc = _doc()
    doc["time_offset_s"] = 0  # an integer, as a hand-written or older document may hold
    doc["evaluation"]["poses"][0]["added_later"] = {"x": 1}
    back = ResultDocument.model_validate(doc).to_dict()
    assert back["time_offset_s"] == 0 and isinstance(back["time_offset_s"], int)
    assert back["evaluation"]["poses"][0]["added_later"] == {"x": 1}


@pytest.mark.parametrize(
    ("path", "value"),
    [
        (("verdict", "status"), "fine"),
        (("reference",), "measured"),
        (("calibration", "method"), "magic"),
        (("calibration", "R_HA"), [[1, 0], [0, 1]]),
        (("evaluation", "poses", 0, "phase"), "warm-up"),
    ],
)
def test_a_broken_document_is_refused_where_it_is_broken(path: tuple, value: object) -> None:
    doc = _doc()
    target = doc
    for k in path[:-1]:
        target = target[k]
    target[path[-1]] = value
    with pytest.raises(ValidationError) as ei:
        ResultDocument.model_validate(doc)
    assert any(tuple(e["loc"][: len(path)]) == path for e in ei.value.errors()), ei.value


def test_the_published_schema_is_the_code_s() -> None:
    published = (ROOT / "docs" / "result-schema.json").read_text(encoding="utf-8")
    assert published == result_schema_text(), "regenerate: trackqa schema result"
    schema = json.loads(published)
    assert schema == result_json_schema()
    assert "schema" in schema["properties"] and "schema_" not in schema["properties"]
    status = schema["$defs"]["Verdict"]["properties"]["status"]
    assert schema["$defs"][status["$ref"].rsplit("/", 1)[1]]["enum"] == [
        "ok",
        "tolerance",
        "action",
    ]


def test_the_cli_prints_the_schema(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["schema", "result"]) == 0
    assert json.loads(capsys.readouterr().out) == result_json_schema()


def test_the_published_trends_schema_is_the_code_s() -> None:
    from app.cli.schema import trends_schema_text

    published = (ROOT / "docs" / "trends-schema.json").read_text(encoding="utf-8")
    assert published == trends_schema_text(), "regenerate: trackqa schema trends"
    schema = json.loads(published)
    point = schema["$defs"]["TrendPointOut"]["properties"]
    assert {"value", "status", "drift"} <= set(point)
    assert {"baseline", "control_limits", "points"} <= set(schema["properties"])
