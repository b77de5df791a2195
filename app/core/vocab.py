"""The analysis's vocabulary: one :class:`~enum.StrEnum` per value set.

Each value set is spelt once, here, and every layer above (storage, API schemas, the
frontend through the OpenAPI schema) takes it from this module. The members are ``str``,
so they compare equal to, hash like and serialise as their plain spelling: a value read
back from the database or a JSON document is interchangeable with the member.
"""

from __future__ import annotations

from enum import StrEnum


class Vocab(StrEnum):
    """A value set whose members also *look* like their plain strings.

    ``repr`` is the string's own, so that messages built with ``{value!r}`` read the same
    whether the value came from the enum or from a file or request.
    """

    def __repr__(self) -> str:
        return str.__repr__(self.value)


class Axis(Vocab):
    """The six named components of a pose, in the order of every six-vector."""

    LR_MM = "lr_mm"
    SI_MM = "si_mm"
    AP_MM = "ap_mm"
    PITCH_DEG = "pitch_deg"
    ROLL_DEG = "roll_deg"
    YAW_DEG = "yaw_deg"


#: ``[lr_mm, si_mm, ap_mm, pitch_deg, roll_deg, yaw_deg]``: the one axes tuple.
AXES: tuple[Axis, ...] = tuple(Axis)
TRANSLATION_AXES: tuple[Axis, ...] = AXES[:3]
ROTATION_AXES: tuple[Axis, ...] = AXES[3:]


class Phase(Vocab):
    """What a protocol pose is for."""

    CALIBRATION_TRANSLATION = "calibration-translation"
    CALIBRATION_ROTATION = "calibration-rotation"
    EVALUATION = "evaluation"


PHASES: tuple[Phase, ...] = tuple(Phase)


class DeviceKind(Vocab):
    """The tracking system under test: an IR marker tracker or a surface imager."""

    IR = "ir"
    SURFACE = "surface"


class VerdictStatus(Vocab):
    """A judgement against a tolerance profile, from best to worst."""

    OK = "ok"
    TOLERANCE = "tolerance"
    ACTION = "action"


class CalibrationMethod(Vocab):
    """How phantom-to-camera is calibrated: both unknowns at once, or one after the other."""

    JOINT = "joint"
    SEQUENTIAL = "sequential"


class Reference(Vocab):
    """What the measured poses are compared with: the command, or the encoder read-back."""

    INTENDED = "intended"
    ACHIEVED = "achieved"


class ScheduleKind(Vocab):
    """How often a device's QA is due: daily, weekly, monthly or every N days."""

    DAILY = "daily"
    WEEKLY = "weekly"
    MONTHLY = "monthly"
    INTERVAL = "interval"


class DueStatus(Vocab):
    """A schedule's state on a given day, from best to worst."""

    UPCOMING = "upcoming"
    DUE = "due"
    OVERDUE = "overdue"


#: The due states, worst first: the order of due lists and summaries.
DUE_WORST_FIRST: tuple[DueStatus, ...] = tuple(reversed(DueStatus))


class FrameStatus(Vocab):
    """Why a tracker frame is valid or not, as the tracker said it (kept per frame).

    A frame counts as valid only when it is ``ok``: an IR tracker still reports a pose for
    a tool outside its characterised volume (``out_of_volume``) or partly inside it
    (``partially_in_volume``), and that pose is kept but never measured with.
    """

    OK = "ok"
    MISSING = "missing"
    DISABLED = "disabled"
    OUT_OF_VOLUME = "out_of_volume"
    PARTIALLY_IN_VOLUME = "partially_in_volume"


#: Frame statuses in code order: a stored status is its index here.
FRAME_STATUSES: tuple[FrameStatus, ...] = tuple(FrameStatus)
