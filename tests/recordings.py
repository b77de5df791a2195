"""Simulated recordings on disk, written by the CLI as a user would (``trackqa simulate``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from app.cli import main

#: Two evaluation poses and a short dwell: a whole session on a sped-up simulated phantom
#: takes a few seconds.
TWO_POSES: dict[str, Any] = {
    "name": "two-poses",
    "dwell_s": 0.3,
    "settle_margin_s": 0.0,
    "poses": [
        {"pose_id": "A", "phase": "evaluation", "lr_mm": 2.0},
        {"pose_id": "B", "phase": "evaluation", "yaw_deg": 1.0},
    ],
}


def simulate_recording(
    out: Path, seed: int, protocol: str = "daily-quick", tracker: str = "polaris-like"
) -> Path:
    """``poses.csv``, ``frames.csv`` and ``truth.json`` of one simulated session in ``out``."""
    args = ["simulate", "--tracker", tracker, "--protocol", protocol, "--seed", str(seed)]
    assert main([*args, "--out", str(out)]) == 0
    return out
