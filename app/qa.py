"""``TrackingQA``: calibrate, evaluate and judge one session (pylinac style).

```python
qa = TrackingQA(poses, frames)
res = qa.analyze(profile="srs", method="joint")  # also kept as qa.analysis
print(qa.results())       # Table-I-style report and verdict
qa.results_data()         # the typed result document (app.contracts.result)
res.to_dict()             # the same document as plain JSON
```

The raw ``poses`` and ``frames`` are never modified: a time offset produces a shifted copy.

Before calibrating, the analysis always estimates the clock offset between the poses and
the frames (:func:`app.core.timing.estimate_time_offset`). It applies the estimate only
when it is reliable and at least :data:`~app.core.timing.MIN_APPLIED_OFFSET_S`, never when
it is unreliable, and says what it did in ``timing`` and ``warnings``. A given
``time_offset_s`` is applied as given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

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
from app.core.data import FrameSet, PoseTable, finite_rows, first_non_increasing
from app.core.design import calibration_pose_gain
from app.core.evaluation import EVALUATION, Z95, Evaluation, evaluate
from app.core.jsonsafe import plain_json
from app.core.timing import (
    BATCH_FRAMES,
    MIN_APPLIED_OFFSET_S,
    DwellMotion,
    TimeAlignmentError,
    TimeOffset,
    describe_offset,
    dwell_motion,
    estimate_time_offset,
)
from app.core.tolerances import (
    ToleranceError,
    ToleranceProfile,
    Verdict,
    fmt_vs,
    get_profile,
    judge,
)
from app.core.transforms import AXES, EULER_CONVENTION, TRANSLATION_AXES
from app.core.vocab import CalibrationMethod, Reference

if TYPE_CHECKING:
    from plotly.graph_objects import Figure

    from app.contracts.result import ResultDocument

SCHEMA = "trackqa.result/2"
#: Documents this software reads; older ones keep the verdict they were stored with.
READABLE_SCHEMAS: tuple[str, ...] = ("trackqa.result/1", SCHEMA)
#: Warning codes of the result document.
WARNING_CODES: tuple[str, ...] = (
    "clock_offset_applied",
    "clock_offset_unreliable",
    "dwell_motion",
    "weak_calibration",
    "dropout",
    "lost_tracking",
)
#: A weak-calibration warning from this share of the profile's refusal fraction.
WEAK_CALIBRATION_WARN_SHARE = 0.5
REFERENCES: tuple[str, ...] = tuple(Reference)


#: Where the clock offset is given: the option's name in each place that takes it.
TIME_OFFSET_HINT = (
    "give the offset as time_offset_s: the import form's 'Time offset (s)' field, "
    "or trackqa analyze --time-offset"
)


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
    timing: dict[str, Any] | None = None
    warnings: list[dict[str, Any]] | None = None
    #: pose id → why its dwell ended (a live run's, app.core.dwell); None for imports
    dwell_end: dict[str, str] | None = None

    def to_dict(self) -> dict[str, Any]:
        ev = self.evaluation
        doc = self._document(ev)
        if self.dwell_end is not None:
            for entry in doc["evaluation"]["poses"]:
                entry["dwell_end"] = self.dwell_end.get(entry["pose_id"])
        return doc

    def _document(self, ev: Evaluation) -> dict[str, Any]:
        return plain_json(
            {
                "schema": SCHEMA,
                "software_version": __version__,
                "warnings": list(self.warnings or []),
                "timing": self.timing,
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
                    "frame_rate_hz": ev.frame_rate_hz,
                },
                "verdict": self.verdict.to_dict(),
                "profile": self.profile.to_dict(),
                "protocol": self.protocol,
                "time_offset_s": float(self.time_offset_s),
            }
        )

    def report_text(self) -> str:
        return _report(self)


def _first_broken_valid_frame(frames: FrameSet) -> int | None:
    """The first frame marked valid that holds NaN or a non-unit quaternion, or None.

    A block of frames at a time, so the temporaries are a block's, not the session's.
    """
    for s in range(0, len(frames), BATCH_FRAMES):
        part = slice(s, s + BATCH_FRAMES)
        q = frames.quat_wxyz[part]
        # NaN or inf in q makes its norm fail the test, so one pass over q checks both
        unit = np.abs(np.sqrt(np.einsum("ij,ij->i", q, q)) - 1.0) <= 1e-3
        bad = frames.valid[part] & ~(unit & finite_rows(frames.position_mm[part]))
        if bad.any():
            return s + int(np.flatnonzero(bad)[0])
    return None


class TrackingQA:
    """Analyse one session: clock alignment, calibration, evaluation and verdict.

    In the shape of pylinac's analysis classes::

        qa = TrackingQA(poses, frames)            # or TrackingQA.from_demo()
        qa.analyze(profile="srs", method="joint")
        print(qa.results())                       # the text report
        doc = qa.results_data()                   # the typed result document
        figures = qa.plot()                       # plotly figures (paper Figs. 5 and 6)
        qa.publish_pdf("report.pdf")

    Nothing is computed behind your back: ``results()`` and the rest refuse until
    ``analyze()`` has run. ``analyze()`` also returns the in-memory
    :class:`AnalysisResult` (numpy arrays and all), kept as :attr:`analysis`.
    """

    profile: ToleranceProfile
    method: str
    min_valid_fraction: float | None
    reference: str
    frame_noise: Any
    time_offset_s: float | None
    max_offset_s: float

    def __init__(self, poses: PoseTable, frames: FrameSet) -> None:
        self.poses = poses
        self.frames = frames
        self._result: AnalysisResult | None = None

    @classmethod
    def from_demo(
        cls, protocol: str = "daily-quick", tracker: str = "polaris-like", seed: int = 11
    ) -> TrackingQA:
        """A simulated session of a built-in protocol, for a first try (pylinac's
        ``from_demo_image``): the simulator knows the truth the analysis should find."""
        from app.core.protocols import get_protocol
        from app.core.simulator import simulate_session

        session = simulate_session(get_protocol(protocol), tracker, seed=seed)
        return cls(session.poses, session.frames)

    def analyze(
        self,
        profile: str | ToleranceProfile | dict[str, Any] = "srs",
        method: str = CalibrationMethod.JOINT,
        min_valid_fraction: float | None = None,
        reference: str = Reference.INTENDED,
        frame_noise: Any = None,
        time_offset_s: float | None = None,
        max_offset_s: float = 30.0,
    ) -> AnalysisResult:
        """Run the analysis with these options; the result is kept (:attr:`analysis`) and
        returned.

        ``time_offset_s=None`` (the default) estimates the clock offset and applies it
        only when reliable and large enough to matter; a number is applied as given.
        ``min_valid_fraction`` overrides the profile's dropout limit on availability.
        """
        if method not in METHODS:
            raise AnalysisError(f"unknown method {method!r}; use one of {', '.join(METHODS)}")
        if reference not in REFERENCES:
            raise AnalysisError(
                f"unknown reference {reference!r}; use one of {', '.join(REFERENCES)}"
            )
        if min_valid_fraction is not None and not (0.0 <= float(min_valid_fraction) <= 1.0):
            raise AnalysisError(f"min_valid_fraction must be in [0, 1], got {min_valid_fraction}")
        if time_offset_s is not None and not math.isfinite(float(time_offset_s)):
            raise AnalysisError("time_offset_s must be finite")
        try:
            self.profile = get_profile(profile)
        except ToleranceError as exc:
            raise AnalysisError(str(exc)) from None
        self.method = str(method)
        self.min_valid_fraction = None if min_valid_fraction is None else float(min_valid_fraction)
        self.reference = str(reference)
        self.frame_noise = frame_noise
        self.time_offset_s = None if time_offset_s is None else float(time_offset_s)
        self.max_offset_s = float(max_offset_s)
        self._result = None
        self._result = self._analyze()
        return self._result

    @property
    def analysis(self) -> AnalysisResult:
        """The in-memory result of :meth:`analyze` (arrays, calibration, verdict)."""
        if self._result is None:
            raise AnalysisError("not analysed yet: call analyze() first")
        return self._result

    def results(self) -> str:
        """The text report: Table-I-style RMSE per position, the verdict and its reasons."""
        return self.analysis.report_text()

    def results_data(self) -> ResultDocument:
        """The result document as its typed model (``app.contracts.result``); its
        ``to_dict()`` is the JSON the CLI prints and the service stores."""
        from app.contracts.result import ResultDocument

        return ResultDocument.model_validate(self.analysis.to_dict())

    def plot(self) -> list[Figure]:
        """Plotly figures of the paper's Fig. 5/6 kind: intended against measured
        positions per evaluation pose (3D), and each pose's errors per axis with the
        profile's tolerance and action levels. plotly is imported here, not by the core."""
        from app.reports.figures import analysis_figures

        return analysis_figures(self.analysis.to_dict())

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
        step = first_non_increasing(frames.t_s)
        if step is not None:
            raise AnalysisError(f"frame {step}: frame times must strictly increase")
        broken = _first_broken_valid_frame(frames)
        if broken is not None:
            raise AnalysisError(
                f"frame {broken} (t = {frames.t_s[broken]:g} s) is marked valid but holds NaN or a "
                "non-unit quaternion"
            )
        for phase in (CAL_T, CAL_R, EVALUATION):
            if not poses.mask(phase).any():
                raise AnalysisError(f"the session has no {phase} poses")

    def _check_windows(self, frames: FrameSet, timing: dict[str, Any]) -> None:
        """Only when *no* window holds a frame is the session unanalysable; an empty window
        otherwise makes its pose untracked (evaluation) or unused (calibration)."""
        poses = self.poses
        lo, hi = window_indices(poses, frames)
        if np.any(hi > lo):
            return
        hint = (
            f"; frames span {frames.t_s[0]:g}–{frames.t_s[-1]:g} s, poses "
            f"{poses.t_start_s.min():g}–{poses.t_end_s.max():g} s: the two are not on the "
            "same clock"
        )
        est = timing.get("estimated_offset_s")
        if est is not None:
            hint += f" ({describe_offset(est)}; {TIME_OFFSET_HINT})"
        else:
            hint += f" ({TIME_OFFSET_HINT})"
        raise AnalysisError(f"every pose has no frames in its dwell window{hint}")

    def _timing(self, warnings: list[dict[str, Any]]) -> tuple[dict[str, Any], float]:
        """The clock offset to apply, and what was found."""
        if self.time_offset_s is not None:
            off = self.time_offset_s
            return {
                "time_offset_s": off,
                "applied": off != 0.0,
                "reliable": None,
                "source": "given",
                "estimated_offset_s": None,
            }, off
        info: dict[str, Any] = {
            "time_offset_s": 0.0,
            "applied": False,
            "reliable": False,
            "source": "estimated",
            "estimated_offset_s": None,
        }
        try:
            found: TimeOffset = estimate_time_offset(
                self.poses, self.frames, max_offset_s=self.max_offset_s
            )
        except (TimeAlignmentError, ValueError) as exc:
            info["error"] = str(exc)
            warnings.append(
                {
                    "code": "clock_offset_unreliable",
                    "message": f"the clock offset between poses and frames could not be "
                    f"estimated ({exc}); no offset applied",
                }
            )
            return info, 0.0
        info.update(
            estimated_offset_s=found.offset_s,
            reliable=found.reliable,
            correlation=found.correlation,
            second_correlation=found.second_correlation,
        )
        peak = f"correlation peak {found.correlation:.3f}, runner-up {found.second_correlation:.3f}"
        if not found.reliable:
            warnings.append(
                {
                    "code": "clock_offset_unreliable",
                    "message": (
                        f"the clock offset estimate {found.offset_s:+.3f} s is unreliable "
                        f"({peak}); not applied"
                    ),
                }
            )
            return info, 0.0
        if abs(found.offset_s) < MIN_APPLIED_OFFSET_S:
            return info, 0.0
        info.update(time_offset_s=found.offset_s, applied=True)
        warnings.append(
            {
                "code": "clock_offset_applied",
                "message": (
                    f"{describe_offset(found.offset_s)} against the poses ({peak}); frame "
                    f"times shifted by {found.offset_s:+.3f} s before the analysis"
                ),
            }
        )
        return info, found.offset_s

    def _cause(self, timing: dict[str, Any], motion: DwellMotion) -> str:
        """The likely cause of a failed calibration, when the timing points to one."""
        cal = np.array([p != EVALUATION for p in self.poses.phase])
        n_moving = int((motion.moving & cal).sum())
        parts = []
        est = timing.get("estimated_offset_s")
        if est is not None and not timing.get("applied") and abs(est) >= MIN_APPLIED_OFFSET_S:
            what = "unreliable" if not timing.get("reliable") else "not applied"
            parts.append(f"{describe_offset(est)} (clock offset estimate {est:+.3f} s, {what})")
        if n_moving:
            parts.append(
                f"{n_moving} calibration dwell window(s) show motion, so the poses and frames "
                "are probably not on the same clock"
            )
        return "; ".join(parts)

    def _analyze(self) -> AnalysisResult:
        self._check(self.frames)
        warnings: list[dict[str, Any]] = []
        timing, offset = self._timing(warnings)
        frames = self.frames.shifted(offset) if offset else self.frames
        self._check_windows(frames, timing)
        ref = self._reference_array()
        motion = dwell_motion(self.poses, frames)
        try:
            cal = calibrate(
                self.poses, frames, method=self.method, reference=ref, frame_noise=self.frame_noise
            )
        except CalibrationError as exc:
            cause = self._cause(timing, motion)
            lo, hi = window_indices(self.poses, frames)
            cal_rows = [i for i, p in enumerate(self.poses.phase) if p != EVALUATION]
            empty = [i for i in cal_rows if hi[i] <= lo[i]]
            msg = f"calibration failed: {exc}"
            if cause:
                msg = f"calibration failed, probably because {cause}: {exc}"
            if empty:
                first = self.poses.pose_id[empty[0]]
                more = f" and {len(empty) - 1} more calibration pose(s)" if len(empty) > 1 else ""
                msg += (
                    f"; {first!r}{more} have no frames in their dwell windows (frames span "
                    f"{frames.t_s[0]:g}–{frames.t_s[-1]:g} s)"
                )
                raise AnalysisError(msg, pose_index=empty[0]) from None
            raise AnalysisError(msg) from None
        prof = self.profile
        min_av = self.min_valid_fraction
        if min_av is None:
            min_av = prof.min_availability if prof.min_availability is not None else 0.0
        ev = evaluate(
            self.poses,
            frames,
            cal,
            reference=ref,
            min_valid_fraction=min_av,
            min_frames=prof.min_frames,
            max_gap_fraction=prof.max_gap_fraction,
            moving=motion.moving,
            drift_mm=motion.drift_mm,
            drift_deg=motion.drift_deg,
        )
        if self.min_valid_fraction is not None and prof.min_availability != min_av:
            prof_for_judge = _with(prof, min_availability=min_av or None)
        else:
            prof_for_judge = prof
        verdict = judge(
            prof_for_judge,
            ev.pose_id,
            ev.intended,
            ev.tracked,
            ev.rmse,
            ev.error,
            ev.valid_fraction,
            evaluation=ev,
        )
        self._calibration_check(cal, ev, verdict, warnings)
        self._pose_warnings(ev, verdict, motion, warnings)
        proto = self.poses.extra.get("protocol")
        ends = self.poses.extra.get("dwell_end")
        dwell_end = (
            dict(zip(self.poses.pose_id, map(str, ends), strict=True))
            if isinstance(ends, tuple | list) and len(ends) == len(self.poses)
            else None
        )
        return AnalysisResult(
            calibration=cal,
            evaluation=ev,
            verdict=verdict,
            profile=self.profile,
            reference=self.reference,
            time_offset_s=offset,
            protocol=dict(proto) if isinstance(proto, dict) else None,
            timing=timing,
            warnings=warnings,
            dwell_end=dwell_end,
        )

    def _calibration_check(
        self, cal: Calibration, ev: Evaluation, verdict: Verdict, warnings: list[dict[str, Any]]
    ) -> None:
        """Refuse when the calibration's own uncertainty would decide the verdict."""
        frac = self.profile.max_calibration_uncertainty_fraction
        if frac is None:
            return
        judged = np.array(verdict.judged, dtype=bool) & ev.tracked
        if not judged.any():
            return
        tol = np.array([self.profile.limits(a)[0] for a in AXES])
        ratio = Z95 * ev.u_calibration / tol  # (m, 6)
        worst_axis = np.argmax(ratio, axis=1)
        worst = ratio[np.arange(len(ev)), worst_axis]
        worst = np.where(judged, worst, 0.0)
        i = int(np.argmax(worst))
        if worst[i] <= WEAK_CALIBRATION_WARN_SHARE * frac:
            return
        k = int(worst_axis[i])
        unit = " mm" if AXES[k] in TRANSLATION_AXES else "°"
        bad = [ev.pose_id[j] for j in np.flatnonzero(worst > frac)]
        label = AXES[k].split("_")[0]
        label = label.upper() if len(label) == 2 else label
        detail = (
            f"the calibration alone leaves ±{fmt_vs(Z95 * ev.u_calibration[i, k], tol[k])}{unit} "
            f"(95 %) on {label} at {ev.pose_id[i]}, {worst[i]:.3g} × the {tol[k]:g}{unit} "
            f"tolerance"
        )
        fix = suggest_calibration_poses(self.poses, cal, ev, judged, self.profile)
        if worst[i] > frac:
            raise AnalysisError(
                f"weak calibration: {detail} (the limit is {frac:g} ×), at {len(bad)} judged "
                f"pose(s): {', '.join(bad[:8])}{', …' if len(bad) > 8 else ''}. {fix}"
            )
        warnings.append({"code": "weak_calibration", "message": f"{detail}. {fix}"})

    def _pose_warnings(
        self,
        ev: Evaluation,
        verdict: Verdict,
        motion: DwellMotion,
        warnings: list[dict[str, Any]],
    ) -> None:
        moving = np.flatnonzero(motion.moving)
        for j in moving:
            pid = self.poses.pose_id[j]
            warnings.append(
                {
                    "code": "dwell_motion",
                    "pose_id": pid,
                    "message": (
                        f"{pid}: the frames move during the dwell (drift "
                        f"{motion.drift_mm[j]:.3g} mm, {motion.drift_deg[j]:.3g}° over the "
                        "window): the phantom had not settled, or the clocks disagree"
                    ),
                }
            )
        for i, pid in enumerate(ev.pose_id):
            if not ev.tracked[i]:
                warnings.append(
                    {
                        "code": "lost_tracking",
                        "pose_id": pid,
                        "message": f"{pid}: lost tracking ({ev.lost_reason[i]})",
                    }
                )
            elif ev.availability[i] < ev.min_valid_fraction:
                warnings.append(
                    {
                        "code": "dropout",
                        "pose_id": pid,
                        "message": (
                            f"{pid}: availability {ev.availability[i]:.3g} "
                            f"({int(ev.n_frames[i])} of {int(ev.n_expected[i])} expected "
                            f"frames at {ev.frame_rate_hz:.3g} fps)"
                        ),
                    }
                )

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
        write_pdf(path, self.analysis.to_dict(), ctx)


def _with(profile: ToleranceProfile, **kw: Any) -> ToleranceProfile:
    return ToleranceProfile.from_dict(profile.to_dict() | kw)


def suggest_calibration_poses(
    poses: PoseTable,
    cal: Calibration,
    ev: Evaluation,
    judged: NDArray[np.bool_],
    profile: ToleranceProfile,
) -> str:
    """A sentence naming the calibration poses that would shrink the calibration's
    uncertainty at the judged poses the most (see :func:`calibration_pose_gain`)."""
    try:
        ranked = calibration_pose_gain(poses, cal, ev, judged, profile)
    except Exception:  # advice only; the refusal itself stands
        return "Add calibration rotations about every axis, and larger ones."
    if not ranked:
        return "Add calibration rotations about every axis, and larger ones."
    best = ", ".join(f"{name} (to {r:.2g} ×)" for name, r in ranked[:3])
    return f"Adding these calibration poses would help most: {best}."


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
    tm = d.get("timing") or {}
    how = (
        "given"
        if tm.get("source") == "given"
        else "estimated and applied"
        if tm.get("applied")
        else "not applied"
    )
    lines.append(
        f"reference: {d['reference']} poses; time offset {d['time_offset_s']:+.3f} s ({how}); "
        f"rotations: {d['euler_convention'].split(':')[0]}, errors in the room frame H"
    )
    if d.get("warnings"):
        lines.append("")
        lines.append(f"Warnings ({len(d['warnings'])}):")
        for w in d["warnings"][:20]:
            lines.append(f"  ! [{w['code']}] {w['message']}")
        if len(d["warnings"]) > 20:
            lines.append(f"  … and {len(d['warnings']) - 20} more")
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
        f"  pose-to-pose scatter (variance component) {cal['pose_scatter_mm']:.4f} mm, "
        f"{cal['pose_scatter_deg']:.4f}°; χ²/dof {cal['chi2_per_dof']:.2f}"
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
