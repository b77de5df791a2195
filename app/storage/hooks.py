"""The record rules of the project's sessions, installed on its own sessionmaker.

:class:`~app.storage.engine.Database` calls :func:`install_hooks` on the sessionmaker it
makes, so the rules reach every session the project opens and no other session in the
process (a library's, or a test's own):

* raw blocks, results, their poses and metrics, audit events and protocol and profile
  versions are written once: ``before_flush`` refuses an update or a delete, except of a
  result's ``is_current`` (database triggers refuse them too, docs/records.md);
* review records likewise: a later word is a new comment;
* the audit writer's events wait for the commit and are chained then
  (:mod:`app.storage.audit`).
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import event, inspect
from sqlalchemy.orm import Session, sessionmaker

from app.storage import audit
from app.storage.models import (
    AnalysisResult,
    AuditEvent,
    MetricName,
    PoseBlock,
    ProfileVersion,
    ProtocolVersion,
    ResultMetric,
    ResultPose,
    ResultReview,
)


class ImmutableRowError(RuntimeError):
    """An attempt to change raw data or the audit log."""


_NEVER_DELETED = (
    PoseBlock,
    AuditEvent,
    AnalysisResult,
    ResultPose,
    ResultMetric,
    MetricName,
    ProtocolVersion,
    ProfileVersion,
)
_NEVER_MODIFIED = (
    PoseBlock | AuditEvent | ResultPose | ResultMetric | MetricName
    | ProtocolVersion | ProfileVersion
)  # fmt: skip


def refuse_immutable_changes(session: Session, flush_context: Any, instances: Any) -> None:
    """Raw data, results, audit events and protocol / profile versions (which results
    reference) are written once: refuse updates and deletes.

    The one exception is a result's ``is_current`` flag.
    """
    for obj in session.dirty:
        if isinstance(obj, _NEVER_MODIFIED) and session.is_modified(obj):
            raise ImmutableRowError(f"{type(obj).__name__} rows are never modified once written")
        if isinstance(obj, AnalysisResult):
            state = inspect(obj)
            changed = [
                a.key
                for a in state.mapper.column_attrs
                if a.key != "is_current" and state.attrs[a.key].history.has_changes()
            ]
            if changed:
                raise ImmutableRowError(
                    f"analysis results are never modified (only is_current may change): {changed}"
                )
    for obj in session.deleted:
        if isinstance(obj, _NEVER_DELETED):
            raise ImmutableRowError(f"{type(obj).__name__} rows are never deleted")


def refuse_review_changes(session: Session, flush_context: Any, instances: Any) -> None:
    """Review records are written once: a later word is a new ``comment`` record."""
    for obj in session.dirty:
        if isinstance(obj, ResultReview) and session.is_modified(obj):
            raise ImmutableRowError("review records are never modified; add a comment instead")
    for obj in session.deleted:
        if isinstance(obj, ResultReview):
            raise ImmutableRowError("review records are never deleted")


def install_hooks(factory: sessionmaker[Session]) -> None:
    """Put the record rules on every session ``factory`` makes."""
    event.listen(factory, "before_flush", refuse_immutable_changes)
    event.listen(factory, "before_flush", refuse_review_changes)
    event.listen(factory, "before_flush", audit.collect_added_events)
    event.listen(factory, "before_commit", audit.seal_pending)
    event.listen(factory, "after_rollback", audit.drop_pending)
