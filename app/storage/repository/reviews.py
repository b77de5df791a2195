"""Review and sign-off of analysis results (QATrack+ style), on a ``Session``.

A review record attaches to one *result*, not to a session: a session's review state is
that of its current result (``unreviewed``, ``approved`` or ``rejected``; ``None`` when it
has no result), so a re-analysis, which makes a new current result, needs its own review.

* A sign-off (``approve`` or ``reject``) locks the result: a second sign-off is a
  :class:`~app.storage.repository.base.ConflictError`, also under concurrency (a partial
  unique index allows one sign-off per result).
* ``comment`` records may be appended at any time, before or after the sign-off; no
  record is ever edited or deleted.
* A sign-off records the SHA-256 of the document as it is (recomputed, never the hash the
  document carries), and is refused when that is not the result's recorded hash
  (:func:`app.records.document_fault`): a document edited behind the database's back is
  not signed.
* Approving your own work (you ran the session, or produced its current result by a
  re-analysis) needs the user's ``may_approve_own`` flag, off by default. Rejecting is
  always allowed: it only asks for another look.

Like the repository, these functions flush and never commit; each writes its audit event
with the project's audit writer.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import and_, exists, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.text import check_text
from app.records import document_fault, document_sha256
from app.storage.audit import audit
from app.storage.models import (
    AnalysisResult,
    QASession,
    ResultReview,
    User,
    utcnow,
)
from app.storage.repository.base import ConflictError, InvalidError, RepositoryError, get
from app.storage.repository.results import current_result
from app.storage.vocab import ReviewDecision, ReviewState

SIGNOFF_DECISIONS = (ReviewDecision.APPROVE, ReviewDecision.REJECT)
#: A review comment's longest length, in characters.
MAX_COMMENT_CHARS = 2000
_STATE_OF: dict[str | None, ReviewState] = {
    ReviewDecision.APPROVE: ReviewState.APPROVED,
    ReviewDecision.REJECT: ReviewState.REJECTED,
}


class OwnWorkError(RepositoryError):
    """Approving one's own session without the ``may_approve_own`` permission (403)."""


class LockedError(ConflictError):
    """The result already has its sign-off (409)."""


class NoResultError(ConflictError):
    """The session has no result to review (409)."""


class NotIntactError(ConflictError):
    """The result's document does not match its recorded content hash (409): a signature
    would cover content nobody can vouch for."""

    code = "not_intact"


@dataclass(frozen=True)
class SessionReview:
    """A session's review state and, when signed, who signed its current result and when."""

    state: ReviewState
    result_id: int
    by: str | None = None
    at: dt.datetime | None = None


def signoff(s: Session, result_id: int) -> ResultReview | None:
    """The sign-off of a result, if it has one."""
    q = select(ResultReview).where(
        ResultReview.result_id == result_id, ResultReview.decision.in_(SIGNOFF_DECISIONS)
    )
    return s.scalars(q.limit(1)).first()


def review_states(s: Session, session_ids: list[int]) -> dict[int, SessionReview]:
    """The review state of each session that has a current result, in one query."""
    if not session_ids:
        return {}
    rows = s.execute(
        select(
            AnalysisResult.session_id,
            AnalysisResult.id,
            ResultReview.decision,
            ResultReview.user_name,
            ResultReview.at,
        )
        .outerjoin(
            ResultReview,
            and_(
                ResultReview.result_id == AnalysisResult.id,
                ResultReview.decision.in_(SIGNOFF_DECISIONS),
            ),
        )
        .where(AnalysisResult.session_id.in_(session_ids), AnalysisResult.is_current.is_(True))
        .order_by(AnalysisResult.id)
    ).all()
    return {
        sid: SessionReview(_STATE_OF.get(decision, ReviewState.UNREVIEWED), rid, by, at)
        for sid, rid, decision, by, at in rows
    }


def review_condition(state: str) -> Any:
    """A WHERE clause on ``QASession`` for sessions whose current result is in ``state``."""
    if state not in tuple(ReviewState):
        raise InvalidError(
            f"unknown review state {state!r}; expected one of {', '.join(ReviewState)}"
        )
    signed = exists().where(
        ResultReview.result_id == AnalysisResult.id,
        ResultReview.decision.in_(SIGNOFF_DECISIONS)
        if state == ReviewState.UNREVIEWED
        else ResultReview.decision
        == (ReviewDecision.APPROVE if state == ReviewState.APPROVED else ReviewDecision.REJECT),
    )
    current = exists().where(
        AnalysisResult.session_id == QASession.id,
        AnalysisResult.is_current.is_(True),
        ~signed if state == ReviewState.UNREVIEWED else signed,
    )
    return current


def unreviewed_count(s: Session, device_ids: Sequence[int] | None = None) -> int:
    """How many sessions (of ``device_ids``; of every device when None) have a current
    result that awaits its sign-off, in one query.

    Counted from the current results, at most one per session: a scan of the covering
    ``ix_analysis_results_trend`` against the set of signed results, read once. Walking
    the sessions with a correlated ``EXISTS`` per session and per result took about five
    times as long on a ten-year history. Pass None when every device is wanted: the join
    to the sessions is then left out.
    """
    signed = select(ResultReview.result_id).where(ResultReview.decision.in_(SIGNOFF_DECISIONS))
    q = (
        select(func.count())
        .select_from(AnalysisResult)
        .where(AnalysisResult.is_current.is_(True), AnalysisResult.id.not_in(signed))
    )
    if device_ids is not None:
        if not device_ids:
            return 0
        q = q.join(QASession, QASession.id == AnalysisResult.session_id).where(
            QASession.device_id.in_(list(device_ids))
        )
    return s.scalar(q) or 0


def list_reviews(s: Session, session_id: int) -> list[ResultReview]:
    """Every review record of every result of a session, oldest first."""
    q = select(ResultReview).where(ResultReview.session_id == session_id)
    return list(s.scalars(q.order_by(ResultReview.id)))


def is_own_work(sess: QASession, res: AnalysisResult, user: User) -> bool:
    """The user ran the session, or produced the result (a re-analysis of their choosing)."""
    return user.id in (sess.requested_by_id, res.created_by_id)


def _check_comment(comment: str, decision: str) -> str:
    if not isinstance(comment, str):
        raise InvalidError("comment must be a string")
    comment = comment.strip()
    if len(comment) > MAX_COMMENT_CHARS:
        raise InvalidError(f"comment longer than {MAX_COMMENT_CHARS} characters")
    try:
        check_text(comment)
    except ValueError as exc:
        raise InvalidError(f"comment: {exc}") from None
    if decision in (ReviewDecision.REJECT, ReviewDecision.COMMENT) and not comment:
        what = "a rejection needs" if decision == ReviewDecision.REJECT else "a comment needs"
        raise InvalidError(f"{what} some text")
    return comment


def add_review(
    s: Session,
    session_id: int,
    user: User,
    decision: str,
    comment: str = "",
    *,
    result_id: int | None = None,
) -> ResultReview:
    """Record ``decision`` on the session's current result (``result_id``, when given, must
    be it: you sign what you looked at). Roles are the caller's to check."""
    if decision not in tuple(ReviewDecision):
        raise InvalidError(f"decision must be approve, reject or comment, got {decision!r}")
    comment = _check_comment(comment, decision)
    sess = get(s, QASession, session_id)
    res = current_result(s, session_id)
    if res is None:
        raise NoResultError(f"session {session_id} has no result to review (status {sess.status})")
    if result_id is not None and result_id != res.id:
        raise ConflictError(
            f"result {result_id} is not the current result of session {session_id} "
            f"(result {res.id} is); reload and review that one"
        )
    own = is_own_work(sess, res, user)
    content_sha256 = document_sha256(res.document)
    if decision in SIGNOFF_DECISIONS:
        fault = document_fault(res.document, res.content_sha256)
        if fault is not None:
            raise NotIntactError(
                f"result {res.id} of session {session_id} {fault}: its document does not "
                "match its record, so it cannot be signed (trackqa audit verify checks "
                "every record)"
            )
        done = signoff(s, res.id)
        if done is not None:
            raise LockedError(
                f"result {res.id} of session {session_id} is already signed "
                f"({done.decision}d by {done.user_name} at {done.at:%Y-%m-%d %H:%M} UTC); "
                "it is locked: add a comment, or reanalyse for a new result"
            )
        if decision == ReviewDecision.APPROVE and own and not user.may_approve_own:
            raise OwnWorkError(
                f"{user.name} ran session {session_id} or produced its result; approving "
                "your own QA needs the 'may approve own' permission (ask an admin), or "
                "another physicist's review"
            )
    row = ResultReview(
        result_id=res.id,
        session_id=session_id,
        user_id=user.id,
        user_name=user.name,
        user_role=user.role,
        decision=decision,
        comment=comment,
        own_work=own,
        result_sha256=content_sha256,
        at=utcnow(),
    )
    try:
        with s.begin_nested():
            s.add(row)
            s.flush()
    except IntegrityError:
        # Another reviewer signed between our check and our insert.
        raise LockedError(
            f"result {res.id} of session {session_id} was signed by someone else just now"
        ) from None
    audit(
        s,
        f"result.{decision}",
        "session",
        session_id,
        user_id=user.id,
        detail={
            "result_id": res.id,
            "review_id": row.id,
            "comment": comment,
            "own_work": own,
            "result_sha256": row.result_sha256,
        },
    )
    return row
