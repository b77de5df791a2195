"""Request and response bodies of the REST API (pydantic v2).

Inputs are strict: unknown fields are refused, numbers must be finite (JSON ``NaN`` and
``Infinity`` are refused), strings are bounded and may not carry control characters, and
free-form objects (conditions, mappings, geometry) are bounded in size and depth.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Generic, Literal, TypeVar

from annotated_types import GroupedMetadata
from pydantic import (
    AfterValidator,
    AliasChoices,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    StringConstraints,
    model_validator,
)

from app.contracts.result import ResultDocument
from app.core.text import check_text
from app.core.vocab import CalibrationMethod, DeviceKind, Reference, VerdictStatus
from app.storage.vocab import (
    Attachment,
    ReviewDecision,
    ReviewState,
    Role,
    SessionSource,
    SessionStatus,
    TokenKind,
)

T = TypeVar("T")

_MAX_FREE_JSON_BYTES = 16_384
_MAX_DEPTH = 6
#: Longest string inside a free-form object or a definition, and longest key.
MAX_TEXT_CHARS = 10_000
MAX_KEY_CHARS = 200


def _finite_json(value: Any, depth: int = 0) -> Any:
    """Check a free-form JSON value: bounded depth and strings, finite numbers, clean text.

    The depth is checked on the way down, so a deeply nested value is refused at the
    first level past the limit, never by a RecursionError.
    """
    if depth > _MAX_DEPTH:
        raise ValueError(f"nested deeper than {_MAX_DEPTH} levels")
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError("numbers must be finite (no NaN or Infinity)")
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise ValueError("object keys must be strings")
            if len(k) > MAX_KEY_CHARS:
                raise ValueError(f"object key longer than {MAX_KEY_CHARS} characters")
            check_text(k)
            _finite_json(v, depth + 1)
    elif isinstance(value, list):
        for v in value:
            _finite_json(v, depth + 1)
    elif isinstance(value, str):
        if len(value) > MAX_TEXT_CHARS:
            raise ValueError(f"string longer than {MAX_TEXT_CHARS} characters")
        check_text(value)
    return value


def _bounded_object(value: dict[str, Any]) -> dict[str, Any]:
    _finite_json(value)
    if len(json.dumps(value)) > _MAX_FREE_JSON_BYTES:
        raise ValueError(f"object larger than {_MAX_FREE_JSON_BYTES} bytes")
    return value


# The schema states what the validators refuse, so clients (and fuzzers) can know it:
# no control characters but tab/CR/LF; a name has a non-space. (Lone surrogates cannot
# be written in a JSON Schema pattern; UTF-8 text cannot carry them anyway.)
_TEXT_CHARS = "[^\\x00-\\x08\\x0b\\x0c\\x0e-\\x1f\\x7f]"
TEXT_PATTERN = f"^{_TEXT_CHARS}*$"
NAME_PATTERN = f"^\\s*[^\\s\\x00-\\x1f\\x7f]{_TEXT_CHARS}*$"
_TEXT_SCHEMA = Field(json_schema_extra={"pattern": TEXT_PATTERN})
_NAME_SCHEMA = Field(json_schema_extra={"pattern": NAME_PATTERN})


def _at_most(n: int) -> BeforeValidator:
    """Bound the length as sent (``max_length`` alone counts after stripping spaces)."""

    def check(value: Any) -> Any:
        if isinstance(value, str) and len(value) > n:
            raise ValueError(f"at most {n} characters")
        return value

    return BeforeValidator(check)


@dataclass(frozen=True)
class _Text(GroupedMetadata):
    """A stripped, clean string of at most ``max_chars`` characters as sent; a ``name``
    is not empty and has a non-space (the schema's pattern says so)."""

    max_chars: int
    name: bool = False

    def __iter__(self) -> Iterator[Any]:
        yield _at_most(self.max_chars)
        yield StringConstraints(
            strip_whitespace=True, min_length=1 if self.name else None, max_length=self.max_chars
        )
        yield AfterValidator(check_text)
        yield _NAME_SCHEMA if self.name else _TEXT_SCHEMA


Name = Annotated[str, _Text(100, name=True)]
ShortText = Annotated[str, _Text(100)]
#: A reason or comment of a few sentences.
ReasonText = Annotated[str, _Text(500)]
UrlText = Annotated[str, _Text(300, name=True)]


FreeObject = Annotated[dict[str, Any], AfterValidator(_bounded_object)]

#: Ids and offsets fit every engine's INTEGER column: SQLite's is 64-bit, PostgreSQL's is
#: 32-bit, and a larger number in a query is an overflow (a 500), not a miss.
MAX_ID = 2**31 - 1
#: The most rows one page of a list returns.
MAX_LIMIT = 500
Id = Annotated[int, Field(ge=1, le=MAX_ID, description="a row id")]
Offset = Annotated[int, Field(ge=0, le=MAX_ID, description="rows to skip")]
#: The rows one page holds (the default is the route's: ``limit: Limit = 100``).
Limit = Annotated[int, Field(ge=1, le=MAX_LIMIT)]
Version = Annotated[int, Field(ge=1, le=MAX_ID)]


#: A clean string for a query or path parameter (a NUL reached PostgreSQL as a 500); give
#: its length with ``Query(max_length=...)``.
SafeText = Annotated[str, AfterValidator(check_text), _TEXT_SCHEMA]
#: A catalogue name in a path.
NameParam = Annotated[
    str, StringConstraints(min_length=1, max_length=100), AfterValidator(check_text), _TEXT_SCHEMA
]


def _representable(value: dt.datetime) -> dt.datetime:
    """Naive means UTC; refuse times whose UTC form leaves the calendar (year 1..9999)."""
    try:
        if value.tzinfo is not None:
            value.astimezone(dt.UTC)
        else:
            value.replace(tzinfo=dt.UTC).astimezone(dt.UTC)
    except OverflowError:
        raise ValueError("date and time out of range once converted to UTC") from None
    return value


def _iso_datetime(value: Any) -> Any:
    """Only an ISO 8601 date(-time) string; pydantic alone would read ``0.5`` as Unix time."""
    if isinstance(value, str) and not re.match(r"\d{4}-\d{2}-\d{2}", value):
        raise ValueError("expected an ISO 8601 date-time such as 2026-01-31T12:00:00Z")
    return value


Timestamp = Annotated[dt.datetime, BeforeValidator(_iso_datetime), AfterValidator(_representable)]
#: The analysis method, by the name the API has always used.
Method = CalibrationMethod


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Patch(Strict):
    """A PATCH body: absent fields stay as they are, and ``null`` is accepted only for the
    fields in ``nullable_fields`` (the nullable columns); elsewhere it would reach a NOT
    NULL column."""

    nullable_fields: ClassVar[frozenset[str]] = frozenset()

    @model_validator(mode="after")
    def _no_null_for_required(self) -> Patch:
        for name in sorted(self.model_fields_set):
            if getattr(self, name) is None and name not in self.nullable_fields:
                raise ValueError(f"{name!r} cannot be null; leave it out to keep its value")
        return self


class Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class Page(Out, Generic[T]):
    items: list[T]
    total: int
    limit: int
    offset: int


# --------------------------------------------------------------------------- devices


class DeviceIn(Strict):
    name: Name
    kind: DeviceKind
    vendor: ShortText = ""
    model: ShortText = ""
    serial: ShortText = ""
    room: ShortText = ""
    active: StrictBool = True
    tracker_source: UrlText | None = Field(
        default=None, description="e.g. sim:polaris-like or igtl://host:18944/ToolToTracker"
    )
    axis_mapping: FreeObject | None = None
    qa_frequency_days: int | None = Field(default=None, ge=1, le=3660)
    default_phantom_id: Id | None = Field(default=None, description="the run form's phantom")
    default_protocol_name: Name | None = Field(default=None, description="the run form's protocol")
    default_profile_name: Name | None = Field(default=None, description="the run form's profile")


class DevicePatch(Patch):
    nullable_fields: ClassVar[frozenset[str]] = frozenset(
        {"tracker_source", "axis_mapping", "qa_frequency_days", "default_phantom_id",
         "default_protocol_name", "default_profile_name"}
    )  # fmt: skip
    name: Name | None = None
    kind: DeviceKind | None = None
    vendor: ShortText | None = None
    model: ShortText | None = None
    serial: ShortText | None = None
    room: ShortText | None = None
    active: StrictBool | None = None
    tracker_source: UrlText | None = None
    axis_mapping: FreeObject | None = None
    qa_frequency_days: int | None = Field(default=None, ge=1, le=3660)
    default_phantom_id: Id | None = None
    default_protocol_name: Name | None = None
    default_profile_name: Name | None = None


class DeviceOut(Out):
    id: int
    name: str
    kind: DeviceKind
    vendor: str
    model: str
    serial: str
    room: str
    active: bool
    tracker_source: str | None
    axis_mapping: dict[str, Any] | None
    qa_frequency_days: int | None
    created_at: dt.datetime
    default_phantom_id: int | None = None
    default_protocol_name: str | None = None
    default_profile_name: str | None = None


# --------------------------------------------------------------------------- phantoms


class PhantomIn(Strict):
    name: Name
    driver: Name = "hexapod"
    port_url: UrlText = Field(description="sim://, /dev/ttyUSB0, socket://host:port")
    geometry: FreeObject | None = None
    active: StrictBool = True
    #: ``agent``: a room agent beside the phantom runs its sessions (``trackqa agent``)
    attachment: Attachment = Attachment.SERVER


class PhantomPatch(Patch):
    nullable_fields: ClassVar[frozenset[str]] = frozenset({"geometry"})
    name: Name | None = None
    driver: Name | None = None
    port_url: UrlText | None = None
    geometry: FreeObject | None = None
    active: StrictBool | None = None
    attachment: Attachment | None = None


class PhantomOut(Out):
    id: int
    name: str
    driver: str
    port_url: str
    geometry: dict[str, Any] | None
    active: bool
    created_at: dt.datetime
    attachment: Attachment = Attachment.SERVER
    agent_seen_at: dt.datetime | None = None


# --------------------------------------------------------------------------- protocols, profiles


class VersionedOut(Out):
    name: str
    version: int
    builtin: bool
    definition: dict[str, Any]
    created_at: dt.datetime | None = None


# --------------------------------------------------------------------------- sessions


class SessionCreate(Strict):
    device_id: Id
    phantom_id: Id
    protocol: Name = "daily-quick"
    protocol_version: Version | None = None
    profile: Name = "srs"
    profile_version: Version | None = None
    method: Method = Method.JOINT
    reference: Reference = Field(
        default=Reference.ACHIEVED,
        description="measure against the achieved pose (encoder read-back) or the command",
    )
    conditions: FreeObject = Field(
        default_factory=dict, description='e.g. {"room_lights": "off", "notes": "after service"}'
    )


class ReanalyzeIn(Strict):
    method: Method | None = None
    reference: Reference | None = None
    profile: Name | None = None
    profile_version: Version | None = None
    #: why the session is analysed again; kept in the audit log and the result history
    reason: ReasonText | None = None


class SessionOut(Out):
    id: int
    device_id: int
    phantom_id: int | None
    protocol_name: str | None
    protocol_version: int | None
    profile_name: str
    profile_version: int
    requested_by_id: int | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    conditions: dict[str, Any]
    analysis_options: dict[str, Any]
    status: SessionStatus
    failure_reason: str | None
    progress: dict[str, Any] | None
    source: SessionSource
    idempotency_key: str | None = None
    requested_by_name: str | None = None
    verdict: VerdictStatus | None = None
    result_id: int | None = None
    #: the current result's review state; null while the session has no result
    review: ReviewState | None = None
    reviewed_by_name: str | None = None
    reviewed_at: dt.datetime | None = None


#: Free text of a review: bounded, valid Unicode, no control characters but tab/newline.
ReviewText = Annotated[
    str,
    StringConstraints(strip_whitespace=True, max_length=2000),
    AfterValidator(check_text),
]


class ReviewIn(Strict):
    decision: Literal[ReviewDecision.APPROVE, ReviewDecision.REJECT]
    comment: ReviewText = Field(default="", description="required when rejecting")
    result_id: Id | None = Field(
        default=None, description="the result you reviewed; 409 if it is no longer current"
    )


class CommentIn(Strict):
    comment: ReviewText
    result_id: Id | None = None


class ReviewOut(Out):
    id: int
    result_id: int
    session_id: int
    user_id: int
    user_name: str
    user_role: Role
    decision: ReviewDecision
    comment: str
    own_work: bool
    result_sha256: str | None
    at: dt.datetime


class ResultSummaryOut(Out):
    id: int
    session_id: int
    created_at: dt.datetime
    created_by_id: int | None
    software_version: str
    method: CalibrationMethod
    reference: Reference
    verdict_status: VerdictStatus
    profile_name: str
    profile_version: int
    is_current: bool
    summary: dict[str, Any]
    #: SHA-256 of the canonical JSON of the document without this key (docs/records.md)
    content_sha256: str | None = None


class ResultHistoryOut(Out):
    """One analysis of a session, as the result page's history lists it."""

    id: int
    session_id: int
    created_at: dt.datetime
    created_by_id: int | None
    created_by_name: str | None
    method: str
    reference: str
    profile_name: str
    profile_version: int
    verdict_status: str
    software_version: str
    #: the current result: the one the result page and ``GET /sessions/{id}/result`` show
    is_current: bool
    content_sha256: str | None
    #: the reason given for a reanalysis (null for the first analysis)
    reason: str | None


class ResultOut(ResultSummaryOut):
    document: ResultDocument
    #: The protocol and profile the result was computed with (stored as a reference to
    #: an immutable version, or as a copy when it is not one).
    protocol_snapshot: dict[str, Any] | None = Field(
        validation_alias=AliasChoices("protocol_definition", "protocol_snapshot")
    )
    profile_snapshot: dict[str, Any] = Field(
        validation_alias=AliasChoices("profile_definition", "profile_snapshot")
    )


# --------------------------------------------------------------------------- users, tokens, audit


class UserIn(Strict):
    name: Name
    role: Role
    token_name: ShortText | None = None


class UserPatch(Patch):
    role: Role | None = None
    active: StrictBool | None = None
    may_approve_own: StrictBool | None = Field(
        default=None, description="may approve sessions this user ran (off by default)"
    )


class UserOut(Out):
    id: int
    name: str
    role: Role
    active: bool
    may_approve_own: bool = False
    created_at: dt.datetime


class TokenIn(Strict):
    user_id: Id
    name: ShortText | None = None
    expires_in_days: int | None = Field(default=None, ge=1, le=3660)


class TokenOut(Out):
    id: int
    user_id: int
    prefix: str
    kind: TokenKind
    name: str | None
    created_at: dt.datetime
    expires_at: dt.datetime | None
    last_used_at: dt.datetime | None
    revoked_at: dt.datetime | None


class TokenCreated(BaseModel):
    token: str = Field(description="the secret; shown once, stored only as a hash")
    info: TokenOut


class UserCreated(BaseModel):
    user: UserOut
    token: str


class AuditOut(Out):
    id: int
    at: dt.datetime
    user_id: int | None
    action: str
    entity: str
    entity_id: str | None
    detail: dict[str, Any]


Password = Annotated[
    str, StringConstraints(min_length=1, max_length=200), AfterValidator(check_text), _TEXT_SCHEMA
]


class LoginIn(Strict):
    """Either ``token`` (a one-time login link's or an API token), or ``username`` and
    ``password``."""

    token: (
        Annotated[
            str,
            StringConstraints(min_length=1, max_length=200),
            AfterValidator(check_text),
            _TEXT_SCHEMA,
        ]
        | None
    ) = None
    username: Name | None = None
    password: Password | None = None

    @model_validator(mode="after")
    def _one_way(self) -> LoginIn:
        by_password = self.username is not None or self.password is not None
        if self.token is not None and by_password:
            raise ValueError("send either a token, or a user name and password, not both")
        if self.token is None and (self.username is None or self.password is None):
            raise ValueError("send a token, or a user name and a password")
        return self


#: A new password: 10 to 200 characters (app.storage.users also refuses the user name).
NewPassword = Annotated[
    str, StringConstraints(min_length=10, max_length=200), AfterValidator(check_text), _TEXT_SCHEMA
]


class PasswordIn(Strict):
    """A new password (10 to 200 characters); ``null`` removes password sign-in."""

    password: NewPassword | None


class MeOut(BaseModel):
    id: int
    name: str
    role: Role
    auth: Literal["bearer", "cookie"]
