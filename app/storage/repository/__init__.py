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
* :mod:`.catalogue`: Protocols and tolerance profiles: built-ins, versions, resolution by name.
* :mod:`.sessions`: QA sessions: creation, status, listing, the idempotency key.
* :mod:`.raw`: Raw data: pose blocks written once and read back exactly.
* :mod:`.results`: Analysis results: stored as the current one, older ones kept; their summaries.
* :mod:`.trends`: Trends of one metric over a device's results, and the overview's latest data.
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
    get,
    list_audit,
    page,
)
from app.storage.repository.catalogue import (
    add_profile_version,
    add_protocol_version,
    ensure_builtins,
    list_versions,
    resolve_profile,
    resolve_protocol,
)
from app.storage.repository.raw import (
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
    save_result,
    save_result_metrics,
    summarize,
)
from app.storage.repository.sessions import (
    active_session_on_phantom,
    create_session,
    find_session_by_idempotency_key,
    list_sessions,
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
    "METRIC_RE",
    "TERMINAL_STATUSES",
    "ConflictError",
    "InUseError",
    "InvalidError",
    "NotFoundError",
    "Page",
    "RepositoryError",
    "Trend",
    "TrendPoint",
    "TrendRow",
    "active_session_on_phantom",
    "add_profile_version",
    "add_protocol_version",
    "audit",
    "check_metric",
    "create_session",
    "current_document_json",
    "current_result",
    "ensure_builtins",
    "find_session_by_idempotency_key",
    "get",
    "latest_sessions",
    "list_audit",
    "list_results",
    "list_sessions",
    "list_versions",
    "load_poses",
    "load_raw",
    "metric_ids",
    "metric_unit",
    "page",
    "profile_levels",
    "raw_size_bytes",
    "resolve_profile",
    "resolve_protocol",
    "save_pose_block",
    "save_raw",
    "save_result",
    "save_result_metrics",
    "set_status",
    "split_frames",
    "summarize",
    "take_frames",
    "trend_rows",
    "trends",
    "with_metric_value",
    "worst_of_trends",
]
