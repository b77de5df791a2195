"""Review and sign-off: append-only review records of results, and the self-approval flag.

* ``result_reviews``: one row per sign-off (``approve`` / ``reject``) or later ``comment``
  on one analysis result. Rows are never updated or deleted (triggers below, the ORM
  too), and a partial unique index allows one sign-off per result, whatever the
  concurrency. On SQLite an insert that collides with an existing id is refused as well,
  since ``INSERT OR REPLACE`` would delete the old row without firing a DELETE trigger.
* ``users.may_approve_own``: whether a user may approve a session they ran themselves
  (off by default).

Reviews reference results, which 0002 made undeletable, so no ON DELETE action is needed.

Revision ID: 0005
Revises: 0003
Create Date: 2026-12-16 09:00:00
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_TABLE = "result_reviews"


def _raise(what: str) -> str:
    return f"SELECT RAISE(ABORT, 'trackqa: {_TABLE} rows are never {what}');"


# name -> SQL after "CREATE TRIGGER name "
_SQLITE_TRIGGERS = {
    "result_reviews_no_update": f"BEFORE UPDATE ON {_TABLE} BEGIN {_raise('updated')} END",
    "result_reviews_no_delete": f"BEFORE DELETE ON {_TABLE} BEGIN {_raise('deleted')} END",
    "result_reviews_no_replace": (
        f"BEFORE INSERT ON {_TABLE} WHEN EXISTS (SELECT 1 FROM {_TABLE} WHERE id = NEW.id) "
        f"BEGIN {_raise('replaced')} END"
    ),
}
# trackqa_refuse_change() is 0001's PL/pgSQL function that raises for any change.
_PG_TRIGGERS = {
    "result_reviews_append_only": "BEFORE UPDATE OR DELETE ON result_reviews FOR EACH ROW",
    "result_reviews_no_truncate": "BEFORE TRUNCATE ON result_reviews FOR EACH STATEMENT",
}


def upgrade() -> None:
    op.add_column(
        "users",
        sa.Column("may_approve_own", sa.Boolean(), server_default=sa.text("false"), nullable=False),
    )
    op.create_table(
        _TABLE,
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("result_id", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("user_id", sa.Integer(), nullable=False),
        sa.Column("user_name", sa.String(length=100), nullable=False),
        sa.Column("user_role", sa.String(length=20), nullable=False),
        sa.Column("decision", sa.String(length=10), nullable=False),
        sa.Column("comment", sa.Text(), nullable=False),
        sa.Column("own_work", sa.Boolean(), nullable=False),
        sa.Column("result_sha256", sa.String(length=64), nullable=True),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["result_id"],
            ["analysis_results.id"],
            name=op.f("fk_result_reviews_result_id_analysis_results"),
        ),
        sa.ForeignKeyConstraint(
            ["session_id"],
            ["qa_sessions.id"],
            name=op.f("fk_result_reviews_session_id_qa_sessions"),
        ),
        sa.ForeignKeyConstraint(
            ["user_id"], ["users.id"], name=op.f("fk_result_reviews_user_id_users")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_result_reviews")),
    )
    op.create_index(op.f("ix_result_reviews_result_id"), _TABLE, ["result_id"], unique=False)
    op.create_index("ix_result_reviews_session", _TABLE, ["session_id"], unique=False)
    op.create_index(
        "ux_result_reviews_one_signoff",
        _TABLE,
        ["result_id"],
        unique=True,
        sqlite_where=sa.text("decision IN ('approve', 'reject')"),
        postgresql_where=sa.text("decision IN ('approve', 'reject')"),
    )
    dialect = op.get_bind().dialect.name
    if dialect == "postgresql":
        for name, when in _PG_TRIGGERS.items():
            op.execute(f"CREATE TRIGGER {name} {when} EXECUTE FUNCTION trackqa_refuse_change()")
    elif dialect == "sqlite":
        for name, body in _SQLITE_TRIGGERS.items():
            op.execute(f"CREATE TRIGGER {name} {body}")


def downgrade() -> None:
    dialect = op.get_bind().dialect.name
    if dialect == "postgresql":
        for name in _PG_TRIGGERS:
            op.execute(f"DROP TRIGGER IF EXISTS {name} ON {_TABLE}")
    elif dialect == "sqlite":
        for name in _SQLITE_TRIGGERS:
            op.execute(f"DROP TRIGGER IF EXISTS {name}")
    op.drop_index("ux_result_reviews_one_signoff", table_name=_TABLE)
    op.drop_index("ix_result_reviews_session", table_name=_TABLE)
    op.drop_index(op.f("ix_result_reviews_result_id"), table_name=_TABLE)
    op.drop_table(_TABLE)
    # Plain ALTER TABLE (SQLite >= 3.35 has DROP COLUMN): batch mode would rebuild
    # ``users``, and dropping the old table would fire its foreign keys' ON DELETE actions.
    op.execute("ALTER TABLE users DROP COLUMN may_approve_own")
