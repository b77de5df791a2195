"""Review and sign-off of a session's current result, and the session's PDF report.

* ``POST /sessions/{id}/review`` ``{"decision": "approve" | "reject", "comment": "…"}``:
  physicists and admins; 409 when the current result is already signed (it is locked) or
  the session has no result; 403 when approving your own session without the user's
  ``may_approve_own`` permission.
* ``POST /sessions/{id}/comments``: a note appended to the current result, signed or not
  (operators and up). Nothing is ever edited.
* ``GET /sessions/{id}/reviews``: every record of every result, oldest first.
* ``GET /sessions/{id}/report.pdf``: the report of the current result (see app.reports).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from app.api.deps import DbSession, Operator, Physicist, Viewer, audit_refusal
from app.api.errors import ApiError, not_found
from app.api.openapi import errors
from app.api.routes.sessions import get_session_or_404
from app.api.schemas import CommentIn, Id, ReviewIn, ReviewOut
from app.storage import repository as repo
from app.storage.models import Device, Phantom, ResultReview, User

router = APIRouter(prefix="/sessions", tags=["review and reports"])


def _record(
    db: DbSession, request: Request, session_id: int, user: User, decision: str, body: Any
) -> Any:
    try:
        row = repo.add_review(
            db, session_id, user, decision, body.comment, result_id=body.result_id
        )
    except repo.NotFoundError:
        raise not_found("session", session_id) from None
    except repo.OwnWorkError as exc:
        audit_refusal(db, request, user, "approving own session", session_id=session_id)
        raise ApiError(403, str(exc), "own_session") from None
    except repo.LockedError as exc:
        raise ApiError(409, str(exc), "locked") from None
    except repo.NoResultError as exc:
        raise ApiError(409, str(exc), "no_result") from None
    except repo.ConflictError as exc:  # and NotIntactError, "not_intact"
        raise ApiError(409, str(exc), exc.code) from None
    except repo.InvalidError as exc:
        raise ApiError(422, str(exc), "validation_error") from None
    db.commit()
    return row


@router.post(
    "/{session_id}/review",
    response_model=ReviewOut,
    status_code=201,
    summary="Approve or reject the current result (sign-off)",
    responses=errors(
        s403="A role below physicist, or approving your own session without the permission",
        s409="The current result is already signed (locked), is not the one named, or the "
        "session has no result",
    ),
)
def review_session(
    session_id: Id, body: ReviewIn, request: Request, db: DbSession, user: Physicist
) -> Any:
    """A rejection needs a comment. The signed result is locked; a reanalysis makes a new
    result that needs its own review."""
    return _record(db, request, session_id, user, body.decision, body)


@router.post(
    "/{session_id}/comments",
    response_model=ReviewOut,
    status_code=201,
    summary="Append a comment to the current result",
    responses=errors(s409="The session has no result, or the one named is not current"),
)
def comment_session(
    session_id: Id, body: CommentIn, request: Request, db: DbSession, user: Operator
) -> Any:
    return _record(db, request, session_id, user, "comment", body)


@router.get(
    "/{session_id}/reviews",
    response_model=list[ReviewOut],
    summary="Every review record of this session's results, oldest first",
)
def list_session_reviews(session_id: Id, db: DbSession, _: Viewer) -> list[ResultReview]:
    get_session_or_404(db, session_id)
    return repo.list_reviews(db, session_id)


@router.get(
    "/{session_id}/report.pdf",
    response_class=Response,
    responses={200: {"content": {"application/pdf": {}}}},
    summary="The session's report as a PDF",
)
def session_report(session_id: Id, request: Request, db: DbSession, _: Viewer) -> Response:
    from app.reports.pdf import ReportContext, Review, pdf_bytes

    sess = get_session_or_404(db, session_id)
    res = repo.current_result(db, session_id)
    if res is None:
        raise ApiError(
            404, f"session {session_id} has no result yet (status {sess.status})", "no_result"
        )
    device = repo.find(db, Device, sess.device_id)
    phantom = repo.find(db, Phantom, sess.phantom_id) if sess.phantom_id is not None else None
    operator = (
        repo.find(db, User, sess.requested_by_id) if sess.requested_by_id is not None else None
    )
    records = [r for r in repo.list_reviews(db, session_id) if r.result_id == res.id]
    settings = getattr(request.app.state, "settings", None)
    document = dict(res.document)
    ctx = ReportContext(
        site=getattr(settings, "site_name", "") or "",
        device=device.name if device else f"device {sess.device_id}",
        device_kind=device.kind if device else "",
        vendor_model=" ".join(x for x in (device.vendor, device.model) if x) if device else "",
        serial=device.serial if device else "",
        room=device.room if device else "",
        phantom=phantom.name if phantom else "",
        session_id=sess.id,
        result_id=res.id,
        session_time=sess.started_at or sess.created_at,
        operator=operator.name if operator else "",
        source=sess.source,
        conditions={k: v for k, v in (sess.conditions or {}).items() if isinstance(v, str)},
        reviews=[
            Review(r.decision, r.user_name, r.at, r.comment, r.user_role, r.own_work)
            for r in records
        ],
    )
    # Everything is read: give the connection back before the CPU-bound rendering.
    db.close()
    body = pdf_bytes(document, ctx)
    return Response(
        body,
        media_type="application/pdf",
        headers={
            "Content-Disposition": f'attachment; filename="session-{session_id}-report.pdf"',
            "Cache-Control": "no-store",
        },
    )
