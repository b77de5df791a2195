"""Tolerance profiles and the verdict (method notes, section 4).

A profile is data: limits, the workspace it judges, and where the numbers come from. A
result carries a snapshot of the profile it was judged with (``to_dict``), so editing a
profile later never rewrites history.

Statuses follow QATrack+: ``ok`` inside the tolerance, ``tolerance`` outside it but inside
the action level, ``action`` beyond the action level. A pose inside the judged workspace
that lost tracking is ``action``. Poses outside the workspace are reported, not judged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from app.core.transforms import AXES, ROTATION_AXES, TRANSLATION_AXES

STATUSES: tuple[str, ...] = ("ok", "tolerance", "action")
METRICS: tuple[str, ...] = ("rmse", "abs_error")
_EPS = 1e-9
_AXIS_LABEL = {
    "lr_mm": "LR",
    "si_mm": "SI",
    "ap_mm": "AP",
    "pitch_deg": "pitch",
    "roll_deg": "roll",
    "yaw_deg": "yaw",
}


class ToleranceError(ValueError):
    """A tolerance profile that cannot be used."""


def worst(statuses: list[str]) -> str:
    return max(statuses, key=STATUSES.index) if statuses else "ok"


@dataclass(frozen=True)
class ToleranceProfile:
    """Limits per axis group, and the workspace they apply to.

    ``workspace_translation_mm`` bounds ``max(|lr|, |si|, |ap|)`` of the intended pose and
    ``workspace_rotation_deg`` bounds ``max(|pitch|, |roll|, |yaw|)``; ``None`` means
    unbounded. ``metric`` is what is compared with the limits: the per-pose ``rmse``
    (the seed's measure) or the absolute mean error ``abs_error``.
    """

    name: str
    version: int
    translation_tolerance_mm: float
    translation_action_mm: float
    rotation_tolerance_deg: float
    rotation_action_deg: float
    workspace_translation_mm: float | None
    workspace_rotation_deg: float | None
    metric: str = "rmse"
    description: str = ""
    basis: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ToleranceError("profile 'name' must be a non-empty string")
        if isinstance(self.version, bool) or not isinstance(self.version, int) or self.version < 1:
            raise ToleranceError("profile 'version' must be a positive integer")
        for tol, act, unit in (
            ("translation_tolerance_mm", "translation_action_mm", "mm"),
            ("rotation_tolerance_deg", "rotation_action_deg", "deg"),
        ):
            t, a = getattr(self, tol), getattr(self, act)
            for k, v in ((tol, t), (act, a)):
                if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                    raise ToleranceError(f"profile {self.name!r}: {k} must be a finite number")
                if v <= 0:
                    raise ToleranceError(f"profile {self.name!r}: {k} must be positive")
            if a < t:
                raise ToleranceError(
                    f"profile {self.name!r}: {act} ({a:g} {unit}) is below {tol} ({t:g} {unit})"
                )
        for k in ("workspace_translation_mm", "workspace_rotation_deg"):
            v = getattr(self, k)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ToleranceError(f"profile {self.name!r}: {k} must be a number or null")
            if v < 0:
                raise ToleranceError(f"profile {self.name!r}: {k} must not be negative")
        if self.metric not in METRICS:
            raise ToleranceError(
                f"profile {self.name!r}: metric must be one of {', '.join(METRICS)}"
            )

    # ------------------------------------------------------------------ judging

    def in_workspace(self, intended6: ArrayLike) -> bool:
        v = np.asarray(intended6, dtype=float).reshape(6)
        if (
            self.workspace_translation_mm is not None
            and np.max(np.abs(v[:3])) > self.workspace_translation_mm + _EPS
        ):
            return False
        return not (
            self.workspace_rotation_deg is not None
            and np.max(np.abs(v[3:])) > self.workspace_rotation_deg + _EPS
        )

    def limits(self, axis: str) -> tuple[float, float]:
        if axis in TRANSLATION_AXES:
            return self.translation_tolerance_mm, self.translation_action_mm
        if axis in ROTATION_AXES:
            return self.rotation_tolerance_deg, self.rotation_action_deg
        raise KeyError(axis)

    def level(self, axis: str, value: float) -> str:
        tol, act = self.limits(axis)
        if value > act:
            return "action"
        if value > tol:
            return "tolerance"
        return "ok"

    def judge_pose(
        self, pose_id: str, tracked: bool, values: dict[str, float | None], note: str = ""
    ) -> tuple[str, list[dict[str, Any]]]:
        """Status of one judged pose and the reasons (one per axis out of tolerance)."""
        if not tracked:
            return "action", [
                {
                    "pose_id": pose_id,
                    "axis": None,
                    "value": None,
                    "limit": None,
                    "level": "action",
                    "message": f"{pose_id}: lost tracking{note} inside the judged workspace",
                }
            ]
        reasons: list[dict[str, Any]] = []
        statuses = []
        for axis in AXES:
            v = values.get(axis)
            if v is None or not math.isfinite(v):
                continue
            lvl = self.level(axis, abs(v))
            statuses.append(lvl)
            if lvl == "ok":
                continue
            tol, act = self.limits(axis)
            limit = act if lvl == "action" else tol
            unit = "mm" if axis in TRANSLATION_AXES else "°"
            sp = " " if unit == "mm" else ""
            what = "RMSE" if self.metric == "rmse" else "|error|"
            reasons.append(
                {
                    "pose_id": pose_id,
                    "axis": axis,
                    "value": abs(float(v)),
                    "limit": limit,
                    "level": lvl,
                    "message": (
                        f"{pose_id}: {_AXIS_LABEL[axis]} {what} {abs(v):.2f}{sp}{unit} > "
                        f"{limit:g}{sp}{unit} {lvl if lvl == 'tolerance' else 'action level'}"
                    ),
                }
            )
        return worst(statuses), reasons

    # ------------------------------------------------------------------ data

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "version": self.version,
            "translation_tolerance_mm": self.translation_tolerance_mm,
            "translation_action_mm": self.translation_action_mm,
            "rotation_tolerance_deg": self.rotation_tolerance_deg,
            "rotation_action_deg": self.rotation_action_deg,
            "workspace_translation_mm": self.workspace_translation_mm,
            "workspace_rotation_deg": self.workspace_rotation_deg,
            "metric": self.metric,
            "description": self.description,
            "basis": self.basis,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ToleranceProfile:
        if not isinstance(data, dict):
            raise ToleranceError("a tolerance profile must be an object")
        fields = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - fields)
        if unknown:
            raise ToleranceError(f"tolerance profile: unknown field {unknown[0]!r}")
        required = [
            "name",
            "translation_tolerance_mm",
            "translation_action_mm",
            "rotation_tolerance_deg",
            "rotation_action_deg",
        ]
        missing = [k for k in required if k not in data]
        if missing:
            raise ToleranceError(f"tolerance profile: missing field {missing[0]!r}")
        kw = dict(data)
        kw.setdefault("version", 1)
        kw.setdefault("workspace_translation_mm", None)
        kw.setdefault("workspace_rotation_deg", None)
        for k in ("description", "basis"):
            if k in kw and not isinstance(kw[k], str):
                raise ToleranceError(f"tolerance profile: {k} must be a string")
        return cls(**kw)


SRS = ToleranceProfile(
    name="srs",
    version=1,
    translation_tolerance_mm=0.5,
    translation_action_mm=1.0,
    rotation_tolerance_deg=0.25,
    rotation_action_deg=0.5,
    workspace_translation_mm=5.0,
    workspace_rotation_deg=1.0,
    description=(
        "Stereotactic radiosurgery: judges the seed's SRS subset, poses within 5 mm and 1°."
    ),
    basis=(
        "TG-42: 1-2 mm SRS end to end, so the camera must stay sub-mm (seed, Sec. 4). "
        "MPPG 9.a: SRS positioning 1 mm, couch 1 mm / 0.5°. TG-142: SRS 1 mm, couch 0.5°."
    ),
)

CONVENTIONAL = ToleranceProfile(
    name="conventional",
    version=1,
    translation_tolerance_mm=1.0,
    translation_action_mm=2.0,
    rotation_tolerance_deg=0.5,
    rotation_action_deg=1.0,
    workspace_translation_mm=None,
    workspace_rotation_deg=None,
    description="Conventional fractionation: judges every evaluation pose.",
    basis="TG-142 daily localisation 2 mm for non-SRS; couch 2 mm / 1°.",
)

BUILTIN_PROFILES: dict[str, ToleranceProfile] = {p.name: p for p in (SRS, CONVENTIONAL)}


def get_profile(profile: str | ToleranceProfile | dict[str, Any]) -> ToleranceProfile:
    if isinstance(profile, ToleranceProfile):
        return profile
    if isinstance(profile, dict):
        return ToleranceProfile.from_dict(profile)
    try:
        return BUILTIN_PROFILES[profile]
    except KeyError:
        raise ToleranceError(
            f"unknown tolerance profile {profile!r}; built in: {', '.join(BUILTIN_PROFILES)}"
        ) from None


@dataclass(frozen=True)
class Verdict:
    """The overall status, the reasons that drove it, and each pose's own status."""

    profile: ToleranceProfile
    status: str
    reasons: list[dict[str, Any]]
    pose_status: list[str | None]  # None where the pose was not judged
    judged: list[bool]

    @property
    def n_judged(self) -> int:
        return int(sum(self.judged))

    def to_dict(self) -> dict[str, Any]:
        return {
            "profile": self.profile.name,
            "profile_version": self.profile.version,
            "status": self.status,
            "reasons": self.reasons,
            "n_judged": self.n_judged,
            "n_not_judged": len(self.judged) - self.n_judged,
        }


def judge(
    profile: ToleranceProfile,
    pose_ids: list[str] | tuple[str, ...],
    intended: ArrayLike,
    tracked: ArrayLike,
    rmse: ArrayLike,
    mean_error: ArrayLike,
    valid_fraction: ArrayLike | None = None,
) -> Verdict:
    """Judge evaluation poses: ``rmse`` and ``mean_error`` are (n, 6) in AXES order."""
    P = np.asarray(intended, dtype=float).reshape(-1, 6)
    tr = np.asarray(tracked, dtype=bool)
    metric = np.asarray(rmse if profile.metric == "rmse" else mean_error, dtype=float)
    vf = None if valid_fraction is None else np.asarray(valid_fraction, dtype=float)
    reasons: list[dict[str, Any]] = []
    status: list[str | None] = []
    judged: list[bool] = []
    for i, pid in enumerate(pose_ids):
        if not profile.in_workspace(P[i]):
            status.append(None)
            judged.append(False)
            continue
        judged.append(True)
        values = {a: (None if not tr[i] else float(metric[i, k])) for k, a in enumerate(AXES)}
        note = "" if vf is None else f" (valid fraction {vf[i]:.2f})"
        s, r = profile.judge_pose(pid, bool(tr[i]), values, note)
        status.append(s)
        reasons.extend(r)
    overall = worst([s for s in status if s is not None])
    if not any(judged):
        overall = "action"
        reasons.append(
            {
                "pose_id": None,
                "axis": None,
                "value": None,
                "limit": None,
                "level": "action",
                "message": (
                    f"no evaluation pose lies inside the {profile.name!r} profile's workspace, "
                    "so nothing could be judged"
                ),
            }
        )
    return Verdict(profile, overall, reasons, status, judged)
