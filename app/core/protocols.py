"""QA protocols as data: the poses a phantom visits, their phases and dwell times.

Built in (method notes, section 3):

* ``paper-2016``: the seed's calibration (15 translations in a 15 mm cube, then ±3° of
  pitch, roll and yaw) and its 13 positions × 7 angular states of evaluation.
* ``paper-2016-corners``: the same, plus the 8 corner positions of the seed's Fig. 5 at
  (±10, ±10, ±8) mm, the corners of its 20 × 20 × 16 mm workspace, each with 7 states.
* ``daily-quick``: a daily check of about three minutes. It still calibrates (9
  translations: centre and the 8 corners of the 15 mm cube; ±3° about each axis), then
  evaluates the isocentre with no rotation and 1° of each rotation, and ±5 mm along each
  axis with no rotation: the SRS subset the ``srs`` profile judges. 5 s dwell.
* ``paper-2016-adaptive``: the seed's poses with adaptive dwell (app.core.dwell).
* ``paper-2016-crb``: the seed's evaluation after a calibration designed from the
  Cramér–Rao bound (app.core.design): the lever arm about 3× better, in less time.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.core.data import PHASES
from app.core.dwell import AdaptiveDwell, DwellError
from app.core.jsonsafe import check_fields
from app.core.transforms import AXES

CAL_T, CAL_R, EVAL = PHASES
_ANGLE_NAMES = ("pitch", "roll", "yaw")
_AXIS_NAMES = ("lr", "si", "ap")
#: Sanity bounds for a user-defined protocol; the phantom's own reachability check is stricter.
MAX_TRANSLATION_MM = 100.0
MAX_ROTATION_DEG = 45.0
#: Pose ids are stored in a 100-character column.
MAX_POSE_ID_CHARS = 100


class ProtocolError(ValueError):
    """A protocol definition that cannot be used."""


@dataclass(frozen=True)
class ProtocolPose:
    pose_id: str
    phase: str
    lr_mm: float = 0.0
    si_mm: float = 0.0
    ap_mm: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    yaw_deg: float = 0.0
    dwell_s: float | None = None  # None: the protocol's default

    @property
    def vector(self) -> NDArray[np.float64]:
        return np.array([getattr(self, k) for k in AXES], dtype=float)


def _fmt(v: float) -> str:
    return f"{v:+g}"


def position_key(pose6: NDArray[np.float64]) -> str:
    """Name of a translational position, e.g. ``iso``, ``lr+5``, ``lr+10_si+10_ap+8``."""
    t = np.asarray(pose6, dtype=float)[:3]
    parts = [f"{n}{_fmt(v)}" for n, v in zip(_AXIS_NAMES, t, strict=True) if abs(v) > 1e-9]
    return "_".join(parts) if parts else "iso"


def angular_state(pose6: NDArray[np.float64]) -> str:
    """Name of an angular state: ``none``, ``pitch1``, ``yaw5``, ``roll-3`` or ``combined``."""
    r = np.asarray(pose6, dtype=float)[3:]
    nz = [i for i in range(3) if abs(r[i]) > 1e-9]
    if not nz:
        return "none"
    if len(nz) > 1:
        return "combined"
    v = r[nz[0]]
    return f"{_ANGLE_NAMES[nz[0]]}{v:g}"


def table_i_group(pose6: NDArray[np.float64]) -> tuple[str, str] | None:
    """Table I row of a pose as ``(key, label)``, ±positions pooled; None if not on an axis.

    ``lr+5`` and ``lr-5`` both map to ``("lr5", "(±5,0,0)")``; the isocentre to
    ``("iso", "(0,0,0)")``.
    """
    t = np.asarray(pose6, dtype=float)[:3]
    nz = [i for i in range(3) if abs(t[i]) > 1e-9]
    if not nz:
        return "iso", "(0,0,0)"
    if len(nz) > 1:
        return None
    i = nz[0]
    mag = abs(t[i])
    label = ["0", "0", "0"]
    label[i] = f"±{mag:g}"
    return f"{_AXIS_NAMES[i]}{mag:g}", "(" + ",".join(label) + ")"


@dataclass(frozen=True)
class Protocol:
    name: str
    poses: tuple[ProtocolPose, ...]
    version: int = 1
    description: str = ""
    dwell_s: float = 15.0
    settle_margin_s: float = 1.0
    builtin: bool = False
    meta: dict[str, Any] = field(default_factory=dict)
    #: None: every dwell lasts its fixed ``dwell_s``. Otherwise a live run ends each dwell
    #: once the pose's mean is known well enough (app.core.dwell); imports are unaffected.
    adaptive_dwell: AdaptiveDwell | None = None

    def __post_init__(self) -> None:
        validate_protocol(self)

    def __len__(self) -> int:
        return len(self.poses)

    def dwell_of(self, pose: ProtocolPose) -> float:
        return self.dwell_s if pose.dwell_s is None else pose.dwell_s

    @property
    def intended(self) -> NDArray[np.float64]:
        return np.array([p.vector for p in self.poses]).reshape(-1, 6)

    def phase_poses(self, phase: str) -> tuple[ProtocolPose, ...]:
        return tuple(p for p in self.poses if p.phase == phase)

    def nominal_duration_s(self, move_s: float = 2.0) -> float:
        """Dwell, settle margin and an assumed move time, summed: for ETAs before a run.
        An adaptive dwell counts at its maximum (the longest the run can take)."""
        return sum(self.max_dwell_of(p) + self.settle_margin_s + move_s for p in self.poses)

    def max_dwell_of(self, pose: ProtocolPose) -> float:
        """The longest a pose's dwell can last."""
        if self.adaptive_dwell is not None:
            return self.adaptive_dwell.max_dwell_s
        return self.dwell_of(pose)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "version": self.version,
            "description": self.description,
            "dwell_s": self.dwell_s,
            "settle_margin_s": self.settle_margin_s,
            "builtin": self.builtin,
            "poses": [{k: v for k, v in asdict(p).items() if v is not None} for p in self.poses],
        } | ({"adaptive_dwell": self.adaptive_dwell.to_dict()} if self.adaptive_dwell else {})

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Protocol:
        """Build a user protocol from JSON-like data, with precise errors."""
        if not isinstance(data, dict):
            raise ProtocolError("a protocol must be an object")
        name = data.get("name")
        if not isinstance(name, str) or not name.strip():
            raise ProtocolError("protocol 'name' must be a non-empty string")
        raw_poses = data.get("poses")
        if not isinstance(raw_poses, list) or not raw_poses:
            raise ProtocolError("protocol 'poses' must be a non-empty list")
        poses = []
        allowed = {"pose_id", "phase", "dwell_s", *AXES}
        for i, rp in enumerate(raw_poses):
            check_fields(rp, allowed, f"pose {i}", ProtocolError, f"pose {i}: must be an object")
            kwargs: dict[str, Any] = {}
            for k in AXES:
                kwargs[k] = _number(rp.get(k, 0.0), f"pose {i}: {k}")
            if rp.get("dwell_s") is not None:
                kwargs["dwell_s"] = _number(rp["dwell_s"], f"pose {i}: dwell_s")
            pid, phase = rp.get("pose_id"), rp.get("phase")
            if not isinstance(pid, str) or not pid.strip():
                raise ProtocolError(f"pose {i}: 'pose_id' must be a non-empty string")
            if len(pid) > MAX_POSE_ID_CHARS:
                raise ProtocolError(
                    f"pose {i}: 'pose_id' is longer than {MAX_POSE_ID_CHARS} characters"
                )
            if not isinstance(phase, str):
                raise ProtocolError(f"pose {i}: 'phase' must be a string")
            poses.append(ProtocolPose(pose_id=pid, phase=phase, **kwargs))
        version = data.get("version", 1)
        if not isinstance(version, int) or isinstance(version, bool) or version < 1:
            raise ProtocolError("protocol 'version' must be a positive integer")
        adaptive = None
        if data.get("adaptive_dwell") is not None:
            try:
                adaptive = AdaptiveDwell.from_dict(data["adaptive_dwell"])
            except (DwellError, TypeError) as exc:
                raise ProtocolError(str(exc)) from None
        return cls(
            name=name,
            poses=tuple(poses),
            version=version,
            description=str(data.get("description", "")),
            dwell_s=_number(data.get("dwell_s", 15.0), "dwell_s"),
            settle_margin_s=_number(data.get("settle_margin_s", 1.0), "settle_margin_s"),
            adaptive_dwell=adaptive,
        )


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProtocolError(f"{what} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ProtocolError(f"{what} must be finite, got {value!r}")
    return float(value)


def validate_protocol(p: Protocol) -> None:
    ids = [q.pose_id for q in p.poses]
    dup = next((i for i in ids if ids.count(i) > 1), None)
    if dup is not None:
        raise ProtocolError(f"protocol {p.name!r}: duplicate pose_id {dup!r}")
    if not (0 < p.dwell_s <= 600):
        raise ProtocolError(f"protocol {p.name!r}: dwell_s must be in (0, 600] s")
    if not (0 <= p.settle_margin_s <= 60):
        raise ProtocolError(f"protocol {p.name!r}: settle_margin_s must be in [0, 60] s")
    for q in p.poses:
        if q.phase not in PHASES:
            raise ProtocolError(
                f"pose {q.pose_id!r}: unknown phase {q.phase!r}; "
                f"expected one of {', '.join(PHASES)}"
            )
        v = q.vector
        if not np.all(np.isfinite(v)):
            raise ProtocolError(f"pose {q.pose_id!r}: values must be finite")
        if np.max(np.abs(v[:3])) > MAX_TRANSLATION_MM:
            raise ProtocolError(f"pose {q.pose_id!r}: translation beyond ±{MAX_TRANSLATION_MM} mm")
        if np.max(np.abs(v[3:])) > MAX_ROTATION_DEG:
            raise ProtocolError(f"pose {q.pose_id!r}: rotation beyond ±{MAX_ROTATION_DEG}°")
        if q.dwell_s is not None and not (0 < q.dwell_s <= 600):
            raise ProtocolError(f"pose {q.pose_id!r}: dwell_s must be in (0, 600] s")
        if q.phase == CAL_T and np.any(np.abs(v[3:]) > 1e-9):
            raise ProtocolError(f"pose {q.pose_id!r}: a calibration translation must not rotate")


def _cal_translations(corners_only: bool) -> list[ProtocolPose]:
    h = 7.5  # half of the 15 mm cube
    pts: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)]
    pts += [(x, y, z) for x, y, z in itertools.product((-h, h), repeat=3)]
    if not corners_only:
        for i in range(3):
            for s in (-h, h):
                v = [0.0, 0.0, 0.0]
                v[i] = s
                pts.append((v[0], v[1], v[2]))
    return [
        ProtocolPose(f"CT{k + 1:02d}", CAL_T, lr_mm=x, si_mm=y, ap_mm=z)
        for k, (x, y, z) in enumerate(pts)
    ]


def _cal_rotations(angle_deg: float = 3.0) -> list[ProtocolPose]:
    out: list[ProtocolPose] = []
    for name in _ANGLE_NAMES:
        for s in (angle_deg, -angle_deg):
            out.append(ProtocolPose(f"CR{len(out) + 1:02d}", CAL_R, **{f"{name}_deg": s}))
    return out


_STATES: tuple[tuple[str, float], ...] = (
    ("none", 0.0),
    ("pitch", 1.0),
    ("pitch", 5.0),
    ("roll", 1.0),
    ("roll", 5.0),
    ("yaw", 1.0),
    ("yaw", 5.0),
)


def _eval_pose(t: tuple[float, float, float], state: tuple[str, float]) -> ProtocolPose:
    name, ang = state
    vec = np.array([*t, 0.0, 0.0, 0.0])
    if name != "none":
        vec[3 + _ANGLE_NAMES.index(name)] = ang
    pid = f"E-{position_key(vec)}-{angular_state(vec)}"
    kw = {k: float(v) for k, v in zip(AXES, vec, strict=True)}
    return ProtocolPose(pid, EVAL, **kw)


def _axis_positions(mags: tuple[float, ...]) -> list[tuple[float, float, float]]:
    pts = [(0.0, 0.0, 0.0)]
    for i in range(3):
        for m in mags:
            for s in (m, -m):
                v = [0.0, 0.0, 0.0]
                v[i] = s
                pts.append((v[0], v[1], v[2]))
    return pts


def _paper_2016(corners: bool) -> Protocol:
    positions = _axis_positions((5.0, 10.0))
    if corners:
        positions += list(itertools.product((10.0, -10.0), (10.0, -10.0), (8.0, -8.0)))
    evals = [_eval_pose(t, s) for t in positions for s in _STATES]
    return Protocol(
        name="paper-2016-corners" if corners else "paper-2016",
        description=(
            "Seed paper protocol (Med. Phys. 2016): 15 + 6 calibration poses, "
            + ("21 positions (13 on-axis + 8 Fig. 5 corners)" if corners else "13 positions")
            + " × 7 angular states, 15 s dwell."
        ),
        poses=tuple(_cal_translations(False) + _cal_rotations() + evals),
        dwell_s=15.0,
        builtin=True,
    )


def _daily_quick() -> Protocol:
    evals = [_eval_pose((0.0, 0.0, 0.0), s) for s in _STATES if s[1] in (0.0, 1.0)]
    evals += [_eval_pose(t, ("none", 0.0)) for t in _axis_positions((5.0,))[1:]]
    return Protocol(
        name="daily-quick",
        description=(
            "Daily check: 9 + 6 calibration poses, then isocentre with 0° and 1° of each "
            "rotation and ±5 mm on each axis; 5 s dwell, about three minutes."
        ),
        poses=tuple(_cal_translations(True) + _cal_rotations() + evals),
        dwell_s=5.0,
        builtin=True,
    )


#: The calibration of ``paper-2016-crb`` (docs/method.md, "A calibration designed from the
#: Cramér–Rao bound"): the centre and 8 corners of the 15 mm cube for 8 s each, then 5° of
#: tilt (pitch or roll) combined with 6° of yaw, in all four sign pairs, for 25 s each.
CRB_TILT_DEG = 5.0
CRB_YAW_DEG = 6.0
CRB_TRANSLATION_DWELL_S = 8.0
CRB_ROTATION_DWELL_S = 25.0


def crb_calibration() -> list[ProtocolPose]:
    """The calibration poses designed from the Cramér–Rao bound (see ``paper-2016-crb``).

    The lever arm's information grows with the square of the rotation angle, so the time
    goes into rotations as large as the trackers still see (a surface system loses the
    surface beyond about 5.5° of tilt, and an earlier generation beyond 8° of yaw). A
    rotation combining a tilt with a yaw informs as much as the two apart, in one dwell;
    the four sign pairs cancel each other's cross terms. The translations only need to fix
    ``R_HA`` and ``δ_AM``, which the orientations of every pose help with: short dwells."""
    out = [
        replace(p, dwell_s=CRB_TRANSLATION_DWELL_S) for p in _cal_translations(corners_only=True)
    ]
    k = 0
    for tilt in ("pitch", "roll"):
        for s_tilt in (1.0, -1.0):
            for s_yaw in (1.0, -1.0):
                k += 1
                kw = {f"{tilt}_deg": s_tilt * CRB_TILT_DEG, "yaw_deg": s_yaw * CRB_YAW_DEG}
                out.append(ProtocolPose(f"CR{k:02d}", CAL_R, dwell_s=CRB_ROTATION_DWELL_S, **kw))
    return out


def _paper_2016_crb() -> Protocol:
    evals = [p for p in _paper_2016(False).poses if p.phase == EVAL]
    return Protocol(
        name="paper-2016-crb",
        description=(
            "The seed's 91 evaluation poses after a calibration designed from the "
            "Cramér–Rao bound: 9 translations (8 s) and 8 rotations of 5° tilt with 6° yaw "
            "(25 s); the lever arm about 3× better than the seed's, in less time."
        ),
        poses=tuple(crb_calibration() + evals),
        dwell_s=15.0,
        builtin=True,
    )


def _paper_2016_adaptive() -> Protocol:
    base = _paper_2016(False)
    return Protocol(
        name="paper-2016-adaptive",
        description=(
            "The seed's poses with adaptive dwell: each dwell ends once the pose's mean is "
            f"known to {AdaptiveDwell().target_fraction:g} × the profile's tolerance "
            "(standard error, every axis), after at least 2 s and 10 frames, at most 15 s."
        ),
        poses=base.poses,
        dwell_s=15.0,
        builtin=True,
        adaptive_dwell=AdaptiveDwell(),
    )


BUILTIN_PROTOCOLS: dict[str, Protocol] = {
    p.name: p
    for p in (
        _paper_2016(False),
        _paper_2016(True),
        _daily_quick(),
        _paper_2016_adaptive(),
        _paper_2016_crb(),
    )
}


def get_protocol(name: str) -> Protocol:
    try:
        return BUILTIN_PROTOCOLS[name]
    except KeyError:
        raise ProtocolError(
            f"unknown protocol {name!r}; built in: {', '.join(BUILTIN_PROTOCOLS)}"
        ) from None
