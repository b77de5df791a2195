"""Analysis of stored sessions: the core's analysis on raw data read back from the
database, stored as a new result. It is not persistence, so it lives with the jobs; the
service, the API's reanalysis and the demo all come here."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy.orm import Session

from app.core.data import FrameSet, PoseTable
from app.storage.models import (
    AnalysisResult,
    QASession,
)
from app.storage.repository import (
    ConflictError,
    InvalidError,
    NotFoundError,
    get,
    load_raw,
    resolve_profile,
    resolve_protocol,
    save_result,
)

if TYPE_CHECKING:
    from app.core.tolerances import ToleranceProfile


def run_analysis(
    poses: PoseTable,
    frames: FrameSet,
    profile: ToleranceProfile | str = "srs",
    options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run :class:`~app.qa.TrackingQA` exactly as ``trackqa analyze`` does."""
    from app.qa import TrackingQA

    opts = dict(options or {})
    res = TrackingQA(poses, frames).analyze(
        profile=profile,
        method=opts.get("method", "joint"),
        min_valid_fraction=(
            None if opts.get("min_valid_fraction") is None else float(opts["min_valid_fraction"])
        ),
        reference=opts.get("reference", "intended"),
        time_offset_s=None if opts.get("time_offset_s") is None else float(opts["time_offset_s"]),
    )
    return res.to_dict()


ANALYSIS_OPTIONS = ("method", "reference", "min_valid_fraction", "time_offset_s")


def analyze_session(
    s: Session,
    session_id: int,
    *,
    method: str | None = None,
    reference: str | None = None,
    profile_name: str | None = None,
    profile_version: int | None = None,
    created_by_id: int | None = None,
) -> AnalysisResult:
    """Analyse a session's stored raw data and store the result as its current one.

    With no arguments this repeats the session's own settings (its profile version and
    analysis options) with today's software: a re-analysis. ``method``, ``reference`` or
    another profile make it a re-analysis with those. The raw data is only read.
    """
    sess = get(s, QASession, session_id)
    poses, frames = load_raw(s, session_id)
    if len(poses) == 0:
        raise ConflictError(f"session {session_id} has no poses to analyse")
    if profile_name is None:
        profile = resolve_profile(s, sess.profile_name, sess.profile_version)
    else:
        profile = resolve_profile(s, profile_name, profile_version)
    options = {k: v for k, v in (sess.analysis_options or {}).items() if k in ANALYSIS_OPTIONS}
    if method is not None:
        options["method"] = method
    if reference is not None:
        options["reference"] = reference
    try:
        document = run_analysis(poses, frames, profile, options)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        raise InvalidError(f"session {session_id}: analysis failed: {exc}") from None
    protocol_snapshot = None
    if sess.protocol_name is not None:
        try:
            protocol_snapshot = resolve_protocol(
                s, sess.protocol_name, sess.protocol_version
            ).to_dict()
        except NotFoundError:
            protocol_snapshot = None
    return save_result(
        s,
        session_id,
        document,
        method=options.get("method", "joint"),
        protocol_snapshot=protocol_snapshot,
        created_by_id=created_by_id,
    )
