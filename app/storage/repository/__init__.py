"""What the API and the jobs do with the database, as plain functions on a ``Session``.

Every function takes an open :class:`~sqlalchemy.orm.Session` first, flushes what it
adds, and never commits: the caller owns the transaction (``with db.transaction() as s``,
or a request's session followed by ``s.commit()``). Errors a client can fix are
:class:`NotFoundError` (404), :class:`ConflictError` (409) and :class:`InvalidError` (422),
each with a one-line message.

Raw data is written once (:func:`save_pose_block`, :func:`save_raw`) and read back exactly
(:func:`load_raw`). Analyses add results (:func:`save_result`; running an analysis is
:mod:`app.jobs.analysis`); an older result stays, only ``is_current`` moves.

One data-access layer, one module per topic:

* :mod:`.base`: errors, lookups and pagination shared by the topics.
* :mod:`.catalogue`: devices and phantoms (audited changes; never deleted while sessions
  refer to them), protocols and tolerance profiles (built-ins, versions, resolution by name).
* :mod:`.sessions`: QA sessions: creation, status, listing, the idempotency key.
* :mod:`.raw`: Raw data: pose blocks written once and read back exactly.
* :mod:`.results`: Analysis results: stored as the current one, older ones kept; their
  summaries; a session's analysis history.
* :mod:`.reviews`: review and sign-off of results, and the sessions' review states.
* :mod:`.trends`: Trends of one metric over a device's results, and the overview's latest data.
* :mod:`.drift`: a trend's baseline, control limits and drift flags (``app.core.drift``).
"""

from __future__ import annotations

# The one audit writer, and the statuses after which a session's job is over, are part
# of this layer for its callers.
from app.storage.audit import audit
from app.storage.repository.base import (
    ConflictError,
    InUseError,
    InvalidError,
    NotFoundError,
    Page,
    RepositoryError,
    find,
    get,
    list_audit,
    page,
)
from app.storage.repository.catalogue import (
    add_profile_version,
    add_protocol_version,
    check_device_defaults,
    create_item,
    delete_item,
    ensure_builtins,
    list_devices,
    list_phantoms,
    list_versions,
    resolve_profile,
    resolve_protocol,
    sessions_using,
    store_version,
    update_item,
    version_history,
)
from app.storage.repository.drift import (
    DEFAULT_BASELINE_N,
    MAX_BASELINE_SESSIONS,
    drift_trend,
    metric_status,
    trend_csv_rows,
    trend_metrics,
)
from app.storage.repository.raw import (
    block_frames,
    frame_blocks,
    load_poses,
    load_raw,
    raw_size_bytes,
    save_pose_block,
    save_raw,
    split_frames,
    take_frames,
)
from app.storage.repository.results import (
    current_document_json,
    current_result,
    list_results,
    metric_ids,
    result_history,
    save_result,
    save_result_metrics,
    summarize,
)
from app.storage.repository.reviews import (
    MAX_COMMENT_CHARS,
    SIGNOFF_DECISIONS,
    LockedError,
    NoResultError,
    NotIntactError,
    OwnWorkError,
    SessionReview,
    add_review,
    is_own_work,
    list_reviews,
    review_condition,
    review_states,
    signoff,
    unreviewed_count,
)
from app.storage.repository.sessions import (
    SessionFacts,
    active_session_on_phantom,
    create_session,
    find_session_by_idempotency_key,
    list_sessions,
    running_sessions,
    session_facts,
    set_status,
)
from app.storage.repository.trends import (
    METRIC_RE,
    Trend,
    TrendPoint,
    TrendRow,
    check_metric,
    latest_sessions,
    metric_unit,
    profile_levels,
    trend_rows,
    trends,
    with_metric_value,
    worst_of_trends,
)
from app.storage.vocab import TERMINAL_STATUSES

__all__ = [
    "DEFAULT_BASELINE_N",
    "MAX_BASELINE_SESSIONS",
    "MAX_COMMENT_CHARS",
    "METRIC_RE",
    "SIGNOFF_DECISIONS",
    "TERMINAL_STATUSES",
    "ConflictError",
    "InUseError",
    "InvalidError",
    "LockedError",
    "NoResultError",
    "NotFoundError",
    "NotIntactError",
    "OwnWorkError",
    "Page",
    "RepositoryError",
    "SessionFacts",
    "SessionReview",
    "Trend",
    "TrendPoint",
    "TrendRow",
    "active_session_on_phantom",
    "add_profile_version",
    "add_protocol_version",
    "add_review",
    "audit",
    "block_frames",
    "check_device_defaults",
    "check_metric",
    "create_item",
    "create_session",
    "current_document_json",
    "current_result",
    "delete_item",
    "drift_trend",
    "ensure_builtins",
    "find",
    "find_session_by_idempotency_key",
    "frame_blocks",
    "get",
    "is_own_work",
    "latest_sessions",
    "list_audit",
    "list_devices",
    "list_phantoms",
    "list_results",
    "list_reviews",
    "list_sessions",
    "list_versions",
    "load_poses",
    "load_raw",
    "metric_ids",
    "metric_status",
    "metric_unit",
    "page",
    "profile_levels",
    "raw_size_bytes",
    "resolve_profile",
    "resolve_protocol",
    "result_history",
    "review_condition",
    "review_states",
    "running_sessions",
    "save_pose_block",
    "save_raw",
    "save_result",
    "save_result_metrics",
    "session_facts",
    "sessions_using",
    "set_status",
    "signoff",
    "split_frames",
    "store_version",
    "summarize",
    "take_frames",
    "trend_csv_rows",
    "trend_metrics",
    "trend_rows",
    "trends",
    "unreviewed_count",
    "update_item",
    "version_history",
    "with_metric_value",
    "worst_of_trends",
]
