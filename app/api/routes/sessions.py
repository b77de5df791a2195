"""``/api/v1/sessions``: run QA sessions, follow them live, read and export their results.

A new session is stored ``queued`` and handed to the background worker, which runs the
acquisition on the phantom and tracker and then the analysis; the request answers 202 at
once. ``GET /sessions/{id}/events`` streams progress as Server-Sent Events until the final
status. The raw data is never changed: re-analysis adds a result, the old one stays.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Sequence
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import PlainTextResponse, StreamingResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.api.deps import DbSession, Operator, Physicist, Viewer
from app.api.errors import ApiError, not_found
from app.api.openapi import errors
from app.api.schemas import (
    Id,
    Limit,
    Offset,
    Page,
    ReanalyzeIn,
    ResultHistoryOut,
    ResultOut,
    ResultSummaryOut,
    SessionCreate,
    SessionOut,
    Timestamp,
)
from app.contracts.result import ResultDocument
from app.core.vocab import VerdictStatus
from app.jobs.analysis import analyze_session
from app.storage import repository as repo
from app.storage.audit import audit
from app.storage.models import AnalysisResult, Device, Phantom, QASession
from app.storage.vocab import ACTIVE_STATUSES, Attachment, ReviewState, SessionSource, SessionStatus

router = APIRouter(prefix="/sessions", tags=["sessions"])

#: A quiet event stream looks the session's status up this often (FastAPI itself sends a
#: keep-alive comment every 15 s).
STATUS_CHECK_S = 5.0


def session_out(db: Session, sessions: Sequence[QASession]) -> list[SessionOut]:
    """Sessions with their current result's verdict, their requester and review state,
    read for the whole page at once (:func:`repo.session_facts`)."""
    facts = repo.session_facts(db, sessions)
    current, names, reviewed = facts.current, facts.user_names, facts.reviews
    out = []
    for s in sessions:
        item = SessionOut.model_validate(s)
        if s.id in current:
            item.result_id, verdict = current[s.id]
            item.verdict = VerdictStatus(verdict)
        if s.id in reviewed:
            rs = reviewed[s.id]
            item.review = rs.state
            item.reviewed_by_name, item.reviewed_at = rs.by, rs.at
        if s.requested_by_id is not None:
            item.requested_by_name = names.get(s.requested_by_id)
        out.append(item)
    return out


def get_session_or_404(db: Session, session_id: int) -> QASession:
    sess = repo.find(db, QASession, session_id)
    if sess is None:
        raise not_found("session", session_id)
    return sess


def _worker(request: Request) -> Any:
    worker = getattr(request.app.state, "worker", None)
    if worker is None:
        raise ApiError(503, "the session worker is not running on this server", "unavailable")
    return worker


@router.post(
    "",
    response_model=SessionOut,
    status_code=202,
    summary="Start a QA session",
    responses=errors(503, s409="The phantom is busy with another session"),
)
def create_session(body: SessionCreate, request: Request, db: DbSession, user: Operator) -> Any:
    """Queue an acquisition and its analysis; 409 while the phantom is busy."""
    from app.jobs.worker import PhantomBusyError

    if repo.find(db, Device, body.device_id) is None:
        raise ApiError(422, f"device {body.device_id} does not exist", "validation_error")
    phantom = repo.find(db, Phantom, body.phantom_id)
    if phantom is None:
        raise ApiError(422, f"phantom {body.phantom_id} does not exist", "validation_error")
    # Checked again: the allow-list may have shrunk since the phantom was registered. An
    # agent-attached phantom's port is opened by its agent, under the agent's allow-list.
    from app.api.routes.phantoms import check_port_url

    if phantom.attachment != Attachment.AGENT:
        check_port_url(request, phantom.port_url, f"phantom {phantom.id} port_url")
    worker = _worker(request)
    if phantom.attachment == Attachment.AGENT:  # queued for the phantom's room agent to claim
        from app.api.routes.agent import agent_sessions

        start = agent_sessions(request).queue
    else:
        start = worker.start_acquisition
    db.commit()  # the connection goes back to the pool while the worker uses its own
    try:
        sess = start(
            device_id=body.device_id,
            phantom_id=body.phantom_id,
            protocol_name=body.protocol,
            protocol_version=body.protocol_version,
            profile_name=body.profile,
            profile_version=body.profile_version,
            conditions=body.conditions,
            analysis_options={"method": body.method, "reference": body.reference},
            requested_by_id=user.id,
        )
    except PhantomBusyError as exc:
        raise ApiError(409, str(exc), "busy") from None
    except repo.NotFoundError as exc:
        raise ApiError(422, str(exc), "validation_error") from None
    return session_out(db, [get_session_or_404(db, sess.id)])[0]


@router.get("", response_model=Page[SessionOut], summary="List sessions, newest first")
def list_sessions(
    db: DbSession,
    _: Viewer,
    device_id: Id | None = None,
    phantom_id: Id | None = None,
    status: Annotated[list[SessionStatus] | None, Query()] = None,
    source: SessionSource | None = None,
    review: ReviewState | None = None,
    verdict: VerdictStatus | None = None,
    from_: Annotated[Timestamp | None, Query(alias="from")] = None,
    to: Timestamp | None = None,
    limit: Limit = 50,
    offset: Offset = 0,
) -> dict[str, Any]:
    """Filters: device, phantom, status (repeatable), source, ``from`` ≤ created < ``to``,
    ``review`` (the current result's review state: ``review=unreviewed`` is the queue
    of results waiting for sign-off) and ``verdict`` (the current result's verdict)."""
    page = repo.list_sessions(
        db,
        device_id=device_id,
        phantom_id=phantom_id,
        status=status or None,
        since=from_,
        until=to,
        source=source,
        review=review,
        verdict=verdict,
        limit=limit,
        offset=offset,
    )
    return {
        "items": session_out(db, page.items),
        "total": page.total,
        "limit": page.limit,
        "offset": page.offset,
    }


@router.get("/{session_id}", response_model=SessionOut, summary="Status and progress")
def get_session(session_id: Id, db: DbSession, _: Viewer) -> Any:
    return session_out(db, [get_session_or_404(db, session_id)])[0]


@router.post(
    "/{session_id}/abort",
    response_model=SessionOut,
    summary="Stop safely, keep data",
    responses=errors(503, s409="The session has already finished"),
)
def abort_session(session_id: Id, request: Request, db: DbSession, user: Operator) -> Any:
    """Stops the phantom; the frames recorded so far stay with the session (``aborted``)."""
    get_session_or_404(db, session_id)
    worker = _worker(request)
    db.commit()  # no connection held while the worker records the abort and waits
    worker.abort(session_id, reason=f"aborted by {user.name}")
    # Whichever process runs the session stops it within a heartbeat.
    worker.wait_final(session_id, timeout_s=10.0)
    audit(db, "session.abort", "session", session_id, user_id=user.id)
    db.commit()
    db.expire_all()
    return session_out(db, [get_session_or_404(db, session_id)])[0]


# --------------------------------------------------------------------------- events


async def _subscription(session_id: Id, request: Request, _: Viewer) -> AsyncIterator[Any]:
    """The session's events, subscribed on this loop; 404 before the stream starts."""
    worker = _worker(request)
    loop = asyncio.get_running_loop()
    try:
        sub = await run_in_threadpool(worker.subscribe, session_id, loop)
    except repo.NotFoundError:
        raise not_found("session", session_id) from None
    try:
        yield sub
    finally:
        sub.close()


@router.get(
    "/{session_id}/events",
    summary="Server-Sent Events of progress, ending with the final status",
    response_class=EventSourceResponse,
    responses={**errors(503)},
)
async def session_events(
    session_id: Id, request: Request, sub: Annotated[Any, Depends(_subscription)]
) -> AsyncIterator[ServerSentEvent]:
    """``event: progress`` (``phase``, ``k`` of ``n``, ``pose_id``, ``eta_s``,
    ``elapsed_s``) while it runs, ``event: status`` on each status change, and a final
    ``event: status`` (``completed``/``failed``/``aborted``/``interrupted`` with ``reason``,
    ``result_id`` and ``verdict``) after which the stream ends. A finished session's
    stream holds just that final event.

    The stream waits on the in-process broker and holds no database connection meanwhile;
    after ``STATUS_CHECK_S`` without an event it looks the status up once (a short query),
    so that it ends even if it missed an event."""
    from app.jobs.events import FINAL_STATUSES

    service = _worker(request).service
    yield ServerSentEvent(retry=2000)
    try:
        while True:
            ev = await sub.next_event(timeout_s=STATUS_CHECK_S)
            if ev is None:
                snap = await run_in_threadpool(service.snapshot, session_id)
                if snap["status"] not in FINAL_STATUSES:
                    continue
                ev = snap
            kind = ev.get("type", "status")
            data = {k: v for k, v in ev.items() if k != "type"}
            if kind == "status" and data.get("status") in FINAL_STATUSES:
                final = await run_in_threadpool(service.snapshot, session_id)
                final.pop("type", None)
                yield ServerSentEvent(event="status", data={**data, **final})
                return
            if kind == "progress":
                data.setdefault("status", SessionStatus.RUNNING)
            yield ServerSentEvent(event=kind, data=data)
    finally:
        sub.close()


# --------------------------------------------------------------------------- results


@router.get(
    "/{session_id}/result",
    summary="The current result document",
    response_model=ResultDocument,
)
def get_result(session_id: Id, db: DbSession, _: Viewer) -> Response:
    """The same JSON document as ``trackqa analyze --json``."""
    # The stored JSON text as it is: decoding and re-encoding ~100 kB is not needed. A
    # returned Response is not re-validated; the model documents it (and the schema tests
    # check real answers against it).
    document = repo.current_document_json(db, session_id)
    if document is None:
        sess = get_session_or_404(db, session_id)
        raise ApiError(
            404, f"session {session_id} has no result yet (status {sess.status})", "no_result"
        )
    return Response(document, media_type="application/json")


@router.get(
    "/{session_id}/results",
    response_model=list[ResultSummaryOut],
    summary="Every analysis of this session, oldest first",
)
def list_results(session_id: Id, db: DbSession, _: Viewer) -> list[AnalysisResult]:
    get_session_or_404(db, session_id)
    return repo.list_results(db, session_id)


@router.get(
    "/{session_id}/history",
    response_model=list[ResultHistoryOut],
    summary="Every analysis of this session with who, when, how and why, oldest first",
)
def result_history(session_id: Id, db: DbSession, _: Viewer) -> Any:
    from app.storage.repository import result_history as history

    get_session_or_404(db, session_id)
    return history(db, session_id)


@router.get(
    "/{session_id}/results/{result_id}",
    response_model=ResultOut,
    response_model_exclude_unset=True,
    summary="One analysis",
)
def get_one_result(session_id: Id, result_id: Id, db: DbSession, _: Viewer) -> AnalysisResult:
    res = repo.find(db, AnalysisResult, result_id)
    if res is None or res.session_id != session_id:
        raise not_found(f"result of session {session_id}", result_id)
    return res


@router.post(
    "/{session_id}/reanalyze",
    response_model=ResultOut,
    response_model_exclude_unset=True,
    status_code=201,
    summary="Analyse the stored raw data again; the old result stays",
    responses=errors(s409="The session is still running"),
)
def reanalyze(
    session_id: Id, db: DbSession, user: Physicist, body: ReanalyzeIn | None = None
) -> AnalysisResult:
    body = body or ReanalyzeIn()
    sess = get_session_or_404(db, session_id)
    if sess.status in ACTIVE_STATUSES:
        raise ApiError(409, f"session {session_id} is still {sess.status}", "conflict")
    res = analyze_session(
        db,
        session_id,
        method=body.method,
        reference=body.reference,
        profile_name=body.profile,
        profile_version=body.profile_version,
        created_by_id=user.id,
    )
    audit(
        db,
        "session.reanalyze",
        "session",
        session_id,
        user_id=user.id,
        detail={
            "result_id": res.id,
            "method": res.method,
            "profile": f"{res.profile_name}@{res.profile_version}",
            "reference": res.reference,
            "reason": body.reason or None,
        },
    )
    db.commit()
    return res


# --------------------------------------------------------------------------- exports


def _csv_headers(filename: str) -> dict[str, str]:
    return {"Content-Disposition": f'attachment; filename="{filename}"'}


def _frames_csv_stream(database: Any, block_ids: list[int], optional: tuple[str, ...]) -> Any:
    """``frames.csv`` one raw block at a time: memory does not grow with the session."""
    from app.importers.csvfiles import frames_csv_columns, frames_csv_rows

    yield (",".join(frames_csv_columns(optional)) + "\n").encode()
    for bid in block_ids:
        with database.session() as db:
            frames = repo.block_frames(db, bid)
        if frames is None:
            continue
        for chunk in frames_csv_rows(frames, optional):
            yield chunk.encode()


@router.get(
    "/{session_id}/frames.csv",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/csv": {}}}},
    summary="Every raw tracker frame, as frames.csv (streamed)",
)
def export_frames(session_id: Id, request: Request, db: DbSession, _: Viewer) -> StreamingResponse:
    get_session_or_404(db, session_id)
    block_ids, optional = repo.frame_blocks(db, session_id)
    db.close()  # give the connection back: each block is read with a connection of its own
    return StreamingResponse(
        _frames_csv_stream(request.app.state.db, block_ids, optional),
        media_type="text/csv; charset=utf-8",
        headers=_csv_headers(f"session-{session_id}-frames.csv"),
    )


@router.get(
    "/{session_id}/poses.csv",
    response_class=PlainTextResponse,
    responses={200: {"content": {"text/csv": {}}}},
    summary="The phantom poses and dwell windows, as poses.csv",
)
def export_poses(session_id: Id, db: DbSession, _: Viewer) -> PlainTextResponse:
    """Text cells a spreadsheet would run as a formula (``=``, ``+``, ``-``, ``@``, tab, CR
    first) are prefixed with ``'``; numbers are written as numbers."""
    from app.importers.csvfiles import poses_csv_text

    get_session_or_404(db, session_id)
    poses = repo.load_poses(db, session_id)
    return PlainTextResponse(
        poses_csv_text(poses, for_spreadsheet=True),
        media_type="text/csv; charset=utf-8",
        headers=_csv_headers(f"session-{session_id}-poses.csv"),
    )
