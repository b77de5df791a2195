"""Append-only records: raw pose blocks, results and the audit log, below the ORM.

0001 refused UPDATE of pose blocks and UPDATE/DELETE of audit events. That left holes:
SQLite's ``INSERT OR REPLACE`` deletes the row it replaces without firing DELETE
triggers, PostgreSQL's ``TRUNCATE`` fires no row triggers, pose blocks could be deleted
and analysis results had no protection at all. After this revision:

* ``pose_blocks``, ``result_poses`` and ``audit_events``: no UPDATE, no DELETE;
* ``analysis_results``: no DELETE, and UPDATE only of ``is_current``;
* all four: no TRUNCATE (PostgreSQL, statement triggers), and on SQLite an insert check
  that refuses a row colliding with an existing key (which REPLACE would delete), plus
  ``PRAGMA recursive_triggers`` on every connection the application opens;
* at most one current result per session (a partial unique index; older duplicates are
  demoted, the newest stays current);
* each audit event carries ``prev_hash`` and ``hash`` (existing events are chained in id
  order here), and is refused without a hash;
* each result carries ``content_sha256`` of its document (existing ones are hashed here).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16 08:30:00
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# Every column of analysis_results except is_current (the one that may change).
_RESULT_COLUMNS = (
    "id", "session_id", "created_at", "created_by_id", "software_version", "method",
    "reference", "document", "summary", "verdict_status", "profile_name", "profile_version",
    "protocol_snapshot", "profile_snapshot", "content_sha256",
)  # fmt: skip

# ------------------------------------------------------------------ the triggers of 0001

_V1_SQLITE = {
    "pose_blocks_immutable": ("UPDATE", "pose_blocks", "updated"),
    "audit_events_no_update": ("UPDATE", "audit_events", "updated"),
    "audit_events_no_delete": ("DELETE", "audit_events", "deleted"),
}


def _create_v1_triggers(dialect: str) -> None:
    if dialect == "postgresql":
        op.execute(
            "CREATE TRIGGER pose_blocks_immutable BEFORE UPDATE ON pose_blocks "
            "FOR EACH ROW EXECUTE FUNCTION trackqa_refuse_change()"
        )
        op.execute(
            "CREATE TRIGGER audit_events_append_only BEFORE UPDATE OR DELETE ON audit_events "
            "FOR EACH ROW EXECUTE FUNCTION trackqa_refuse_change()"
        )
    elif dialect == "sqlite":
        for name, (event, table, verb) in _V1_SQLITE.items():
            op.execute(
                f"CREATE TRIGGER {name} BEFORE {event} ON {table} BEGIN "
                f"SELECT RAISE(ABORT, 'trackqa: {table} rows are never {verb}'); END"
            )


def _drop_v1_triggers(dialect: str) -> None:
    # The function trackqa_refuse_change() stays: 0002 uses it too.
    if dialect == "postgresql":
        op.execute("DROP TRIGGER IF EXISTS audit_events_append_only ON audit_events")
        op.execute("DROP TRIGGER IF EXISTS pose_blocks_immutable ON pose_blocks")
    elif dialect == "sqlite":
        for name in _V1_SQLITE:
            op.execute(f"DROP TRIGGER IF EXISTS {name}")


# ------------------------------------------------------------------ the triggers of 0002

_PG_FUNCTIONS = {
    "trackqa_result_flag_only": """
CREATE FUNCTION trackqa_result_flag_only() RETURNS trigger AS $$
BEGIN
    IF TG_OP = 'DELETE' THEN
        RAISE EXCEPTION 'trackqa: analysis_results rows are never deleted';
    END IF;
    IF (to_jsonb(NEW) - 'is_current') IS DISTINCT FROM (to_jsonb(OLD) - 'is_current') THEN
        RAISE EXCEPTION
            'trackqa: analysis_results rows are never updated (only is_current may change)';
    END IF;
    RETURN NEW;
END;
$$ LANGUAGE plpgsql
""",
    "trackqa_audit_sealed": """
CREATE FUNCTION trackqa_audit_sealed() RETURNS trigger AS $$
BEGIN
    IF NEW.hash IS NULL THEN
        RAISE EXCEPTION
            'trackqa: audit_events rows need their chain hash (written by the audit writer)';
    END IF;
    RETURN NEW;
END;
$$ LANGUAGE plpgsql
""",
}

# name -> (table, timing/events, level, function)
_PG_TRIGGERS = {
    "pose_blocks_append_only": ("pose_blocks", "BEFORE UPDATE OR DELETE", "ROW",
                                "trackqa_refuse_change"),
    "pose_blocks_no_truncate": ("pose_blocks", "BEFORE TRUNCATE", "STATEMENT",
                                "trackqa_refuse_change"),
    "result_poses_append_only": ("result_poses", "BEFORE UPDATE OR DELETE", "ROW",
                                 "trackqa_refuse_change"),
    "result_poses_no_truncate": ("result_poses", "BEFORE TRUNCATE", "STATEMENT",
                                 "trackqa_refuse_change"),
    "audit_events_append_only": ("audit_events", "BEFORE UPDATE OR DELETE", "ROW",
                                 "trackqa_refuse_change"),
    "audit_events_no_truncate": ("audit_events", "BEFORE TRUNCATE", "STATEMENT",
                                 "trackqa_refuse_change"),
    "audit_events_sealed": ("audit_events", "BEFORE INSERT", "ROW", "trackqa_audit_sealed"),
    "analysis_results_flag_only": ("analysis_results", "BEFORE UPDATE OR DELETE", "ROW",
                                   "trackqa_result_flag_only"),
    "analysis_results_no_truncate": ("analysis_results", "BEFORE TRUNCATE", "STATEMENT",
                                     "trackqa_refuse_change"),
}  # fmt: skip


def _raise(table: str, what: str) -> str:
    return f"SELECT RAISE(ABORT, 'trackqa: {table} rows are never {what}');"


def _refuse(event: str, table: str, what: str) -> str:
    return f"BEFORE {event} ON {table} BEGIN {_raise(table, what)} END"


# name -> SQL after "CREATE TRIGGER name "
_SQLITE_TRIGGERS = {
    "pose_blocks_no_update": _refuse("UPDATE", "pose_blocks", "updated"),
    "pose_blocks_no_delete": _refuse("DELETE", "pose_blocks", "deleted"),
    # REPLACE deletes the row it collides with; refuse the collision instead.
    "pose_blocks_no_replace": (
        "BEFORE INSERT ON pose_blocks WHEN EXISTS (SELECT 1 FROM pose_blocks WHERE id = NEW.id "
        "OR (session_id = NEW.session_id AND \"index\" = NEW.\"index\")) "
        f"BEGIN {_raise('pose_blocks', 'replaced')} END"
    ),
    "result_poses_no_update": _refuse("UPDATE", "result_poses", "updated"),
    "result_poses_no_delete": _refuse("DELETE", "result_poses", "deleted"),
    "result_poses_no_replace": (
        "BEFORE INSERT ON result_poses WHEN EXISTS (SELECT 1 FROM result_poses WHERE id = NEW.id) "
        f"BEGIN {_raise('result_poses', 'replaced')} END"
    ),
    "audit_events_no_update": _refuse("UPDATE", "audit_events", "updated"),
    "audit_events_no_delete": _refuse("DELETE", "audit_events", "deleted"),
    "audit_events_no_replace": (
        "BEFORE INSERT ON audit_events WHEN EXISTS (SELECT 1 FROM audit_events WHERE id = NEW.id) "
        f"BEGIN {_raise('audit_events', 'replaced')} END"
    ),
    "audit_events_sealed": (
        "BEFORE INSERT ON audit_events WHEN NEW.hash IS NULL BEGIN SELECT RAISE(ABORT, "
        "'trackqa: audit_events rows need their chain hash (write them through the audit "
        "writer)'); END"
    ),
    "analysis_results_no_update": (
        f"BEFORE UPDATE OF {', '.join(_RESULT_COLUMNS)} ON analysis_results BEGIN "
        "SELECT RAISE(ABORT, 'trackqa: analysis_results rows are never updated (only "
        "is_current may change)'); END"
    ),
    # UPDATE OR REPLACE of the flag would delete the other current result: refuse it.
    "analysis_results_one_current": (
        "BEFORE UPDATE OF is_current ON analysis_results WHEN NEW.is_current AND EXISTS "
        "(SELECT 1 FROM analysis_results WHERE session_id = NEW.session_id AND is_current "
        "AND id != NEW.id) BEGIN SELECT RAISE(ABORT, 'trackqa: a session has one current "
        "result; clear the other one first'); END"
    ),
    "analysis_results_no_delete": (
        f"BEFORE DELETE ON analysis_results BEGIN {_raise('analysis_results', 'deleted')} END"
    ),
    "analysis_results_no_replace": (
        "BEFORE INSERT ON analysis_results WHEN EXISTS (SELECT 1 FROM analysis_results WHERE "
        "id = NEW.id OR (NEW.is_current AND session_id = NEW.session_id AND is_current)) "
        f"BEGIN {_raise('analysis_results', 'replaced')} END"
    ),
}  # fmt: skip


def _create_v2_triggers(dialect: str) -> None:
    if dialect == "postgresql":
        for sql in _PG_FUNCTIONS.values():
            op.execute(sql)
        for name, (table, when, level, fn) in _PG_TRIGGERS.items():
            op.execute(
                f"CREATE TRIGGER {name} {when} ON {table} FOR EACH {level} EXECUTE FUNCTION {fn}()"
            )
    elif dialect == "sqlite":
        for name, body in _SQLITE_TRIGGERS.items():
            op.execute(f"CREATE TRIGGER {name} {body}")


def _drop_v2_triggers(dialect: str) -> None:
    if dialect == "postgresql":
        for name, (table, *_) in _PG_TRIGGERS.items():
            op.execute(f"DROP TRIGGER IF EXISTS {name} ON {table}")
        for fn in _PG_FUNCTIONS:
            op.execute(f"DROP FUNCTION IF EXISTS {fn}()")
    elif dialect == "sqlite":
        for name in _SQLITE_TRIGGERS:
            op.execute(f"DROP TRIGGER IF EXISTS {name}")


# ------------------------------------------------------------------ hashing (frozen copy)
# A migration must not change when the application does: this is the canonical form of
# app.storage.audit as of this revision.


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def _sha256(value: Any) -> str:
    return hashlib.sha256(_canonical(value).encode("ascii")).hexdigest()


def _time_text(at: Any) -> str:
    if isinstance(at, str):  # SQLite hands back text through a plain table
        at = dt.datetime.fromisoformat(at)
    if at.tzinfo is None:
        at = at.replace(tzinfo=dt.UTC)
    return at.astimezone(dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _json(value: Any) -> Any:
    return json.loads(value) if isinstance(value, str) else value


def _chain_existing_events(bind: sa.Connection) -> None:
    rows = bind.execute(
        sa.text(
            "SELECT id, at, user_id, action, entity, entity_id, detail FROM audit_events "
            "ORDER BY id"
        )
    ).all()
    prev: str | None = None
    for r in rows:
        content = {
            "id": r.id, "at": _time_text(r.at), "user_id": r.user_id, "action": r.action,
            "entity": r.entity, "entity_id": r.entity_id, "detail": _json(r.detail),
            "prev_hash": prev,
        }  # fmt: skip
        h = _sha256(content)
        bind.execute(
            sa.text("UPDATE audit_events SET prev_hash = :p, hash = :h WHERE id = :i"),
            {"p": prev, "h": h, "i": r.id},
        )
        prev = h


def _hash_existing_results(bind: sa.Connection) -> None:
    for rid, doc in bind.execute(sa.text("SELECT id, document FROM analysis_results")).all():
        document = _json(doc) or {}
        h = _sha256({k: v for k, v in document.items() if k != "content_sha256"})
        bind.execute(
            sa.text("UPDATE analysis_results SET content_sha256 = :h WHERE id = :i"),
            {"h": h, "i": rid},
        )


def _one_current_result(bind: sa.Connection) -> None:
    """Before the unique index: keep only the newest current result of each session."""
    bind.execute(
        sa.text(
            "UPDATE analysis_results SET is_current = :f WHERE is_current = :t AND id NOT IN "
            "(SELECT max(id) FROM analysis_results WHERE is_current = :t GROUP BY session_id)"
        ),
        {"f": False, "t": True},
    )


def upgrade() -> None:
    bind = op.get_bind()
    dialect = bind.dialect.name
    _drop_v1_triggers(dialect)
    # Plain ADD COLUMN (no batch table rebuild on SQLite, which would lose triggers).
    op.add_column("audit_events", sa.Column("prev_hash", sa.String(length=64), nullable=True))
    op.add_column("audit_events", sa.Column("hash", sa.String(length=64), nullable=True))
    op.add_column(
        "analysis_results", sa.Column("content_sha256", sa.String(length=64), nullable=True)
    )
    _chain_existing_events(bind)
    _hash_existing_results(bind)
    _one_current_result(bind)
    op.create_index(
        "ux_analysis_results_one_current",
        "analysis_results",
        ["session_id"],
        unique=True,
        sqlite_where=sa.text("is_current"),
        postgresql_where=sa.text("is_current"),
    )
    _create_v2_triggers(dialect)


def downgrade() -> None:
    bind = op.get_bind()
    dialect = bind.dialect.name
    _drop_v2_triggers(dialect)
    op.drop_index("ux_analysis_results_one_current", table_name="analysis_results")
    for table, column in (
        ("analysis_results", "content_sha256"),
        ("audit_events", "hash"),
        ("audit_events", "prev_hash"),
    ):
        # SQLite >= 3.35 drops a column in place; a batch rebuild would lose the triggers.
        op.execute(f"ALTER TABLE {table} DROP COLUMN {column}")
    _create_v1_triggers(dialect)
