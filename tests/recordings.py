"""Simulated recordings on disk, written by the CLI as a user would (``trackqa simulate``)."""

from __future__ import annotations

from pathlib import Path

from app.cli import main


def simulate_recording(
    out: Path, seed: int, protocol: str = "daily-quick", tracker: str = "polaris-like"
) -> Path:
    """``poses.csv``, ``frames.csv`` and ``truth.json`` of one simulated session in ``out``."""
    args = ["simulate", "--tracker", tracker, "--protocol", protocol, "--seed", str(seed)]
    assert main([*args, "--out", str(out)]) == 0
    return out
