"""TrackingQA in pylinac's shape: data in the constructor, options in analyze(), text from
results(), the typed model from results_data(), plotly figures from plot(), and nothing
computed behind the caller's back. The tutorial's code runs as written."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pypdf import PdfReader

from app.contracts.result import ResultDocument
from app.core.protocols import get_protocol
from app.core.simulator import simulate_session
from app.qa import AnalysisError, TrackingQA
from app.reports.figures import MAGNIFICATION

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def session():
    return simulate_session(get_protocol("daily-quick"), "polaris-like", seed=11)


def test_nothing_is_computed_before_analyze(session, tmp_path: Path) -> None:
    qa = TrackingQA(session.poses, session.frames)
    for call in (qa.results, qa.results_data, qa.plot, lambda: qa.analysis,
                 lambda: qa.publish_pdf(tmp_path / "x.pdf")):  # fmt: skip
        with pytest.raises(AnalysisError, match=r"call analyze\(\) first"):
            call()
    assert not (tmp_path / "x.pdf").exists()


def test_analyze_takes_the_options_and_results_are_text_and_model(session) -> None:
    qa = TrackingQA(session.poses, session.frames)
    res = qa.analyze(profile="conventional", method="sequential")
    assert res is qa.analysis
    text = qa.results()
    assert isinstance(text, str) and "Verdict (conventional v2" in text
    assert "Calibration (sequential" in text
    doc = qa.results_data()
    assert isinstance(doc, ResultDocument)
    assert doc.calibration.method == "sequential" and doc.verdict.profile == "conventional"
    assert doc.to_dict() == json.loads(json.dumps(res.to_dict()))
    # A second analyze() with other options replaces the result.
    qa.analyze(profile="srs")
    assert qa.results_data().verdict.profile == "srs" and "Verdict (srs" in qa.results()
    with pytest.raises(AnalysisError, match="unknown method"):
        qa.analyze(method="magic")


def test_the_figures_show_the_documents_numbers(session) -> None:
    qa = TrackingQA(session.poses, session.frames)
    qa.analyze()
    doc = qa.analysis.to_dict()
    poses = doc["evaluation"]["poses"]
    states = list(dict.fromkeys(p["angular_state"] for p in poses))
    figs = qa.plot()
    assert len(figs) == len(states) + 1
    # Fig. 5 kind: intended positions and measured = intended + magnification × error.
    first = [p for p in poses if p["angular_state"] == states[0]]
    intended, measured = figs[0].data[0], figs[0].data[1]
    np.testing.assert_allclose(intended.x, [p["intended"]["lr_mm"] for p in first])
    np.testing.assert_allclose(
        measured.z,
        [p["intended"]["ap_mm"] + MAGNIFICATION * p["error"]["ap_mm"] for p in first],
    )
    # Fig. 6 kind: each pose's error per axis, and the profile's levels as lines.
    errors = figs[-1]
    by_name = {t.name: t for t in errors.data}
    np.testing.assert_allclose(by_name["SI"].y, [p["error"]["si_mm"] for p in poses])
    np.testing.assert_allclose(by_name["yaw"].y, [p["error"]["yaw_deg"] for p in poses])
    levels = sorted({round(s.y0, 6) for s in errors.layout.shapes})
    prof = doc["profile"]
    for v in (prof["translation_tolerance_mm"], prof["rotation_action_deg"]):
        assert v in levels and -v in levels


def test_pose_ids_in_figures_stay_text(session) -> None:
    poses = session.poses
    evil = tuple(
        f"<b onmouseover=x>{p}&" if ph == "evaluation" else p
        for p, ph in zip(poses.pose_id, poses.phase, strict=True)
    )
    qa = TrackingQA(type(poses)(**{**poses.__dict__, "pose_id": evil}), session.frames)
    qa.analyze()
    hover = " ".join(qa.plot()[0].data[0].text)
    assert "<b " not in hover and "&lt;b onmouseover=x&gt;" in hover and "&amp;" in hover


def test_from_demo_is_a_session_to_try(session) -> None:
    qa = TrackingQA.from_demo()
    assert qa.poses.pose_id == session.poses.pose_id
    np.testing.assert_array_equal(qa.frames.t_s, session.frames.t_s)
    qa.analyze()
    assert qa.results_data().verdict.status == "ok"


def test_the_facade_imports_neither_pydantic_nor_plotly() -> None:
    code = (
        "import sys, app.qa; "
        "bad = sorted(m for m in ('pydantic', 'plotly', 'app.contracts', 'app.reports') "
        "if m in sys.modules); print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_tutorial_runs_on_the_shipped_recording(tmp_path: Path) -> None:
    text = (ROOT / "docs" / "tutorial.md").read_text(encoding="utf-8")
    (code,) = re.findall(r"```python\n(.*?)```", text, re.S)
    assert len(code.strip().splitlines()) <= 12  # "in ten lines", imports aside
    check = """
truth = __import__("json").load(open(ROOT + "/docs/examples/daily-quick/truth.json"))
import numpy as np
from scipy.spatial.transform import Rotation
cal = qa.analysis.calibration
R_AH = Rotation.from_matrix(np.array(truth["extrinsics"]["R_AH"]))
err_deg = np.rad2deg((cal.R_HA * R_AH).magnitude())
print("RESULT", doc.verdict.status, float(err_deg), len(figures))
"""
    script = (
        f"ROOT = {str(ROOT)!r}\nimport os\nos.chdir(ROOT)\n"
        + code.replace('"daily-quick.pdf"', repr(str(tmp_path / "daily-quick.pdf")))
        + check
    )
    env = {**os.environ, "MPLBACKEND": "Agg"}
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert "Verdict (srs v2" in r.stdout  # print(qa.results())
    status, err_deg, n_figs = r.stdout.split("RESULT ")[1].split()
    assert status == "ok" and float(err_deg) < 0.5 and int(n_figs) == 5
    assert "Demo clinic" in PdfReader(tmp_path / "daily-quick.pdf").pages[0].extract_text()
