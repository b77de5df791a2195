"""``TrackingQA``: calibrate, evaluate and judge one session (pylinac style).

```python
qa = TrackingQA(poses, frames, profile="srs", method="joint")
qa.analyze()
res = qa.results()
res.to_dict()       # the result document of docs/architecture.md
res.report_text()   # Table-I-style report and verdict
```

The raw ``poses`` and ``frames`` are never modified: a time offset produces a shifted copy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app import __version__
from app.core.calibration import (
    CAL_R,
    CAL_T,
    METHODS,
    Calibration,
    CalibrationError,
    calibrate,
    window_indices,
)
from app.core.data import FrameSet, PoseTable
from app.core.evaluation import DEFAULT_MIN_VALID_FRACTION, EVALUATION, Evaluation, evaluate
from app.core.tolerances import ToleranceError, ToleranceProfile, Verdict, get_profile, judge
from app.core.transforms import AXES, EULER_CONVENTION

SCHEMA = "trackqa.result/1"
REFERENCES: tuple[str, ...] = ("intended", "achieved")


class AnalysisError(ValueError):
    """Data that cannot be analysed. ``pose_index`` names the PoseTable row at fault, if any,
    so a caller holding the file can report ``FILE:ROW``."""

    def __init__(self, message: str, pose_index: int | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.pose_index = pose_index


@dataclass
class AnalysisResult:
    calibration: Calibration
    evaluation: Evaluation
    verdict: Verdict
    profile: ToleranceProfile
    reference: str
    time_offset_s: float
    protocol: dict[str, Any] | None

    def to_dict(self) -> dict[str, Any]:
        ev = self.evaluation
        return _clean(
            {
                "schema": SCHEMA,
                "software_version": __version__,
                "euler_convention": EULER_CONVENTION,
                "reference": self.reference,
                "calibration": self.calibration.to_dict(),
                "evaluation": {
                    "poses": ev.pose_dicts(self.verdict.pose_status, self.verdict.judged),
                    "max_rmse": {
                        a: (float(v) if np.isfinite(v) else None)
                        for a, v in zip(AXES, ev.max_rmse, strict=True)
                    },
                    "table_i": ev.table_i(),
                    "untracked": ev.untracked,
                    "min_valid_fraction": ev.min_valid_fraction,
                },
                "verdict": self.verdict.to_dict(),
                "profile": self.profile.to_dict(),
                "protocol": self.protocol,
                "time_offset_s": float(self.time_offset_s),
            }
        )

    def report_text(self) -> str:
        return _report(self)


def _clean(obj: Any) -> Any:
    """JSON-safe: NaN/inf become null, numpy scalars become Python numbers."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        f = float(obj)
        return f if math.isfinite(f) else None
    return obj


class TrackingQA:
    """Analyse one session: calibration, evaluation and verdict."""

    def __init__(
        self,
        poses: PoseTable,
        frames: FrameSet,
        profile: str | ToleranceProfile | dict[str, Any] = "srs",
        method: str = "joint",
        min_valid_fraction: float = DEFAULT_MIN_VALID_FRACTION,
        reference: str = "intended",
        frame_noise: Any = None,
        time_offset_s: float = 0.0,
    ) -> None:
        if method not in METHODS:
            raise AnalysisError(f"unknown method {method!r}; use one of {', '.join(METHODS)}")
        if reference not in REFERENCES:
            raise AnalysisError(
                f"unknown reference {reference!r}; use one of {', '.join(REFERENCES)}"
            )
        if not (0.0 <= float(min_valid_fraction) <= 1.0):
            raise AnalysisError(f"min_valid_fraction must be in [0, 1], got {min_valid_fraction}")
        if not math.isfinite(float(time_offset_s)):
            raise AnalysisError("time_offset_s must be finite")
        try:
            self.profile = get_profile(profile)
        except ToleranceError as exc:
            raise AnalysisError(str(exc)) from None
        self.poses = poses
        self.frames = frames
        self.method = method
        self.min_valid_fraction = float(min_valid_fraction)
        self.reference = reference
        self.frame_noise = frame_noise
        self.time_offset_s = float(time_offset_s)
        self._result: AnalysisResult | None = None

    def _reference_array(self) -> NDArray[np.float64]:
        if self.reference == "intended":
            return self.poses.intended
        ach = self.poses.achieved
        if ach is None:
            raise AnalysisError(
                "reference 'achieved' needs achieved poses, but the pose table has none"
            )
        bad = ~np.isfinite(ach).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise AnalysisError(
                f"pose {self.poses.pose_id[i]!r} has no achieved pose (reference 'achieved')",
                pose_index=i,
            )
        return ach

    def _check(self, frames: FrameSet) -> None:
        poses = self.poses
        if len(poses) == 0:
            raise AnalysisError("the session has no poses")
        if len(frames) == 0:
            raise AnalysisError("the session has no tracker frames")
        if not np.all(np.isfinite(frames.t_s)):
            k = int(np.flatnonzero(~np.isfinite(frames.t_s))[0])
            raise AnalysisError(f"frame {k}: time is not a finite number")
        if len(frames) > 1 and np.any(np.diff(frames.t_s) <= 0):
            k = int(np.flatnonzero(np.diff(frames.t_s) <= 0)[0]) + 1
            raise AnalysisError(f"frame {k}: frame times must strictly increase")
        v = frames.valid
        finite = np.isfinite(frames.position_mm).all(axis=1) & np.isfinite(frames.quat_wxyz).all(
            axis=1
        )
        norm = np.linalg.norm(np.where(np.isfinite(frames.quat_wxyz), frames.quat_wxyz, 0), axis=1)
        bad = v & (~finite | (np.abs(norm - 1.0) > 1e-3))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise AnalysisError(
                f"frame {k} (t = {frames.t_s[k]:g} s) is marked valid but holds NaN or a "
                "non-unit quaternion"
            )
        for phase in (CAL_T, CAL_R, EVALUATION):
            if not poses.mask(phase).any():
                raise AnalysisError(f"the session has no {phase} poses")
        lo, hi = window_indices(poses, frames)
        empty = np.flatnonzero(hi <= lo)
        if len(empty):
            i = int(empty[0])
            hint = ""
            if frames.t_s[-1] < poses.t_start_s[i] or frames.t_s[0] > poses.t_end_s[i]:
                hint = (
                    f"; frames span {frames.t_s[0]:g}–{frames.t_s[-1]:g} s: are the two files "
                    "on the same clock (see the time-offset option)?"
                )
            raise AnalysisError(
                f"pose {poses.pose_id[i]!r} has no frames in its dwell window "
                f"[{poses.t_start_s[i]:g}, {poses.t_end_s[i]:g}] s{hint}",
                pose_index=i,
            )

    def analyze(self) -> AnalysisResult:
        frames = self.frames.shifted(self.time_offset_s) if self.time_offset_s else self.frames
        self._check(frames)
        ref = self._reference_array()
        try:
            cal = calibrate(
                self.poses, frames, method=self.method, reference=ref, frame_noise=self.frame_noise
            )
        except CalibrationError as exc:
            raise AnalysisError(f"calibration failed: {exc}") from None
        ev = evaluate(
            self.poses, frames, cal, reference=ref, min_valid_fraction=self.min_valid_fraction
        )
        verdict = judge(
            self.profile, ev.pose_id, ev.intended, ev.tracked, ev.rmse, ev.error, ev.valid_fraction
        )
        proto = self.poses.extra.get("protocol")
        self._result = AnalysisResult(
            calibration=cal,
            evaluation=ev,
            verdict=verdict,
            profile=self.profile,
            reference=self.reference,
            time_offset_s=self.time_offset_s,
            protocol=dict(proto) if isinstance(proto, dict) else None,
        )
        return self._result

    def results(self) -> AnalysisResult:
        if self._result is None:
            self.analyze()
        assert self._result is not None
        return self._result

    def publish_pdf(
        self,
        path: Any,
        *,
        site: str = "",
        device: str = "",
        serial: str = "",
        phantom: str = "",
        operator: str = "",
        magnification: float = 20.0,
    ) -> None:
        """Write the session report (as ``GET /sessions/{id}/report.pdf``) to ``path``,
        a file name or a binary file object; pylinac's ``publish_pdf``.

        The rendering lives in :mod:`app.reports.pdf` (reportlab, matplotlib), imported
        here and only here, so the core itself still imports nothing but numpy and scipy.
        """
        from app.reports.pdf import ReportContext, write_pdf

        ctx = ReportContext(
            site=site,
            device=device,
            serial=serial,
            phantom=phantom,
            operator=operator,
            magnification=magnification,
        )
        write_pdf(path, self.results().to_dict(), ctx)


# ----------------------------------------------------------------------------- report

_HEAD = ("LR mm", "SI mm", "AP mm", "pitch°", "roll°", "yaw°")


def _fmt_row(label: str, values: dict[str, float | None], extra: str = "") -> str:
    cells = ["   —  " if values[a] is None else f"{values[a]:6.2f}" for a in AXES]
    return f"  {label:<12}" + " ".join(f"{c:>7}" for c in cells) + (f"  {extra}" if extra else "")


def _report(res: AnalysisResult) -> str:
    d = res.to_dict()
    cal, ev, vd = d["calibration"], d["evaluation"], d["verdict"]
    lines = [f"trackqa {d['software_version']} — 6DOF tracking QA"]
    if d["protocol"]:
        lines.append(f"protocol: {d['protocol']['name']} v{d['protocol']['version']}")
    lines.append(
        f"reference: {d['reference']} poses; time offset {d['time_offset_s']:+.3f} s; "
        f"rotations: {d['euler_convention'].split(':')[0]}"
    )
    lines.append("")
    r = cal["residuals"]
    u = cal["uncertainty"]
    lines.append(
        f"Calibration ({cal['method']}, {cal['n_poses'][CAL_T]} translation + "
        f"{cal['n_poses'][CAL_R]} rotation poses)"
    )
    lines.append(
        f"  lever arm |δ_HN| {cal['lever_arm_mm']:.2f} mm "
        f"(± {np.linalg.norm(u['delta_HN_mm']):.2f} mm), condition number "
        f"{cal['condition_number']:.2f}; R_HA ± {np.linalg.norm(u['R_HA_deg']):.3f}°"
    )
    lines.append(
        f"  residuals: translation RMS {r['translation_rms_mm']:.3f} mm "
        f"(max {r['translation_max_mm']:.3f}), rotation RMS {r['rotation_rms_deg']:.3f}° "
        f"(max {r['rotation_max_deg']:.3f})"
    )
    lines.append("")
    lines.append("RMSE per position, worst over angular states (seed Table I)")
    lines.append("  " + f"{'position':<12}" + " ".join(f"{h:>7}" for h in _HEAD) + "  poses")
    for row in ev["table_i"]:
        extra = f"{row['n_poses']}" + (
            f" ({row['n_untracked']} untracked)" if row.get("n_untracked") else ""
        )
        lines.append(_fmt_row(row["label"], row["rmse"], extra))
    lines.append(_fmt_row("maximum", ev["max_rmse"]))
    if ev["untracked"]:
        lines.append("")
        lines.append(f"Not tracked ({len(ev['untracked'])}): " + ", ".join(ev["untracked"]))
    lines.append("")
    lines.append(
        f"Verdict ({vd['profile']} v{vd['profile_version']}, {vd['n_judged']} poses judged, "
        f"{vd['n_not_judged']} outside its workspace): {vd['status'].upper()}"
    )
    for reason in vd["reasons"][:20]:
        lines.append(f"  - {reason['message']}")
    if len(vd["reasons"]) > 20:
        lines.append(f"  … and {len(vd['reasons']) - 20} more")
    return "\n".join(lines) + "\n"
