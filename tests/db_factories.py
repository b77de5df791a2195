"""Small builders for storage and job tests: catalogue rows and result documents."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from app.core.vocab import AXES
from app.storage.models import Device, Phantom

SRS_SNAPSHOT: dict[str, Any] = {
    "name": "srs",
    "version": 1,
    "translation_tolerance_mm": 0.5,
    "translation_action_mm": 1.0,
    "rotation_tolerance_deg": 0.25,
    "rotation_action_deg": 0.5,
}


def add_device(s: Session, name: str = "Polaris room 3", **kw: Any) -> Device:
    dev = Device(name=name, kind=kw.pop("kind", "ir"), **kw)
    s.add(dev)
    s.flush()
    return dev


def add_phantom(s: Session, name: str = "hexapod", port_url: str = "sim://", **kw: Any) -> Phantom:
    ph = Phantom(name=name, port_url=port_url, **kw)
    s.add(ph)
    s.flush()
    return ph


def six(values: list[float]) -> dict[str, float]:
    return dict(zip(AXES, values, strict=True))


def fake_document(
    max_rmse: list[float],
    status: str = "ok",
    profile: dict[str, Any] | None = None,
    lr5_si_mm: float = 0.1,
) -> dict[str, Any]:
    """A result document of the documented shape, with chosen numbers."""
    profile = profile or SRS_SNAPSHOT
    poses = [
        {
            "pose_id": "E-iso-none",
            "phase": "evaluation",
            "position": "iso",
            "angular_state": "none",
            "group": "iso",
            "rmse": six(max_rmse),
            "error": six([v / 2 for v in max_rmse]),
            "n_frames": 120,
            "tracked": True,
            "judged": True,
            "status": status,
        },
        {
            "pose_id": "E-lr+5-none",
            "phase": "evaluation",
            "position": "lr+5",
            "angular_state": "none",
            "group": "lr5",
            "rmse": six([0.05, lr5_si_mm, 0.05, 0.01, 0.01, 0.01]),
            "error": six([0.0] * 6),
            "n_frames": 118,
            "tracked": True,
            "judged": True,
            "status": "ok",
        },
        {
            "pose_id": "E-lr+10-pitch5",
            "phase": "evaluation",
            "position": "lr+10",
            "angular_state": "pitch5",
            "group": "lr10",
            "rmse": {a: None for a in AXES},
            "error": {a: None for a in AXES},
            "n_frames": 0,
            "tracked": False,
            "judged": False,
            "status": None,
        },
    ]
    return {
        "schema": "trackqa.result/1",
        "software_version": "0.1.0",
        "reference": "intended",
        "calibration": {"method": "joint", "lever_arm_mm": 80.0, "condition_number": 3.0},
        "evaluation": {
            "poses": poses,
            "max_rmse": six(max_rmse),
            "table_i": [
                {"group": "iso", "label": "(0,0,0)", "rmse": six(max_rmse), "n_poses": 1},
                {
                    "group": "lr5",
                    "label": "(±5,0,0)",
                    "rmse": six([0.05, lr5_si_mm, 0.05, 0.01, 0.01, 0.01]),
                    "n_poses": 1,
                },
            ],
            "untracked": ["E-lr+10-pitch5"],
        },
        "verdict": {
            "profile": profile["name"],
            "profile_version": profile["version"],
            "status": status,
            "reasons": [],
            "n_judged": 2,
            "n_not_judged": 1,
        },
        "profile": profile,
        "protocol": {"name": "daily-quick", "version": 1},
        "time_offset_s": 0.0,
    }
