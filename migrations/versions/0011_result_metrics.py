"""Each result's summary numbers in a narrow table, for trends.

A trend read its metric from every result's JSON summary (SQLite ``json_extract``,
PostgreSQL ``->>``): on a ten-year history that extraction was most of the query, and no
index can serve an open set of metric names. ``result_metrics`` holds one row per result
and metric, keyed (result_id, metric_id), written with the result; ``metric_names``
numbers the names once, so a row is a few bytes instead of repeating the name.

The index a trend finds its results by now covers what it reads of them (verdict,
profile), so the result rows, with their documents, are not read.

Both new tables are append-only like the results they belong to: no UPDATE, no DELETE, no TRUNCATE
(PostgreSQL), and on SQLite no REPLACE of a metric row. Existing results are backfilled
here from their summaries, with the database's own JSON functions (numbers only, as
``summarize`` writes them; a summary that is not a JSON object adds nothing).

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-16 14:10:00.000000
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0011"
down_revision: str | None = "0010"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _raise(table: str, what: str) -> str:
    return f"SELECT RAISE(ABORT, 'trackqa: {table} rows are never {what}');"


# name -> SQL after "CREATE TRIGGER name "
_SQLITE_TRIGGERS = {
    "metric_names_no_update": (
        f"BEFORE UPDATE ON metric_names BEGIN {_raise('metric_names', 'updated')} END"
    ),
    # With recursive_triggers (every application connection), REPLACE fires this too.
    "metric_names_no_delete": (
        f"BEFORE DELETE ON metric_names BEGIN {_raise('metric_names', 'deleted')} END"
    ),
    "result_metrics_no_update": (
        f"BEFORE UPDATE ON result_metrics BEGIN {_raise('result_metrics', 'updated')} END"
    ),
    "result_metrics_no_delete": (
        f"BEFORE DELETE ON result_metrics BEGIN {_raise('result_metrics', 'deleted')} END"
    ),
    "result_metrics_no_replace": (
        "BEFORE INSERT ON result_metrics WHEN EXISTS (SELECT 1 FROM result_metrics WHERE "
        "result_id = NEW.result_id AND metric_id = NEW.metric_id) "
        f"BEGIN {_raise('result_metrics', 'replaced')} END"
    ),
}

# name -> (table, timing/events, level); all run trackqa_refuse_change() (migration 0001)
_PG_TRIGGERS = {
    "metric_names_append_only": ("metric_names", "BEFORE UPDATE OR DELETE", "ROW"),
    "metric_names_no_truncate": ("metric_names", "BEFORE TRUNCATE", "STATEMENT"),
    "result_metrics_append_only": ("result_metrics", "BEFORE UPDATE OR DELETE", "ROW"),
    "result_metrics_no_truncate": ("result_metrics", "BEFORE TRUNCATE", "STATEMENT"),
}

# The summaries' numeric entries as (result id, name, value), per dialect. Anything that
# is not a JSON object (or, on SQLite, not valid JSON) reads as an empty object.
_SQLITE_ENTRIES = """
SELECT r.id AS result_id, j.key AS name, j.value AS value
FROM analysis_results AS r,
     json_each(CASE WHEN json_valid(r.summary) AND json_type(r.summary) = 'object'
                    THEN r.summary ELSE '{}' END) AS j
WHERE j.type IN ('integer', 'real')
"""
_PG_ENTRIES = """
SELECT r.id AS result_id, j.key AS name, (j.value::text)::double precision AS value
FROM analysis_results AS r,
     json_each(CASE WHEN json_typeof(r.summary) = 'object'
                    THEN r.summary ELSE '{}'::json END) AS j
WHERE json_typeof(j.value) = 'number'
"""


_TREND_INDEX = ["session_id", "is_current", "id", "verdict_status", "profile_name",
                "profile_version"]  # fmt: skip


def _backfill(dialect: str) -> None:
    entries = _PG_ENTRIES if dialect == "postgresql" else _SQLITE_ENTRIES
    op.execute(
        f"INSERT INTO metric_names (name) SELECT DISTINCT e.name FROM ({entries}) AS e "
        "ORDER BY e.name"
    )
    op.execute(
        "INSERT INTO result_metrics (result_id, metric_id, value) "
        f"SELECT e.result_id, m.id, e.value FROM ({entries}) AS e "
        "JOIN metric_names AS m ON m.name = e.name"
    )


def upgrade() -> None:
    dialect = op.get_bind().dialect.name
    op.create_table(
        "metric_names",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_metric_names")),
        sa.UniqueConstraint("name", name=op.f("uq_metric_names_name")),
    )
    results_fk = sa.ForeignKey(
        "analysis_results.id",
        name=op.f("fk_result_metrics_result_id_analysis_results"),
        ondelete="CASCADE",
    )
    names_fk = sa.ForeignKey(
        "metric_names.id", name=op.f("fk_result_metrics_metric_id_metric_names")
    )
    op.create_table(
        "result_metrics",
        sa.Column("result_id", sa.Integer(), results_fk, nullable=False),
        sa.Column("metric_id", sa.Integer(), names_fk, nullable=False),
        sa.Column("value", sa.Double(), nullable=False),
        sa.PrimaryKeyConstraint("result_id", "metric_id", name=op.f("pk_result_metrics")),
        sqlite_with_rowid=False,
    )
    _backfill(dialect)
    # What a trend reads of each result, covered by the index it finds them with (it
    # starts with the old index's columns, which it replaces).
    op.create_index("ix_analysis_results_trend", "analysis_results", _TREND_INDEX)
    op.drop_index("ix_analysis_results_session_current", table_name="analysis_results")
    if dialect == "postgresql":
        for name, (table, when, level) in _PG_TRIGGERS.items():
            op.execute(
                f"CREATE TRIGGER {name} {when} ON {table} "
                f"FOR EACH {level} EXECUTE FUNCTION trackqa_refuse_change()"
            )
    elif dialect == "sqlite":
        for name, body in _SQLITE_TRIGGERS.items():
            op.execute(f"CREATE TRIGGER {name} {body}")


def downgrade() -> None:
    op.create_index(
        "ix_analysis_results_session_current", "analysis_results", ["session_id", "is_current"]
    )
    op.drop_index("ix_analysis_results_trend", table_name="analysis_results")
    # Dropping a table drops its triggers on both engines.
    op.drop_table("result_metrics")
    op.drop_table("metric_names")
