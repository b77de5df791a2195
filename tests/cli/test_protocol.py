"""``trackqa protocol predict`` through the real entry point and as a process."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from app.cli import main
from app.core.design import predict_protocol
from app.core.protocols import get_protocol


def test_predict_prints_parameters_poses_and_time(capsys) -> None:
    assert main(["protocol", "predict", "paper-2016", "--tracker", "hd-surface-like"]) == 0
    out = capsys.readouterr().out
    for what in ("R_HA", "delta_HN", "E-lr+10-yaw5", "worst", "session time"):
        assert what in out
    want = predict_protocol(get_protocol("paper-2016"), "hd-surface-like")
    assert f"delta_HN  {want.calibration['delta_HN_mm']:.3g} mm" in out


def test_predict_json_of_a_protocol_file(tmp_path: Path) -> None:
    spec = get_protocol("daily-quick").to_dict() | {"name": "mine"}
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(spec))
    run = subprocess.run(
        [str(Path(sys.executable).with_name("trackqa")), "protocol", "predict", str(path), "--json",
         "--tracker", "polaris-like", "--no-phantom-error"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    doc = json.loads(run.stdout)
    assert doc["protocol"]["name"] == "mine" and doc["phantom_error"]["sd_mm"] == 0.0
    assert len(doc["evaluation"]["poses"]) == 10
    assert doc["calibration"]["delta_HN_mm"] > 0 and doc["time_s"]["total"] > 0


def test_predict_refuses_bad_input(tmp_path: Path, capsys) -> None:
    assert main(["protocol", "predict", "no-such-protocol"]) == 2
    assert "unknown protocol 'no-such-protocol'" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "x", "poses": [{"pose_id": "a", "phase": "nope"}]}))
    assert main(["protocol", "predict", str(bad)]) == 2
    assert "unknown phase 'nope'" in capsys.readouterr().err
    assert main(["protocol", "predict", "paper-2016", "--profile", "nope"]) == 2
    assert "unknown profile 'nope'" in capsys.readouterr().err
