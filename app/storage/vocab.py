"""The records' vocabulary: one :class:`~enum.StrEnum` per value set of a stored column.

The database keeps these as plain strings (checked by the repository); the members are
``str``, so a value read back compares equal to its member. The API schemas use the same
enums, so the OpenAPI schema lists each set, and the frontend's ``js/vocab.js`` is
generated from that schema (``trackqa schema vocab-js``; a test keeps it in sync).
The analysis's own sets (axes, phases, verdicts) live in :mod:`app.core.vocab`.
"""

from __future__ import annotations

from typing import Any

from app.core.vocab import DeviceKind, Vocab

__all__ = [
    "ACTIVE_STATUSES",
    "TERMINAL_STATUSES",
    "Attachment",
    "DeviceKind",
    "ReviewDecision",
    "ReviewState",
    "Role",
    "SessionSource",
    "SessionStatus",
    "TokenKind",
]


class SessionStatus(Vocab):
    """A session's life: ``queued → running → analyzing → completed``, or it ends early."""

    QUEUED = "queued"
    RUNNING = "running"
    ANALYZING = "analyzing"
    COMPLETED = "completed"
    FAILED = "failed"
    ABORTED = "aborted"
    INTERRUPTED = "interrupted"

    @classmethod
    def __get_pydantic_json_schema__(cls, core_schema: Any, handler: Any) -> dict[str, Any]:
        # Publishes which statuses end a session, so clients need not spell them again.
        schema: dict[str, Any] = handler(core_schema)
        schema["x-terminal"] = [s.value for s in TERMINAL_STATUSES]
        return schema


#: Statuses of a session whose job is (or was, if the process died) still going.
ACTIVE_STATUSES: tuple[SessionStatus, ...] = (
    SessionStatus.QUEUED,
    SessionStatus.RUNNING,
    SessionStatus.ANALYZING,
)
#: Statuses a session ends in.
TERMINAL_STATUSES: tuple[SessionStatus, ...] = tuple(
    s for s in SessionStatus if s not in ACTIVE_STATUSES
)


class SessionSource(Vocab):
    """Where a session's raw data came from."""

    ACQUISITION = "acquisition"
    IMPORT = "import"


class Role(Vocab):
    """A user's role, from least to most privileged (each may do what those before may)."""

    VIEWER = "viewer"
    OPERATOR = "operator"
    PHYSICIST = "physicist"
    ADMIN = "admin"


class TokenKind(Vocab):
    """An API token (for scripts), a one-time login token, or a browser cookie's token."""

    API = "api"
    LOGIN = "login"
    COOKIE = "cookie"


class Attachment(Vocab):
    """Who runs a phantom's sessions: the server's own worker, or a room agent beside it."""

    SERVER = "server"
    AGENT = "agent"


class ReviewDecision(Vocab):
    """What a review record says: a sign-off (approve or reject) or a note appended later."""

    APPROVE = "approve"
    REJECT = "reject"
    COMMENT = "comment"


class ReviewState(Vocab):
    """A session's review state, derived from its current result's sign-off."""

    UNREVIEWED = "unreviewed"
    APPROVED = "approved"
    REJECTED = "rejected"
