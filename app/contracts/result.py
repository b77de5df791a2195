"""The result document (``trackqa.result/N``) as a pydantic model.

One model describes what ``trackqa analyze --json`` prints, what ``GET
/sessions/{id}/result`` serves under ``document`` and what the database keeps: its JSON
Schema is ``trackqa schema result`` and docs/result-schema.json (a test keeps them equal).

Two rules keep a stored record byte-for-byte what was judged when it passes through:

* every object allows extra keys (fields added later, or kept from older schemas), and
  serialising with ``exclude_unset=True`` leaves out what a document did not have;
* numbers are ``int | float``, so an integer stays an integer (``0`` is not ``0.0``),
  and the canonical JSON, hence ``content_sha256``, is unchanged.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field

from app.core.vocab import CalibrationMethod, Phase, Reference, VerdictStatus

#: A JSON number: integers stay integers.
Num = int | float
Pair = Annotated[list[Num], Field(min_length=2, max_length=2)]
Triple = Annotated[list[Num], Field(min_length=3, max_length=3)]
Matrix3 = Annotated[list[Triple], Field(min_length=3, max_length=3)]


class _Doc(BaseModel):
    model_config = ConfigDict(extra="allow", populate_by_name=True)


class Six(_Doc):
    """The six named components of a pose (``null`` where not measured)."""

    lr_mm: Num | None
    si_mm: Num | None
    ap_mm: Num | None
    pitch_deg: Num | None
    roll_deg: Num | None
    yaw_deg: Num | None


class SixIntervals(_Doc):
    """A 95 % interval ``[lo, hi]`` per axis (``null`` where not measured)."""

    lr_mm: Pair | None
    si_mm: Pair | None
    ap_mm: Pair | None
    pitch_deg: Pair | None
    roll_deg: Pair | None
    yaw_deg: Pair | None


class AnalysisWarning(_Doc):
    code: str = Field(
        description="clock_offset_applied, clock_offset_unreliable, dwell_motion, "
        "weak_calibration, dropout or lost_tracking"
    )
    message: str
    pose_id: str | None = None


class Timing(_Doc):
    """What the analysis did about the clock offset between poses and frames."""

    time_offset_s: Num
    applied: bool
    reliable: bool | None = None
    source: str | None = Field(default=None, description="estimated or given")
    estimated_offset_s: Num | None = None
    correlation: Num | None = None
    second_correlation: Num | None = None


class ResidualPose(Six):
    pose_id: str
    phase: Phase
    n_frames: int | None = None
    used: bool | None = None


class Residuals(_Doc):
    translation_rms_mm: Num | None
    translation_max_mm: Num | None
    rotation_rms_deg: Num | None
    rotation_max_deg: Num | None
    poses: list[ResidualPose]


class CalibrationUncertainty(_Doc):
    """Standard uncertainties (1 σ) of the calibrated transforms."""

    R_HA_deg: Triple | None = None
    delta_HN_mm: Triple | None = None
    delta_AM_mm: Triple | None = None
    R_AM_deg: Triple | None = None


class Noise(_Doc):
    """The per-frame noise used to weight the calibration, and whether it was estimated."""

    position_mm: Triple | None = None
    rotation_deg: Triple | None = None
    estimated: bool | None = None


class Calibration(_Doc):
    """Phantom-to-camera calibration (method notes, section 2)."""

    method: CalibrationMethod
    R_HA: Matrix3
    delta_HN_mm: Triple
    delta_AM_mm: Triple
    R_AM: Matrix3
    delta_BM_mm: Triple
    lever_arm_mm: Num = Field(description="|delta_HN|")
    residuals: Residuals
    uncertainty: CalibrationUncertainty | None = None
    condition_number: Num | None = Field(
        default=None, description="of the stacked lever-arm system"
    )
    n_poses: dict[str, int] = Field(description="poses used per calibration phase")
    noise: Noise | None = None
    chi2_per_dof: Num | None = None
    pose_scatter_mm: Num | None = None
    pose_scatter_deg: Num | None = None
    covariance: list[list[Num]] | None = Field(default=None, description="12 × 12")


class EvaluationPose(_Doc):
    """One evaluation pose: what was asked, what was measured and how it was judged."""

    pose_id: str
    phase: Phase
    position: str | None = None
    angular_state: str | None = None
    group: str | None = Field(default=None, description="Table I group; null if off-axis")
    intended: Six
    achieved: Six | None = None
    measured: Six | None = Field(default=None, description="mean measured pose, phantom frame")
    error: Six
    sd: Six
    rmse: Six
    accuracy_ci95: SixIntervals | None = Field(
        default=None, description="95 % interval of the mean error"
    )
    u_error: Six | None = None
    u_calibration: Six | None = None
    vector_error_mm: Num | None = None
    vector_error_ci95_mm: Pair | None = None
    angle_error_deg: Num | None = None
    angle_error_ci95_deg: Pair | None = None
    n_frames: int = Field(description="valid frames in the dwell window")
    n_total: int | None = Field(default=None, description="rows in the dwell window")
    n_expected: int | None = Field(default=None, description="frame rate × dwell")
    availability: Num | None = Field(default=None, description="n_frames / n_expected, ≤ 1")
    valid_fraction: Num | None = Field(default=None, description="n_frames / n_total")
    max_gap_s: Num | None = None
    motion: bool | None = None
    drift_mm: Num | None = None
    drift_deg: Num | None = None
    tracked: bool
    lost_reason: str | None = None
    judged: bool = Field(description="inside the profile's workspace")
    status: VerdictStatus | None = Field(description="null when not judged")


class TableIRow(_Doc):
    """One row of the paper's Table I: RMSE per axis over a group of poses."""

    group: str
    label: str
    rmse: Six
    n_poses: int
    n_untracked: int | None = None


class Evaluation(_Doc):
    poses: list[EvaluationPose]
    max_rmse: Six = Field(description="worst over tracked evaluation poses")
    table_i: list[TableIRow]
    untracked: list[str]
    min_valid_fraction: Num | None = None
    frame_rate_hz: Num | None = None


class Reason(_Doc):
    """Why the verdict is what it is: one axis, pose or condition past a limit."""

    pose_id: str | None
    axis: str | None = Field(description="an axis, sd_<axis> for precision, or null")
    kind: str = Field(description="accuracy, precision, dropout, lost_tracking or nothing_judged")
    value: Num | None
    limit: Num | None
    level: VerdictStatus
    borderline: bool
    ci95: Pair | None = None
    message: str


class Verdict(_Doc):
    profile: str
    profile_version: int
    status: VerdictStatus
    reasons: list[Reason]
    n_judged: int
    n_not_judged: int


class ProtocolRef(_Doc):
    name: str
    version: int | None = None


class ResultDocument(_Doc):
    """``trackqa.result/2``: one analysed session. Documents stored under ``/1`` keep the
    verdict they were judged with and read with the same model."""

    schema_: str = Field(alias="schema", description="trackqa.result/N")
    software_version: str
    warnings: list[AnalysisWarning] = Field(default_factory=list)
    timing: Timing | None = None
    euler_convention: str
    reference: Reference = Field(description="what the errors are measured against")
    calibration: Calibration
    evaluation: Evaluation
    verdict: Verdict
    profile: dict[str, Any] = Field(description="the full tolerance-profile snapshot")
    protocol: ProtocolRef | None = None
    time_offset_s: Num
    content_sha256: str | None = Field(
        default=None,
        description="SHA-256 of the canonical JSON of the document without this key",
    )

    def to_dict(self) -> dict[str, Any]:
        """The plain JSON document, exactly as it was read or made."""
        return self.model_dump(mode="json", by_alias=True, exclude_unset=True)


def result_json_schema() -> dict[str, Any]:
    """The JSON Schema of the result document (what ``trackqa schema result`` prints)."""
    return ResultDocument.model_json_schema(by_alias=True, mode="serialization")
