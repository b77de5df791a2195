"""The PDF report: what it says, its images, and the three ways to get it (the API's is
tested in tests/api/test_reviews.py): ``TrackingQA.publish_pdf`` and ``--pdf``."""

from __future__ import annotations

import copy
import io
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from pypdf import PdfReader

from app.cli import main
from app.core.protocols import BUILTIN_PROTOCOLS
from app.core.simulator import simulate_session
from app.qa import TrackingQA
from app.records import canonical_json, document_sha256
from app.reports.pdf import ReportContext, pdf_bytes
from tests.recordings import simulate_recording


@pytest.fixture(scope="module")
def qa() -> TrackingQA:
    sim = simulate_session(BUILTIN_PROTOCOLS["daily-quick"], "hd-surface-like", seed=7)
    q = TrackingQA(sim.poses, sim.frames)
    q.analyze(profile="srs")
    return q


def _read(data: bytes | Path) -> tuple[str, int]:
    reader = PdfReader(io.BytesIO(data) if isinstance(data, bytes) else data)
    text = "\n".join(page.extract_text() for page in reader.pages)
    return text, sum(len(page.images) for page in reader.pages)


def _states(doc: dict[str, Any]) -> set[str]:
    return {p["angular_state"] for p in doc["evaluation"]["poses"]}


def test_publish_pdf_writes_the_whole_report(qa: TrackingQA, tmp_path: Path) -> None:
    out = tmp_path / "report.pdf"
    qa.publish_pdf(out, site="St Elsewhere RT", device="AlignRT bunker 2", serial="HD-0042",
                   phantom="hexapod A")  # fmt: skip
    assert out.read_bytes().startswith(b"%PDF-")
    text, n_images = _read(out)
    doc = qa.analysis.to_dict()
    for want in (
        "St Elsewhere RT",
        "AlignRT bunker 2",
        "HD-0042",
        "hexapod A",
        "daily-quick v1",
        "Not reviewed",
        f"trackqa {doc['software_version']}",
        doc["schema"],
        f"{doc['calibration']['lever_arm_mm']:.2f} mm",
        f"{doc['calibration']['condition_number']:.2f}",
        "u(R_HA) (1σ)",
        "rotation_tolerance_deg",
    ):
        assert want in text, want
    # The hash printed is SHA-256 of the canonical document (what storage will store).
    import hashlib

    digest = hashlib.sha256(canonical_json(doc).encode("ascii")).hexdigest()
    assert digest == document_sha256(doc) and digest in text
    assert {"ok": "✔ OK", "tolerance": "▲ TOLERANCE", "action": "✖ ACTION"}[
        doc["verdict"]["status"]
    ] in text
    for reason in doc["verdict"]["reasons"]:
        assert reason["pose_id"] in text
    for row in doc["evaluation"]["table_i"]:
        assert row["label"] in text
        for v in row["rmse"].values():
            assert f"{v:.3f}" in text
    for pose in doc["evaluation"]["poses"]:
        assert pose["pose_id"] in text
    assert n_images == len(_states(doc)) > 1
    # Schema 2: each pose's 3D error with its 95 % interval.
    if "vector_error_mm" in doc["evaluation"]["poses"][0]:
        q = doc["evaluation"]["poses"][0]
        lo, hi = q["vector_error_ci95_mm"]
        assert f"{q['vector_error_mm']:.3f} [{lo:.3f}, {hi:.3f}]" in " ".join(text.split())


def test_later_fields_are_shown_when_present(qa: TrackingQA) -> None:
    doc = copy.deepcopy(qa.analysis.to_dict())
    doc["warnings"] = [
        "time offset estimated from 3 poses only",
        {"code": "frame_gap", "message": "a 2.5 s gap in the frames at t = 40 s"},
    ]
    doc["timing"] = {"analysis_s": 0.42}
    doc["content_sha256"] = "ab" * 32
    # Per-pose 95 % intervals of the 3D errors (result schema 2).
    last = doc["evaluation"]["poses"][-1]
    last.update(vector_error_mm=0.2351, vector_error_ci95_mm=[0.1234, 0.3456],
                angle_error_deg=0.0567, angle_error_ci95_deg=[0.0123, 0.0987])  # fmt: skip
    # An untracked pose shows as such in the table and as a diamond in its plot.
    pose = doc["evaluation"]["poses"][0]
    pose.update(tracked=False, status=None, error=dict.fromkeys(pose["error"]))
    text, n_images = _read(pdf_bytes(doc, ReportContext(magnification=50)))
    assert "time offset estimated from 3 poses only" in text
    assert "a 2.5 s gap in the frames at t = 40 s (frame_gap)" in text
    assert "analysis_s" in text and "0.42" in text
    # The hash printed is the document's own, recomputed; never the one it claims.
    assert "ab" * 32 not in text and document_sha256(doc) in text
    assert "✖ untracked" in text
    flat = " ".join(text.split())  # a table cell may wrap
    assert "0.235 [0.123, 0.346]" in flat and "0.057 [0.012, 0.099]" in flat
    assert "95 % interval" in text
    assert "magnified × 50" in text.replace("\n", " ")
    assert n_images == len(_states(doc))
    # Without the later fields: no warnings heading at all, and no crash on a bare document.
    # A schema-1 document (stored before these fields): no warnings, timing or intervals.
    fresh = qa.analysis.to_dict()
    bare = {k: v for k, v in fresh.items() if k not in ("warnings", "timing", "content_sha256")}
    later = ("vector_error_mm", "vector_error_ci95_mm", "angle_error_deg", "angle_error_ci95_deg")
    bare["evaluation"]["poses"] = [
        {k: v for k, v in q.items() if k not in later} for q in bare["evaluation"]["poses"]
    ]
    text, _ = _read(pdf_bytes(bare))
    assert "Warnings" not in text and "Not reviewed" in text and "95 % interval" not in text


def test_cli_analyze_pdf(qa: TrackingQA, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    d = tmp_path / "sim"
    simulate_recording(d, seed=3)
    capsys.readouterr()
    pdf = tmp_path / "out.pdf"
    rc = main(["analyze", str(d / "poses.csv"), str(d / "frames.csv"), "--json",
               "--pdf", str(pdf), "--device", "Polaris 7", "--serial", "P9-77"])  # fmt: skip
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    text, n_images = _read(pdf)
    assert "Polaris 7" in text and "P9-77" in text
    assert document_sha256(doc) in text
    assert n_images == len(_states(doc))
    rc = main(["analyze", str(d / "poses.csv"), str(d / "frames.csv"),
               "--pdf", str(tmp_path / "no" / "such" / "dir.pdf")])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "cannot write" in err.strip().splitlines()[-1]


def test_the_facade_imports_no_report_library_until_a_report_is_drawn() -> None:
    code = (
        "import sys, app.qa; "
        "bad = sorted(m for m in ('reportlab', 'matplotlib', 'app.reports') if m in sys.modules); "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
