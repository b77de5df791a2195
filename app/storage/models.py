"""The database schema: SQLAlchemy 2 typed ORM models.

Design rules:

* **Raw data is immutable.** A :class:`PoseBlock` (one pose's six-vectors plus every tracker
  frame received since the previous pose, as one binary blob) is written once and never
  updated; the ORM refuses it (see :mod:`app.storage.hooks`) and a database
  trigger does too.
* **Results are versioned.** Re-analysis adds a new :class:`AnalysisResult` for the same
  session and flips ``is_current``; old results stay, with snapshots of the protocol and
  tolerance profile they were judged with. ``is_current`` is the only column that ever
  changes, and a partial unique index keeps one current result per session.
* **The audit log is append-only and hash-chained** (:mod:`app.storage.audit`).
* Raw blocks, results and audit events are never deleted: the ORM refuses, and database
  triggers refuse ``UPDATE``, ``DELETE``, SQLite's ``REPLACE`` and PostgreSQL's
  ``TRUNCATE`` (migration 0002; see docs/records.md).
* Timestamps are timezone-aware UTC everywhere (:class:`UTCDateTime`), on SQLite as well.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Double,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

from app.core.vocab import Phase, Reference
from app.storage.vocab import Attachment, SessionSource, SessionStatus, TokenKind

# The value sets are spelt once, in app.storage.vocab and app.core.vocab; the database keeps
# them as plain strings, checked by the repository.

# Deterministic constraint names, so that migrations can address them on every dialect.
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """A timezone-aware UTC datetime on every backend.

    SQLite has no time zones and hands back naive values; this stores UTC and always
    returns aware UTC datetimes, so comparisons in Python never mix naive and aware.
    Naive input is taken to be UTC.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Dialect) -> Any:
        if value is None:
            return None
        if value.tzinfo is None:
            value = value.replace(tzinfo=dt.UTC)
        value = value.astimezone(dt.UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: Any, dialect: Dialect) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=dt.UTC)
        return value.astimezone(dt.UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {  # noqa: RUF012 (SQLAlchemy reads it once, at class creation)
        dt.datetime: UTCDateTime(),
        dict[str, Any]: JSON(),
        list[Any]: JSON(),
        bytes: LargeBinary(),
        float: Double(),
    }


def _unique_where(name: str, *columns: str, where: str) -> Index:
    """A partial unique index, the same on both engines: the database itself keeps the
    rule, whichever process writes."""
    return Index(
        name, *columns, unique=True, sqlite_where=text(where), postgresql_where=text(where)
    )


def _created() -> Mapped[dt.datetime]:
    return mapped_column(default=utcnow)


# --------------------------------------------------------------------------- users and auth


class User(Base):
    __tablename__ = "users"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    role: Mapped[str] = mapped_column(String(20))
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[dt.datetime] = _created()
    #: May sign off (approve) a session this user ran or a result this user produced.
    #: Off by default: QA is checked by a second person unless an admin allows otherwise.
    may_approve_own: Mapped[bool] = mapped_column(
        Boolean, default=False, server_default=text("false")
    )

    #: An argon2id hash (``$argon2id$...``) for signing in with a password; None: tokens only.
    password_hash: Mapped[str | None] = mapped_column(String(200))
    password_changed_at: Mapped[dt.datetime | None]

    tokens: Mapped[list[ApiToken]] = relationship(back_populates="user")


class LoginAttempt(Base):
    """One password sign-in attempt. Failures within a window are counted from this table,
    so the rate limit holds across every worker process (app/storage/users.py)."""

    __tablename__ = "login_attempts"

    id: Mapped[int] = mapped_column(primary_key=True)
    username: Mapped[str] = mapped_column(String(100), index=True)
    client: Mapped[str | None] = mapped_column(String(64), index=True)
    at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    success: Mapped[bool] = mapped_column(Boolean, default=False)


class ApiToken(Base):
    """A bearer token, stored as the SHA-256 hex digest of the secret; never the secret."""

    __tablename__ = "api_tokens"

    id: Mapped[int] = mapped_column(primary_key=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    prefix: Mapped[str] = mapped_column(String(16))  # first characters, for display only
    kind: Mapped[str] = mapped_column(String(10), default=TokenKind.API)
    name: Mapped[str | None] = mapped_column(String(100))
    created_at: Mapped[dt.datetime] = _created()
    expires_at: Mapped[dt.datetime | None]
    last_used_at: Mapped[dt.datetime | None]
    revoked_at: Mapped[dt.datetime | None]
    one_time: Mapped[bool] = mapped_column(Boolean, default=False)
    #: Set for a room agent's token: it may use the agent endpoints for this phantom only.
    phantom_id: Mapped[int | None] = mapped_column(
        ForeignKey("phantoms.id", ondelete="CASCADE"), index=True
    )

    user: Mapped[User] = relationship(back_populates="tokens")


# --------------------------------------------------------------------------- catalogue


class Device(Base):
    """A tracking system under QA."""

    __tablename__ = "devices"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    kind: Mapped[str] = mapped_column(String(10))  # ir | surface
    vendor: Mapped[str] = mapped_column(String(100), default="")
    model: Mapped[str] = mapped_column(String(100), default="")
    serial: Mapped[str] = mapped_column(String(100), default="")
    room: Mapped[str] = mapped_column(String(100), default="")
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    #: ``sim:polaris-like``, ``igtl://host:port/Name``, ... (see open_tracker)
    tracker_source: Mapped[str | None] = mapped_column(String(300))
    #: per-device axis/sign mapping for importers whose conventions are unknown
    axis_mapping: Mapped[dict[str, Any] | None]
    #: Legacy: a device without schedules (``schedules``) is due every this many days (1).
    qa_frequency_days: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[dt.datetime] = _created()
    #: What the run form proposes for this device (the newest version of each name). No
    #: foreign key: SQLite cannot add a named one without rebuilding ``devices``, which
    #: sessions reference; the API checks it on write and deleting the phantom clears it.
    default_phantom_id: Mapped[int | None] = mapped_column(Integer)
    default_protocol_name: Mapped[str | None] = mapped_column(String(100))
    default_profile_name: Mapped[str | None] = mapped_column(String(100))


class Schedule(Base):
    """How often a device's QA is due (``app.core.schedule``). Configuration, not a record:
    it may change, and every change is audited (``app.storage.schedules``)."""

    __tablename__ = "schedules"

    id: Mapped[int] = mapped_column(primary_key=True)
    device_id: Mapped[int] = mapped_column(ForeignKey("devices.id", ondelete="CASCADE"), index=True)
    name: Mapped[str] = mapped_column(String(100), default="")
    kind: Mapped[str] = mapped_column(String(10))  # daily | weekly | monthly | interval
    every_n_days: Mapped[int | None] = mapped_column(Integer)
    window_days: Mapped[int] = mapped_column(Integer, default=0)
    #: Only sessions of this protocol count as done; NULL: any completed session.
    protocol_name: Mapped[str | None] = mapped_column(String(100))
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[dt.datetime] = _created()
    updated_at: Mapped[dt.datetime | None]


class Phantom(Base):
    __tablename__ = "phantoms"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    driver: Mapped[str] = mapped_column(String(50), default="hexapod")
    #: ``sim://``, ``/dev/ttyUSB0``, ``socket://host:port`` (see open_phantom)
    port_url: Mapped[str] = mapped_column(String(300))
    geometry: Mapped[dict[str, Any] | None]
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[dt.datetime] = _created()
    #: ``server``: this server's worker drives ``port_url``; ``agent``: a room agent
    #: claims the phantom's sessions over the API (its ``port_url`` is informative only).
    attachment: Mapped[str] = mapped_column(
        String(10), default=Attachment.SERVER, server_default=Attachment.SERVER.value
    )
    #: The last time the room agent was heard from (a claim poll or a heartbeat).
    agent_seen_at: Mapped[dt.datetime | None]


class _VersionedDefinition:
    """A named, versioned JSON definition; a new version is a new row, never an edit."""

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100))
    version: Mapped[int] = mapped_column(Integer)
    definition: Mapped[dict[str, Any]]
    builtin: Mapped[bool] = mapped_column(Boolean, default=False)
    created_by_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[dt.datetime] = _created()


class ProtocolVersion(_VersionedDefinition, Base):
    """One version of a QA protocol; ``definition`` is ``Protocol.to_dict()``."""

    __tablename__ = "protocol_versions"
    __table_args__ = (UniqueConstraint("name", "version"),)


class ProfileVersion(_VersionedDefinition, Base):
    """One version of a tolerance profile; ``definition`` is ``ToleranceProfile.to_dict()``."""

    __tablename__ = "profile_versions"
    __table_args__ = (UniqueConstraint("name", "version"),)


# --------------------------------------------------------------------------- sessions


class QASession(Base):
    """One QA run of a device: an acquisition on a phantom, or an import of recorded data."""

    __tablename__ = "qa_sessions"
    __table_args__ = (
        # A retried import with the same Idempotency-Key for the same device is the same
        # session. NULL keys never collide (SQL semantics on both backends).
        UniqueConstraint("device_id", "idempotency_key"),
        Index("ix_qa_sessions_device_created", "device_id", "created_at"),
        Index("ix_qa_sessions_status", "status"),
        Index("ix_qa_sessions_phantom_status", "phantom_id", "status"),
        Index("ix_qa_sessions_created", "created_at"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    device_id: Mapped[int] = mapped_column(ForeignKey("devices.id", ondelete="RESTRICT"))
    phantom_id: Mapped[int | None] = mapped_column(ForeignKey("phantoms.id", ondelete="RESTRICT"))
    protocol_name: Mapped[str | None] = mapped_column(String(100))
    protocol_version: Mapped[int | None] = mapped_column(Integer)
    profile_name: Mapped[str] = mapped_column(String(100))
    profile_version: Mapped[int] = mapped_column(Integer)
    requested_by_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    created_at: Mapped[dt.datetime] = _created()
    started_at: Mapped[dt.datetime | None]
    finished_at: Mapped[dt.datetime | None]
    #: e.g. ``{"room_lights": "on" | "off", "notes": "..."}``
    conditions: Mapped[dict[str, Any]] = mapped_column(default=dict)
    #: analysis options: ``{"method": "joint", "reference": "intended", ...}``
    analysis_options: Mapped[dict[str, Any]] = mapped_column(default=dict)
    status: Mapped[str] = mapped_column(String(20), default=SessionStatus.QUEUED)
    failure_reason: Mapped[str | None] = mapped_column(Text)
    #: last progress event: ``{"phase", "k", "n", "pose_id", "eta_s"}``
    progress: Mapped[dict[str, Any] | None]
    source: Mapped[str] = mapped_column(String(20), default=SessionSource.ACQUISITION)
    idempotency_key: Mapped[str | None] = mapped_column(String(200))

    device: Mapped[Device] = relationship()
    phantom: Mapped[Phantom | None] = relationship()
    requested_by: Mapped[User | None] = relationship()
    pose_blocks: Mapped[list[PoseBlock]] = relationship(
        back_populates="session", order_by="PoseBlock.index"
    )
    results: Mapped[list[AnalysisResult]] = relationship(
        back_populates="session", order_by="AnalysisResult.id"
    )


class PoseBlock(Base):
    """Raw data, one row per pose: the six-vectors and the frames, written once.

    ``frames`` is :mod:`app.storage.rawcodec`'s lossless blob of every tracker frame received
    since the previous block, including those received while the phantom moved. A block
    with ``pose_id`` NULL is an orphan: frames received after the last pose (an abort, the
    tail of a recording). Concatenating the blocks in ``index`` order gives back the
    session's FrameSet exactly.
    """

    __tablename__ = "pose_blocks"
    __table_args__ = (UniqueConstraint("session_id", "index"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("qa_sessions.id", ondelete="CASCADE"))
    index: Mapped[int] = mapped_column(Integer)
    pose_id: Mapped[str | None] = mapped_column(String(100))
    phase: Mapped[str | None] = mapped_column(String(40))
    intended_lr_mm: Mapped[float | None]
    intended_si_mm: Mapped[float | None]
    intended_ap_mm: Mapped[float | None]
    intended_pitch_deg: Mapped[float | None]
    intended_roll_deg: Mapped[float | None]
    intended_yaw_deg: Mapped[float | None]
    # NULL means "not measured" (NaN in a PoseTable)
    achieved_lr_mm: Mapped[float | None]
    achieved_si_mm: Mapped[float | None]
    achieved_ap_mm: Mapped[float | None]
    achieved_pitch_deg: Mapped[float | None]
    achieved_roll_deg: Mapped[float | None]
    achieved_yaw_deg: Mapped[float | None]
    t_start_s: Mapped[float | None]
    t_end_s: Mapped[float | None]
    #: a live run's: why the dwell ended (app.core.dwell), when the move began and settled
    dwell_end: Mapped[str | None] = mapped_column(String(20))
    t_move_s: Mapped[float | None]
    t_settled_s: Mapped[float | None]
    n_frames: Mapped[int] = mapped_column(Integer)
    frames: Mapped[bytes]
    created_at: Mapped[dt.datetime] = _created()

    session: Mapped[QASession] = relationship(back_populates="pose_blocks")


# --------------------------------------------------------------------------- results


class AnalysisResult(Base):
    """One analysis of a session's raw data. Never edited; re-analysis adds another."""

    __tablename__ = "analysis_results"
    __table_args__ = (
        # Covering what a trend reads of each result (migration 0011): the trend's rows
        # are found without reading the result rows, with their documents, at all.
        Index(
            "ix_analysis_results_trend",
            "session_id",
            "is_current",
            "id",
            "verdict_status",
            "profile_name",
            "profile_version",
        ),
        # At most one current result per session, whatever the concurrency.
        _unique_where("ux_analysis_results_one_current", "session_id", where="is_current"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("qa_sessions.id", ondelete="CASCADE"))
    created_at: Mapped[dt.datetime] = _created()
    created_by_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="SET NULL"))
    software_version: Mapped[str] = mapped_column(String(40))
    method: Mapped[str] = mapped_column(String(20))
    reference: Mapped[str] = mapped_column(String(20), default=Reference.INTENDED)
    #: the result document of docs/architecture.md, exactly as ``trackqa analyze --json``
    document: Mapped[dict[str, Any]]
    #: flattened numeric metrics for trends: ``{"max_rmse.si_mm": 0.21, "table_i.lr5.si_mm": ..}``
    summary: Mapped[dict[str, Any]] = mapped_column(default=dict)
    verdict_status: Mapped[str] = mapped_column(String(20))
    profile_name: Mapped[str] = mapped_column(String(100))
    profile_version: Mapped[int] = mapped_column(Integer)
    #: A copy of the protocol / profile only when it is not a stored version; otherwise
    #: JSON null and the ``*_version_id`` reference (versions are append-only, migration
    #: 0009). Read :attr:`protocol_definition` / :attr:`profile_definition`.
    protocol_snapshot: Mapped[dict[str, Any] | None]
    profile_snapshot: Mapped[dict[str, Any] | None] = mapped_column(nullable=False)
    is_current: Mapped[bool] = mapped_column(Boolean, default=True)
    #: SHA-256 of the canonical JSON of ``document`` without its own ``content_sha256``
    content_sha256: Mapped[str | None] = mapped_column(String(64))
    protocol_version_id: Mapped[int | None] = mapped_column(ForeignKey("protocol_versions.id"))
    profile_version_id: Mapped[int | None] = mapped_column(ForeignKey("profile_versions.id"))

    session: Mapped[QASession] = relationship(back_populates="results")
    protocol_version_row: Mapped[ProtocolVersion | None] = relationship()
    profile_version_row: Mapped[ProfileVersion | None] = relationship()
    poses: Mapped[list[ResultPose]] = relationship(
        back_populates="result", order_by="ResultPose.id", cascade="all, delete-orphan"
    )

    @property
    def protocol_definition(self) -> dict[str, Any] | None:
        """The protocol the result was computed with: the copy, or the referenced version."""
        if self.protocol_snapshot is not None:
            return self.protocol_snapshot
        row = self.protocol_version_row
        return None if row is None else row.definition

    @property
    def profile_definition(self) -> dict[str, Any]:
        """The tolerance profile the verdict used: the copy, or the referenced version."""
        if self.profile_snapshot is not None:
            return self.profile_snapshot
        row = self.profile_version_row
        return {} if row is None else row.definition


class ResultPose(Base):
    """Per-pose evaluation rows of a result, for querying without parsing documents."""

    __tablename__ = "result_poses"

    id: Mapped[int] = mapped_column(primary_key=True)
    result_id: Mapped[int] = mapped_column(
        ForeignKey("analysis_results.id", ondelete="CASCADE"), index=True
    )
    pose_id: Mapped[str] = mapped_column(String(100))
    phase: Mapped[str] = mapped_column(String(40), default=Phase.EVALUATION)
    group: Mapped[str | None] = mapped_column(String(40))
    position: Mapped[str | None] = mapped_column(String(60))
    angular_state: Mapped[str | None] = mapped_column(String(40))
    rmse_lr_mm: Mapped[float | None]
    rmse_si_mm: Mapped[float | None]
    rmse_ap_mm: Mapped[float | None]
    rmse_pitch_deg: Mapped[float | None]
    rmse_roll_deg: Mapped[float | None]
    rmse_yaw_deg: Mapped[float | None]
    error_lr_mm: Mapped[float | None]
    error_si_mm: Mapped[float | None]
    error_ap_mm: Mapped[float | None]
    error_pitch_deg: Mapped[float | None]
    error_roll_deg: Mapped[float | None]
    error_yaw_deg: Mapped[float | None]
    n_frames: Mapped[int | None] = mapped_column(Integer)
    tracked: Mapped[bool] = mapped_column(Boolean)
    judged: Mapped[bool] = mapped_column(Boolean, default=False)
    status: Mapped[str | None] = mapped_column(String(20))

    result: Mapped[AnalysisResult] = relationship(back_populates="poses")


class MetricName(Base):
    """The summary metric names (``max_rmse.si_mm``, ...), numbered once: a
    :class:`ResultMetric` row stores the number, a third of the size of the name."""

    __tablename__ = "metric_names"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)


class ResultMetric(Base):
    """One number of a result's ``summary``, written with the result (append-only).

    Trends read the metric through this primary key instead of extracting it from each
    result's JSON summary: on a ten-year history that extraction was most of the query.
    Without a rowid on SQLite, the table is the key itself.
    """

    __tablename__ = "result_metrics"
    __table_args__ = {"sqlite_with_rowid": False}  # noqa: RUF012 (read once by SQLAlchemy)

    result_id: Mapped[int] = mapped_column(
        ForeignKey("analysis_results.id", ondelete="CASCADE"), primary_key=True
    )
    metric_id: Mapped[int] = mapped_column(ForeignKey("metric_names.id"), primary_key=True)
    value: Mapped[float]


# --------------------------------------------------------------------------- reviews


class ResultReview(Base):
    """One review record of one result: a sign-off (approve/reject) or a later comment.

    Append-only (ORM and triggers). A result has at most one sign-off (a partial unique
    index); after it the result is locked and only ``comment`` records are added. A
    re-analysis makes a new result, which starts unreviewed. ``result_sha256`` is the
    content hash of the document that was signed, so the sign-off names what it covers.
    """

    __tablename__ = "result_reviews"
    __table_args__ = (
        Index("ix_result_reviews_session", "session_id"),
        _unique_where(
            "ux_result_reviews_one_signoff", "result_id", where="decision IN ('approve', 'reject')"
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    # No ON DELETE action: a reviewed result and a reviewer stay (records are kept).
    result_id: Mapped[int] = mapped_column(ForeignKey("analysis_results.id"), index=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("qa_sessions.id"))
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id"))
    #: the reviewer's name and role when they signed (users may change later)
    user_name: Mapped[str] = mapped_column(String(100))
    user_role: Mapped[str] = mapped_column(String(20))
    decision: Mapped[str] = mapped_column(String(10))  # approve | reject | comment
    comment: Mapped[str] = mapped_column(Text, default="")
    #: the reviewer ran the session or produced the result (allowed by may_approve_own)
    own_work: Mapped[bool] = mapped_column(Boolean, default=False)
    result_sha256: Mapped[str | None] = mapped_column(String(64))
    at: Mapped[dt.datetime] = mapped_column(default=utcnow)


# --------------------------------------------------------------------------- coordination


class SessionLease(Base):
    """Which process runs a session, and for how long it may still claim to.

    A row exists while a session is queued, running or analysing. ``phantom_id`` is unique,
    so a phantom has at most one lease: whoever inserts it (or takes over an expired one,
    a conditional upsert whose row count decides) runs the phantom. The owner renews
    ``expires_at`` every heartbeat; an expired lease means its owner is gone. An abort is
    recorded here (``abort_reason``) so that the owner sees it at its next heartbeat,
    whichever process received the request.
    """

    __tablename__ = "session_leases"

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(
        ForeignKey("qa_sessions.id", ondelete="CASCADE"), unique=True
    )
    #: NULL for an import, which holds no phantom (NULLs never collide).
    phantom_id: Mapped[int | None] = mapped_column(
        ForeignKey("phantoms.id", ondelete="CASCADE"), unique=True
    )
    owner: Mapped[str] = mapped_column(String(200))
    acquired_at: Mapped[dt.datetime] = _created()
    heartbeat_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[dt.datetime] = mapped_column(index=True)
    abort_reason: Mapped[str | None] = mapped_column(Text)
    abort_requested_at: Mapped[dt.datetime | None]


class SessionEvent(Base):
    """A session event on its way to the event streams of other processes.

    The process that publishes an event delivers it to its own subscribers at once and
    writes it here; every other process polls this table (one query per tick for all of
    its streams). Rows are pruned after a few minutes: this is a relay, not a record.
    """

    __tablename__ = "session_events"

    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(
        ForeignKey("qa_sessions.id", ondelete="CASCADE"), index=True
    )
    origin: Mapped[str] = mapped_column(String(200))
    at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    event: Mapped[dict[str, Any]]


# --------------------------------------------------------------------------- audit


class AuditEvent(Base):
    """Who did what, when. Append-only."""

    __tablename__ = "audit_events"
    __table_args__ = (Index("ix_audit_events_entity", "entity", "entity_id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    # No ON DELETE action: the log is never rewritten, so a user in it cannot be deleted.
    user_id: Mapped[int | None] = mapped_column(ForeignKey("users.id"))
    action: Mapped[str] = mapped_column(String(60))
    entity: Mapped[str] = mapped_column(String(40))
    entity_id: Mapped[str | None] = mapped_column(String(60))
    detail: Mapped[dict[str, Any]] = mapped_column(default=dict)
    #: the previous event's ``hash`` (NULL for the first event)
    prev_hash: Mapped[str | None] = mapped_column(String(64))
    #: SHA-256 over this event's content and ``prev_hash`` (see app.storage.audit)
    hash: Mapped[str | None] = mapped_column(String(64))
