"""Tolerance profiles and the verdict (method notes, section 4).

A profile is data: limits, the workspace it judges, and where the numbers come from. A
result carries a snapshot of the profile it was judged with (``to_dict``), so editing a
profile later never rewrites history.

Statuses follow QATrack+: ``ok`` inside the tolerance, ``tolerance`` outside it but inside
the action level, ``action`` beyond the action level. A pose inside the judged workspace
that lost tracking is ``action``. Poses outside the workspace are reported, not judged.

With ``metric="accuracy"`` (the built-in profiles from version 2) accuracy and precision
are judged separately: the mean error per axis, the 3D length of the translation error
and the angle of the rotation error against their limits, each with its 95 % confidence
interval (a pose whose interval straddles a limit is ``borderline`` in its reason), and
the per-frame SD against the precision limits. Lost tracking (too few valid frames or a
sustained gap) is ``action``; dropout (availability below ``min_availability``) is
``tolerance``. The older metrics ``rmse`` and ``abs_error`` compare one number per axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from app.core.jsonsafe import check_fields
from app.core.transforms import AXES, ROTATION_AXES, TRANSLATION_AXES
from app.core.vocab import VerdictStatus

#: Verdicts from best to worst.
STATUSES: tuple[VerdictStatus, ...] = tuple(VerdictStatus)
METRICS: tuple[str, ...] = ("rmse", "abs_error", "accuracy")
_EPS = 1e-9
Z95 = 1.959963984540054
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


def worst(statuses: list[str]) -> VerdictStatus:
    return VerdictStatus(max(statuses, key=STATUSES.index)) if statuses else VerdictStatus.OK


def fmt_vs(value: float, limit: float) -> str:
    """``value`` with enough decimals to show on which side of ``limit`` it lies
    (``0.502`` against 0.5, not ``0.50``); plain Python numbers, never numpy reprs."""
    v, lim = float(value), float(limit)
    for d in range(2, 7):
        if round(v, d) != round(lim, d) or d == 6:
            return f"{v:.{d}f}"
    return f"{v:.6f}"  # pragma: no cover


_OPTIONAL_LIMITS: tuple[tuple[str, str, str], ...] = (
    ("translation_vector_tolerance_mm", "translation_vector_action_mm", "mm"),
    ("rotation_angle_tolerance_deg", "rotation_angle_action_deg", "deg"),
    ("precision_translation_tolerance_mm", "precision_translation_action_mm", "mm"),
    ("precision_rotation_tolerance_deg", "precision_rotation_action_deg", "deg"),
)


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
    translation_vector_tolerance_mm: float | None = None
    translation_vector_action_mm: float | None = None
    rotation_angle_tolerance_deg: float | None = None
    rotation_angle_action_deg: float | None = None
    precision_translation_tolerance_mm: float | None = None
    precision_translation_action_mm: float | None = None
    precision_rotation_tolerance_deg: float | None = None
    precision_rotation_action_deg: float | None = None
    #: Lost tracking: fewer valid frames than this, or a gap longer than this share of
    #: the dwell (None: gaps are not judged).
    min_frames: int = 3
    max_gap_fraction: float | None = 0.5
    #: Dropout: availability (valid / expected frames) below this is ``tolerance``.
    min_availability: float | None = None
    #: Refuse when the calibration's own 95 % uncertainty at a judged pose exceeds this
    #: share of the tolerance (None: not checked).
    max_calibration_uncertainty_fraction: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ToleranceError("profile 'name' must be a non-empty string")
        if isinstance(self.version, bool) or not isinstance(self.version, int) or self.version < 1:
            raise ToleranceError("profile 'version' must be a positive integer")
        for tol, act, unit in (
            ("translation_tolerance_mm", "translation_action_mm", "mm"),
            ("rotation_tolerance_deg", "rotation_action_deg", "deg"),
        ):
            self._check_limit_pair(tol, act, unit)
        for k in ("workspace_translation_mm", "workspace_rotation_deg"):
            v = self._number_or_none(k)
            if v is not None and v < 0:
                raise ToleranceError(f"profile {self.name!r}: {k} must not be negative")
        for tol, act, unit in _OPTIONAL_LIMITS:
            if (getattr(self, tol) is None) != (getattr(self, act) is None):
                raise ToleranceError(
                    f"profile {self.name!r}: give both {tol} and {act}, or neither"
                )
            if getattr(self, tol) is not None:
                self._check_limit_pair(tol, act, unit)
        if (
            isinstance(self.min_frames, bool)
            or not isinstance(self.min_frames, int)
            or not 1 <= self.min_frames <= 100_000
        ):
            raise ToleranceError(f"profile {self.name!r}: min_frames must be an integer ≥ 1")
        for k, hi in (
            ("max_gap_fraction", 1.0),
            ("min_availability", 1.0),
            ("max_calibration_uncertainty_fraction", 10.0),
        ):
            v = self._number_or_none(k)
            if v is not None and not 0 < v <= hi:
                raise ToleranceError(f"profile {self.name!r}: {k} must be in (0, {hi:g}]")
        if self.metric not in METRICS:
            raise ToleranceError(
                f"profile {self.name!r}: metric must be one of {', '.join(METRICS)}"
            )

    def _check_limit_pair(self, tol: str, act: str, unit: str) -> None:
        """Both limits finite and positive, and the action level not below the tolerance."""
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

    def _number_or_none(self, k: str) -> float | None:
        v = getattr(self, k)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ToleranceError(f"profile {self.name!r}: {k} must be a number or null")
        return float(v)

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
            return VerdictStatus.ACTION
        if value > tol:
            return VerdictStatus.TOLERANCE
        return VerdictStatus.OK

    def judge_pose(
        self, pose_id: str, tracked: bool, values: dict[str, float | None], note: str = ""
    ) -> tuple[str, list[dict[str, Any]]]:
        """Status of one judged pose and the reasons (one per axis out of tolerance), for
        the one-number-per-axis metrics (``rmse``, ``abs_error``)."""
        if not tracked:
            return VerdictStatus.ACTION, [_lost(pose_id, note)]
        reasons: list[dict[str, Any]] = []
        statuses = []
        what = "RMSE" if self.metric == "rmse" else "|error|"
        for axis in AXES:
            v = values.get(axis)
            if v is None or not math.isfinite(v):
                continue
            tol, act = self.limits(axis)
            lvl, r = _check(pose_id, axis, f"{_AXIS_LABEL[axis]} {what}", abs(v), tol, act, None)
            statuses.append(lvl)
            if r is not None:
                reasons.append(r)
        return worst(statuses), reasons

    def judge_accuracy(self, pose_id: str, q: dict[str, Any]) -> tuple[str, list[dict[str, Any]]]:
        """Status and reasons of one tracked, judged pose under ``metric="accuracy"``.

        ``q`` holds ``error`` and ``u_error`` (six each), ``sd`` (six), ``vector_mm``,
        ``u_vector_mm``, ``angle_deg``, ``u_angle_deg`` and ``availability``.
        """
        checks: list[tuple[str, str, float, float, float, float | None]] = []
        for k, axis in enumerate(AXES):
            tol, act = self.limits(axis)
            e, u = q["error"][k], q["u_error"][k]
            checks.append((axis, f"{_AXIS_LABEL[axis]} mean error", abs(e), tol, act, u))
        if self.translation_vector_tolerance_mm is not None:
            checks.append(
                (
                    "vector_mm",
                    "3D translation error",
                    q["vector_mm"],
                    self.translation_vector_tolerance_mm,
                    float(self.translation_vector_action_mm or 0),
                    q["u_vector_mm"],
                )
            )
        if self.rotation_angle_tolerance_deg is not None:
            checks.append(
                (
                    "angle_deg",
                    "rotation error angle",
                    q["angle_deg"],
                    self.rotation_angle_tolerance_deg,
                    float(self.rotation_angle_action_deg or 0),
                    q["u_angle_deg"],
                )
            )
        for k, axis in enumerate(AXES):
            lim = (
                (self.precision_translation_tolerance_mm, self.precision_translation_action_mm)
                if axis in TRANSLATION_AXES
                else (self.precision_rotation_tolerance_deg, self.precision_rotation_action_deg)
            )
            if lim[0] is None or lim[1] is None:
                continue
            checks.append(
                (
                    f"sd_{axis}",
                    f"{_AXIS_LABEL[axis]} precision (SD)",
                    q["sd"][k],
                    lim[0],
                    lim[1],
                    None,
                )
            )
        statuses: list[str] = []
        reasons: list[dict[str, Any]] = []
        for name, what, v, tol, act, u in checks:
            if v is None or not math.isfinite(v):
                continue
            lvl, r = _check(pose_id, name, what, v, tol, act, u)
            statuses.append(lvl)
            if r is not None:
                reasons.append(r)
        a = q.get("availability")
        if self.min_availability is not None and a is not None and a < self.min_availability:
            statuses.append(VerdictStatus.TOLERANCE)
            reasons.append(
                {
                    "pose_id": pose_id,
                    "axis": None,
                    "kind": "dropout",
                    "value": float(a),
                    "limit": self.min_availability,
                    "level": VerdictStatus.TOLERANCE,
                    "borderline": False,
                    "message": (
                        f"{pose_id}: dropout: availability {fmt_vs(a, self.min_availability)} "
                        f"({q.get('n_frames')} of {q.get('n_expected')} expected frames) < "
                        f"{self.min_availability:g}"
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
            **{k: getattr(self, k) for k in _V2_FIELDS},
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ToleranceProfile:
        check_fields(data, cls.__dataclass_fields__, "tolerance profile", ToleranceError)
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


def _unit(axis: str) -> str:
    if axis in TRANSLATION_AXES or axis.endswith("_mm"):
        return " mm"
    return "°"


def _lost(pose_id: str, note: str) -> dict[str, Any]:
    return {
        "pose_id": pose_id,
        "axis": None,
        "kind": "lost_tracking",
        "value": None,
        "limit": None,
        "level": VerdictStatus.ACTION,
        "borderline": False,
        "message": f"{pose_id}: lost tracking{note} inside the judged workspace",
    }


def _check(
    pose_id: str, axis: str, what: str, v: float, tol: float, act: float, u: float | None
) -> tuple[str, dict[str, Any] | None]:
    """Level of ``v`` against (tol, act) and, unless plainly ok, its reason. With a
    standard uncertainty ``u`` the reason gives the 95 % interval and says ``borderline``
    when the interval straddles the limit that decided (or, for ``ok``, the tolerance)."""
    v = float(v)
    lvl = (
        VerdictStatus.ACTION
        if v > act + _EPS
        else VerdictStatus.TOLERANCE
        if v > tol + _EPS
        else VerdictStatus.OK
    )
    limit = act if lvl == VerdictStatus.ACTION else tol
    unit = _unit(axis)
    lo = hi = None
    borderline = False
    if u is not None and math.isfinite(u):
        lo, hi = max(v - Z95 * float(u), 0.0), v + Z95 * float(u)
        near = [x for x in (tol, act) if lo <= x <= hi]
        borderline = bool(near)
        if borderline and lvl != VerdictStatus.OK:
            limit = min(near, key=lambda x: abs(x - v))
    if lvl == VerdictStatus.OK and not borderline:
        return lvl, None
    level_word = {"ok": "inside", "tolerance": ">", "action": ">"}[lvl]
    if lvl == VerdictStatus.OK:
        text = f"{what} {fmt_vs(v, limit)}{unit} ≤ {limit:g}{unit} tolerance"
    else:
        name = "tolerance" if limit == tol else "action level"
        text = f"{what} {fmt_vs(v, limit)}{unit} {level_word} {limit:g}{unit} {name}"
    if lo is not None and hi is not None:
        ci = f"95% CI {fmt_vs(lo, limit)}–{fmt_vs(hi, limit)}{unit}"
        text += f" (borderline: {ci} straddles {limit:g}{unit})" if borderline else f" ({ci})"
    return lvl, {
        "pose_id": pose_id,
        "axis": axis,
        "kind": "precision" if axis.startswith("sd_") else "accuracy",
        "value": v,
        "limit": limit,
        "level": lvl,
        "borderline": borderline,
        "ci95": None if lo is None else [lo, hi],
        "message": f"{pose_id}: {text}",
    }


_V2_FIELDS: tuple[str, ...] = (
    *(k for pair in _OPTIONAL_LIMITS for k in pair[:2]),
    "min_frames",
    "max_gap_fraction",
    "min_availability",
    "max_calibration_uncertainty_fraction",
)

#: The built-in limits, one row per profile: accuracy (per axis, and the 3D length and the
#: rotation angle from version 2), precision (per-frame SD, version 2) and the workspace.
_BUILTIN_LIMITS: dict[str, dict[str, float | None]] = {
    "srs": {
        "tolerance_mm": 0.5,
        "action_mm": 1.0,
        "tolerance_deg": 0.25,
        "action_deg": 0.5,
        "precision_tolerance_mm": 0.75,
        "precision_action_mm": 1.0,
        "precision_tolerance_deg": 0.375,
        "precision_action_deg": 0.5,
        "workspace_mm": 5.0,
        "workspace_deg": 1.0,
    },
    "conventional": {
        "tolerance_mm": 1.0,
        "action_mm": 2.0,
        "tolerance_deg": 0.5,
        "action_deg": 1.0,
        "precision_tolerance_mm": 1.5,
        "precision_action_mm": 2.0,
        "precision_tolerance_deg": 0.75,
        "precision_action_deg": 1.0,
        "workspace_mm": None,
        "workspace_deg": None,
    },
}


def _builtin(name: str, version: int, description: str, basis: str = "") -> ToleranceProfile:
    """Built-in profile ``name`` as ``version`` defined it: version 1 compares per-axis RMSE
    only; version 2 judges accuracy and precision (``metric="accuracy"``)."""
    lim = _BUILTIN_LIMITS[name]
    common: dict[str, Any] = {
        "name": name,
        "version": version,
        "translation_tolerance_mm": lim["tolerance_mm"],
        "translation_action_mm": lim["action_mm"],
        "rotation_tolerance_deg": lim["tolerance_deg"],
        "rotation_action_deg": lim["action_deg"],
        "workspace_translation_mm": lim["workspace_mm"],
        "workspace_rotation_deg": lim["workspace_deg"],
        "description": description,
        "basis": basis,
    }
    if version == 1:
        return ToleranceProfile(**common, metric="rmse")
    return ToleranceProfile(
        **common,
        metric="accuracy",
        translation_vector_tolerance_mm=lim["tolerance_mm"],
        translation_vector_action_mm=lim["action_mm"],
        rotation_angle_tolerance_deg=lim["tolerance_deg"],
        rotation_angle_action_deg=lim["action_deg"],
        precision_translation_tolerance_mm=lim["precision_tolerance_mm"],
        precision_translation_action_mm=lim["precision_action_mm"],
        precision_rotation_tolerance_deg=lim["precision_tolerance_deg"],
        precision_rotation_action_deg=lim["precision_action_deg"],
        min_frames=3,
        max_gap_fraction=0.5,
        min_availability=0.5,
        max_calibration_uncertainty_fraction=0.5,
    )


SRS = _builtin(
    "srs",
    2,
    "Stereotactic radiosurgery: judges the seed's SRS subset, poses within 5 mm and 1°. "
    "Accuracy (mean error per axis, 3D length, rotation angle) and precision (per-frame "
    "SD) are judged separately.",
    "TG-42: 1-2 mm SRS end to end, so the camera must stay sub-mm (seed, Sec. 4); the "
    "millimetre is a distance in space, hence the 3D limit beside the per-axis ones. "
    "MPPG 9.a: SRS positioning 1 mm, couch 1 mm / 0.5°. TG-142: SRS 1 mm, couch 0.5°. "
    "Precision: a single frame's ±2 SD band within 1.5 mm (tolerance) or 2 mm (action).",
)
CONVENTIONAL = _builtin(
    "conventional",
    2,
    "Conventional fractionation: judges every evaluation pose.",
    "TG-142 daily localisation 2 mm for non-SRS; couch 2 mm / 1°. Precision: a single "
    "frame's ±2 SD band within 3 mm (tolerance) or 4 mm (action).",
)

BUILTIN_PROFILES: dict[str, ToleranceProfile] = {p.name: p for p in (SRS, CONVENTIONAL)}

#: The built-in profiles as version 1 defined them (per-axis RMSE, lost tracking below a
#: valid fraction of 0.8): results judged with them keep their snapshot; these are for
#: comparison and tests.
SRS_V1 = _builtin("srs", 1, "Stereotactic radiosurgery (version 1: per-axis RMSE).")
CONVENTIONAL_V1 = _builtin(
    "conventional", 1, "Conventional fractionation (version 1: per-axis RMSE)."
)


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
    *,
    evaluation: Any = None,
) -> Verdict:
    """Judge evaluation poses: ``rmse`` and ``mean_error`` are (n, 6) in AXES order.

    ``metric="accuracy"`` needs the :class:`~app.core.evaluation.Evaluation` itself
    (uncertainties, SDs, lengths, availability) as ``evaluation``.
    """
    P = np.asarray(intended, dtype=float).reshape(-1, 6)
    tr = np.asarray(tracked, dtype=bool)
    if profile.metric == "accuracy" and evaluation is None:
        raise ToleranceError("metric 'accuracy' needs the evaluation (uncertainties, SDs)")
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
        if profile.metric == "accuracy":
            ev = evaluation
            if not tr[i]:
                why = ev.lost_reason[i] if ev.lost_reason else None
                s, r = str(VerdictStatus.ACTION), [_lost(pid, f" ({why})" if why else "")]
            else:
                s, r = profile.judge_accuracy(
                    pid,
                    {
                        "error": ev.error[i],
                        "u_error": ev.u_error[i],
                        "sd": ev.sd[i],
                        "vector_mm": float(ev.vector_error_mm[i]),
                        "u_vector_mm": float(ev.u_vector_mm[i]),
                        "angle_deg": float(ev.angle_error_deg[i]),
                        "u_angle_deg": float(ev.u_angle_deg[i]),
                        "availability": float(ev.availability[i]),
                        "n_frames": int(ev.n_frames[i]),
                        "n_expected": int(ev.n_expected[i]),
                    },
                )
        else:
            values: dict[str, float | None] = {
                a: (None if not tr[i] else float(metric[i, k])) for k, a in enumerate(AXES)
            }
            note = "" if vf is None else f" (valid fraction {vf[i]:.2f})"
            s, r = profile.judge_pose(pid, bool(tr[i]), values, note)
        status.append(s)
        reasons.extend(r)
    overall = worst([s for s in status if s is not None])
    if not any(judged):
        overall = VerdictStatus.ACTION
        reasons.append(
            {
                "pose_id": None,
                "axis": None,
                "kind": "nothing_judged",
                "value": None,
                "limit": None,
                "level": VerdictStatus.ACTION,
                "borderline": False,
                "message": (
                    f"no evaluation pose lies inside the {profile.name!r} profile's workspace, "
                    "so nothing could be judged"
                ),
            }
        )
    return Verdict(profile, overall, reasons, status, judged)


#: Every built-in profile version, newest last per name: stored sessions judged with an
#: older version resolve to it.
BUILTIN_PROFILE_VERSIONS: tuple[ToleranceProfile, ...] = (
    SRS_V1,
    CONVENTIONAL_V1,
    SRS,
    CONVENTIONAL,
)
