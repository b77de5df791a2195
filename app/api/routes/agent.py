"""``/api/v1/agent``: the room agent's endpoints (see :mod:`app.jobs.agent`).

Only a room agent's token gets in (:func:`app.api.deps.get_agent_token`), and it reaches
only its own phantom's sessions: another phantom's session answers 404, as if it did not
exist. Every body is bounded and checked (finite numbers, ids and counts in range, frame
blobs decoded with bounded memory); refusals are ``{detail, code}`` JSON.

``agent_id`` names one run of the agent process (a random id it picks at start): the
lease is held by ``agent:<phantom id>:<agent_id>``, so a second agent process on the same
token cannot act on the first one's session.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Path, Request, Response
from fastapi.responses import JSONResponse
from pydantic import AfterValidator, Field, StringConstraints
from starlette.concurrency import run_in_threadpool

from app.api.deps import AgentToken
from app.api.errors import error_response
from app.api.openapi import errors
from app.api.schemas import MAX_ID, Name, Strict
from app.core.text import check_text
from app.jobs.agent import MAX_BLOCK_FRAMES, MAX_BLOCKS, AgentError, AgentSessions, Block
from app.storage.rawcodec import pose_block_fields
from app.storage.vocab import SessionStatus

router = APIRouter(prefix="/agent", tags=["agent"])

AgentId = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9_-]{8,64}$")]
SessionId = Annotated[int, Path(ge=1, le=MAX_ID)]
Seq = Annotated[int, Path(ge=0, lt=MAX_BLOCKS)]
Six = Annotated[list[float], Field(min_length=6, max_length=6)]
#: A block's frames, base64 of the rawcodec blob: 200 000 frames compress far below this.
MAX_BLOB_CHARS = 8_000_000


class AgentIn(Strict):
    agent_id: AgentId


class ClaimIn(AgentIn):
    #: the phantom the agent was started for: a token for another phantom is refused
    phantom: Name


class BlockIn(Strict):
    agent_id: AgentId
    seq: int = Field(ge=0, lt=MAX_BLOCKS)
    pose_id: Name | None = None
    phase: (
        Annotated[str, StringConstraints(min_length=1, max_length=40), AfterValidator(check_text)]
        | None
    ) = None
    intended: Six | None = None
    achieved: Six | None = None
    t_start_s: float | None = None
    t_end_s: float | None = None
    #: why the dwell ended (app.core.dwell.DWELL_END_REASONS), when the move began and settled
    dwell_end: Literal["target", "max_dwell", "lost_tracking", "fixed"] | None = None
    t_move_s: float | None = None
    t_settled_s: float | None = None
    n_frames: int = Field(ge=0, le=MAX_BLOCK_FRAMES)
    #: base64 of the :mod:`app.storage.rawcodec` blob
    frames: str = Field(min_length=1, max_length=MAX_BLOB_CHARS)
    #: SHA-256 (hex) of the decoded blob, so a block damaged in transit is refused
    sha256: Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{64}$")]


class CompleteIn(Strict):
    agent_id: AgentId
    #: ``interrupted``: a restarted agent reports a run its previous process left unfinished
    status: Literal[
        SessionStatus.COMPLETED,
        SessionStatus.ABORTED,
        SessionStatus.FAILED,
        SessionStatus.INTERRUPTED,
    ]
    reason: (
        Annotated[str, StringConstraints(max_length=2000), AfterValidator(check_text)] | None
    ) = None
    n_blocks: int = Field(ge=0, le=MAX_BLOCKS)


def agent_sessions(request: Request) -> AgentSessions:
    """This process's :class:`AgentSessions`, made on first use from the settings."""
    agents = getattr(request.app.state, "agent_sessions", None)
    if agents is None:
        settings = request.app.state.settings
        worker = getattr(request.app.state, "worker", None)
        agents = AgentSessions(
            request.app.state.db,
            None if worker is None else worker.hub,
            lease_ttl_s=settings.agent_lease_ttl_s,
            heartbeat_s=settings.agent_heartbeat_s,
            claim_timeout_s=settings.agent_claim_timeout_s,
        )
        request.app.state.agent_sessions = agents
    return agents


async def _call(fn: Any, *args: Any, **kwargs: Any) -> Any:
    try:
        return await run_in_threadpool(fn, *args, **kwargs)
    except AgentError as exc:
        return error_response(exc.status, exc.detail, exc.code, **exc.extra)


@router.post(
    "/claim",
    summary="Claim the phantom's oldest queued session (204: none)",
    responses={
        204: {"description": "no session of this phantom is waiting"},
        **errors(
            401,
            s403="Not an agent token, or one for another phantom",
            s409="The phantom is run by the server, not by an agent",
        ),
    },
)
async def claim(body: ClaimIn, request: Request, tok: AgentToken) -> Any:
    """The session's id, protocol, geometry, seed and the lease timing to keep."""
    assert tok.phantom_id is not None
    out = await _call(
        agent_sessions(request).claim, tok.phantom_id, body.agent_id, phantom_name=body.phantom
    )
    return Response(status_code=204) if out is None else out


@router.post(
    "/sessions/{session_id}/heartbeat",
    summary="Renew the lease; learn of an abort",
    responses=errors(401, s409="This agent no longer holds the session: stop the phantom"),
)
async def heartbeat(session_id: SessionId, body: AgentIn, request: Request, tok: AgentToken) -> Any:
    assert tok.phantom_id is not None
    return await _call(agent_sessions(request).heartbeat, session_id, tok.phantom_id, body.agent_id)


@router.put(
    "/sessions/{session_id}/blocks/{seq}",
    summary="Upload one block (idempotent)",
    responses={
        201: {"description": "the block is stored"},
        **errors(
            401,
            s409="Another block holds seq, blocks before it are missing "
            "(expected_seq), or this agent no longer holds the session",
        ),
    },
)
async def upload_block(
    session_id: SessionId, seq: Seq, body: BlockIn, request: Request, tok: AgentToken
) -> Any:
    """201 when stored, 200 when this block was stored before (same content); 409 when
    another block holds ``seq`` or blocks before it are missing (``expected_seq``)."""
    assert tok.phantom_id is not None
    if seq != body.seq:
        return error_response(422, f"path seq {seq} != body seq {body.seq}", "validation_error")
    for name in ("t_start_s", "t_end_s", "t_move_s", "t_settled_s"):
        v = getattr(body, name)
        if v is not None and abs(v) > 1e12:
            return error_response(422, f"{name} is out of range", "validation_error")
    for name in ("intended", "achieved"):
        vec = getattr(body, name)
        if vec is not None and any(abs(x) > 1e6 for x in vec):
            return error_response(422, f"{name} is out of range", "validation_error")
    try:
        blob = base64.b64decode(body.frames, validate=True)
    except (binascii.Error, ValueError):
        return error_response(422, "frames is not valid base64", "invalid_frames")
    if hashlib.sha256(blob).hexdigest() != body.sha256:
        return error_response(422, "frames do not match their sha256", "checksum_mismatch")
    block = Block(seq=body.seq, frames_blob=blob, n_frames=body.n_frames, **pose_block_fields(body))
    out = await _call(
        agent_sessions(request).upload, session_id, tok.phantom_id, body.agent_id, block
    )
    if isinstance(out, dict) and out.get("stored"):
        return JSONResponse(out, status_code=201)
    return out


@router.post(
    "/sessions/{session_id}/complete",
    summary="Report the end of the run",
    responses=errors(401, s409="Blocks are missing (n_blocks), or the lease is lost"),
)
async def complete(
    session_id: SessionId, body: CompleteIn, request: Request, tok: AgentToken
) -> Any:
    """``completed`` starts the analysis on the server; 409 ``missing_blocks`` (with the
    server's ``n_blocks``) until every block has been uploaded."""
    assert tok.phantom_id is not None
    return await _call(
        agent_sessions(request).complete,
        session_id,
        tok.phantom_id,
        body.agent_id,
        status=body.status,
        reason=body.reason,
        n_blocks=body.n_blocks,
    )
