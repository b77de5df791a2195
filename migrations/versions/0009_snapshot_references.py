"""Results reference their protocol and profile versions instead of copying them.

A result used to carry a full copy of its protocol (4 kB for daily-quick, 17 kB for
paper-2016) and of its tolerance profile: at 20 devices x 10 years of daily QA that was
most of a 620 MB database. Protocol and profile versions become append-only, like the
other records, so a reference to one is as good as a copy. A result stores the copy only
when its definition is not a stored version (an ad-hoc profile, a protocol since removed).

* ``analysis_results.protocol_version_id`` / ``profile_version_id``: the references;
  like every other column of a result, they never change once written.
* ``protocol_versions`` / ``profile_versions``: no UPDATE, DELETE or TRUNCATE.

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-16 12:00:00.000000
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_VERSIONED = ("protocol_versions", "profile_versions")
_REFS = ("protocol_version_id", "profile_version_id")


def _sqlite_triggers() -> dict[str, str]:
    out = {}
    for table in _VERSIONED:
        for event, verb in (("UPDATE", "updated"), ("DELETE", "deleted")):
            out[f"{table}_no_{event.lower()}"] = (
                f"BEFORE {event} ON {table} BEGIN SELECT RAISE(ABORT, "
                f"'trackqa: {table} rows are never {verb} (add a new version)'); END"
            )
        out[f"{table}_no_replace"] = (
            f"BEFORE INSERT ON {table} WHEN EXISTS (SELECT 1 FROM {table} WHERE id = NEW.id "
            f"OR (name = NEW.name AND version = NEW.version)) BEGIN SELECT RAISE(ABORT, "
            f"'trackqa: {table} rows are never replaced (add a new version)'); END"
        )
    # 0002's trigger lists the columns it guards; the new ones are guarded here.
    out["analysis_results_refs_no_update"] = (
        f"BEFORE UPDATE OF {', '.join(_REFS)} ON analysis_results BEGIN SELECT RAISE(ABORT, "
        "'trackqa: analysis_results rows are never updated (only is_current may change)'); END"
    )
    return out


def upgrade() -> None:
    bind = op.get_bind()
    dialect = bind.dialect.name
    have = {c["name"] for c in sa.inspect(bind).get_columns("analysis_results")}
    for column, table in zip(_REFS, _VERSIONED, strict=True):
        fk = f"fk_analysis_results_{column}_{table}"
        if column in have:  # left behind by a downgrade on SQLite (see downgrade)
            continue
        # ADD COLUMN, not a batch rebuild: the table's triggers and rows stay as they are.
        if dialect == "sqlite":  # alembic would rebuild the table to add the constraint
            op.execute(
                f"ALTER TABLE analysis_results ADD COLUMN {column} INTEGER "
                f"CONSTRAINT {fk} REFERENCES {table} (id)"
            )
        else:
            op.add_column(
                "analysis_results",
                sa.Column(column, sa.Integer(), sa.ForeignKey(f"{table}.id", name=fk)),
            )
    if dialect == "postgresql":
        # analysis_results_flag_only (0002) compares whole rows, so it covers the new columns.
        for table in _VERSIONED:
            op.execute(
                f"CREATE TRIGGER {table}_append_only BEFORE UPDATE OR DELETE ON {table} "
                "FOR EACH ROW EXECUTE FUNCTION trackqa_refuse_change()"
            )
            op.execute(
                f"CREATE TRIGGER {table}_no_truncate BEFORE TRUNCATE ON {table} "
                "FOR EACH STATEMENT EXECUTE FUNCTION trackqa_refuse_change()"
            )
    elif dialect == "sqlite":
        for name, sql in _sqlite_triggers().items():
            op.execute(f"CREATE TRIGGER {name} {sql}")


def downgrade() -> None:
    bind = op.get_bind()
    dialect = bind.dialect.name
    n_refs = bind.execute(
        sa.text(
            "SELECT COUNT(*) FROM analysis_results "
            "WHERE protocol_version_id IS NOT NULL OR profile_version_id IS NOT NULL"
        )
    ).scalar()
    if n_refs:
        # Their snapshots live only in the referenced versions: dropping the columns
        # would lose them, and the rows cannot be rewritten (they are append-only).
        raise RuntimeError(
            f"{n_refs} result(s) reference a protocol or profile version; "
            "downgrading below 0009 would lose their snapshots"
        )
    if dialect == "postgresql":
        for table in _VERSIONED:
            op.execute(f"DROP TRIGGER IF EXISTS {table}_no_truncate ON {table}")
            op.execute(f"DROP TRIGGER IF EXISTS {table}_append_only ON {table}")
    elif dialect == "sqlite":
        for name in _sqlite_triggers():
            op.execute(f"DROP TRIGGER IF EXISTS {name}")
    if dialect == "postgresql":
        for column, table in zip(_REFS, _VERSIONED, strict=True):
            op.drop_constraint(
                f"fk_analysis_results_{column}_{table}", "analysis_results", type_="foreignkey"
            )
    for column in _REFS:
        if dialect == "sqlite":
            # DROP COLUMN refuses a column with a foreign key on SQLite, and a batch
            # rebuild would fire the append-only triggers: the column stays, unused.
            continue
        op.drop_column("analysis_results", column)
