"""Initial schema: catalogue, sessions, raw pose blocks, results, users, tokens, audit.

Triggers make raw pose blocks immutable and the audit log append-only below the ORM
(which refuses the same): a PL/pgSQL function on PostgreSQL, RAISE(ABORT) on SQLite. A
later migration that rebuilds one of these tables in SQLite batch mode must recreate
its triggers. Audit events keep their user: a user who appears in the log cannot be
deleted (deactivate instead).

Revision ID: 0001
Revises:
Create Date: 2026-12-14 01:09:49.623621
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


_IMMUTABLE_FN = """
CREATE FUNCTION trackqa_refuse_change() RETURNS trigger AS $$
BEGIN
    RAISE EXCEPTION 'trackqa: % rows are never %d', TG_TABLE_NAME, lower(TG_OP);
END;
$$ LANGUAGE plpgsql
"""


_SQLITE_TRIGGERS = {
    "pose_blocks_immutable": ("UPDATE", "pose_blocks", "updated"),
    "audit_events_no_update": ("UPDATE", "audit_events", "updated"),
    "audit_events_no_delete": ("DELETE", "audit_events", "deleted"),
}


def _create_triggers(dialect: str) -> None:
    if dialect == "postgresql":
        op.execute(_IMMUTABLE_FN)
        op.execute(
            "CREATE TRIGGER pose_blocks_immutable BEFORE UPDATE ON pose_blocks "
            "FOR EACH ROW EXECUTE FUNCTION trackqa_refuse_change()"
        )
        op.execute(
            "CREATE TRIGGER audit_events_append_only BEFORE UPDATE OR DELETE ON audit_events "
            "FOR EACH ROW EXECUTE FUNCTION trackqa_refuse_change()"
        )
    elif dialect == "sqlite":
        for name, (event, table, verb) in _SQLITE_TRIGGERS.items():
            op.execute(
                f"CREATE TRIGGER {name} BEFORE {event} ON {table} BEGIN "
                f"SELECT RAISE(ABORT, 'trackqa: {table} rows are never {verb}'); END"
            )


def _drop_triggers(dialect: str) -> None:
    if dialect == "postgresql":
        op.execute("DROP TRIGGER IF EXISTS audit_events_append_only ON audit_events")
        op.execute("DROP TRIGGER IF EXISTS pose_blocks_immutable ON pose_blocks")
        op.execute("DROP FUNCTION IF EXISTS trackqa_refuse_change()")
    elif dialect == "sqlite":
        for name in _SQLITE_TRIGGERS:
            op.execute(f"DROP TRIGGER IF EXISTS {name}")


def upgrade() -> None:
    op.create_table(
        "devices",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("kind", sa.String(length=10), nullable=False),
        sa.Column("vendor", sa.String(length=100), nullable=False),
        sa.Column("model", sa.String(length=100), nullable=False),
        sa.Column("serial", sa.String(length=100), nullable=False),
        sa.Column("room", sa.String(length=100), nullable=False),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("tracker_source", sa.String(length=300), nullable=True),
        sa.Column("axis_mapping", sa.JSON(), nullable=True),
        sa.Column("qa_frequency_days", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_devices")),
        sa.UniqueConstraint("name", name=op.f("uq_devices_name")),
    )
    op.create_table(
        "phantoms",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("driver", sa.String(length=50), nullable=False),
        sa.Column("port_url", sa.String(length=300), nullable=False),
        sa.Column("geometry", sa.JSON(), nullable=True),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_phantoms")),
        sa.UniqueConstraint("name", name=op.f("uq_phantoms_name")),
    )
    op.create_table(
        "users",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("role", sa.String(length=20), nullable=False),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_users")),
        sa.UniqueConstraint("name", name=op.f("uq_users_name")),
    )
    op.create_table(
        "api_tokens",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("user_id", sa.Integer(), nullable=False),
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("prefix", sa.String(length=16), nullable=False),
        sa.Column("kind", sa.String(length=10), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("expires_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("last_used_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("one_time", sa.Boolean(), nullable=False),
        sa.ForeignKeyConstraint(
            ["user_id"], ["users.id"], name=op.f("fk_api_tokens_user_id_users"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_api_tokens")),
        sa.UniqueConstraint("token_hash", name=op.f("uq_api_tokens_token_hash")),
    )
    with op.batch_alter_table("api_tokens", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_api_tokens_user_id"), ["user_id"], unique=False)

    op.create_table(
        "audit_events",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("user_id", sa.Integer(), nullable=True),
        sa.Column("action", sa.String(length=60), nullable=False),
        sa.Column("entity", sa.String(length=40), nullable=False),
        sa.Column("entity_id", sa.String(length=60), nullable=True),
        sa.Column("detail", sa.JSON(), nullable=False),
        sa.ForeignKeyConstraint(
            ["user_id"],
            ["users.id"],
            name=op.f("fk_audit_events_user_id_users"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_audit_events")),
    )
    with op.batch_alter_table("audit_events", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_audit_events_at"), ["at"], unique=False)
        batch_op.create_index("ix_audit_events_entity", ["entity", "entity_id"], unique=False)

    op.create_table(
        "profile_versions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("definition", sa.JSON(), nullable=False),
        sa.Column("builtin", sa.Boolean(), nullable=False),
        sa.Column("created_by_id", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["created_by_id"],
            ["users.id"],
            name=op.f("fk_profile_versions_created_by_id_users"),
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_profile_versions")),
        sa.UniqueConstraint("name", "version", name=op.f("uq_profile_versions_name_version")),
    )
    op.create_table(
        "protocol_versions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("definition", sa.JSON(), nullable=False),
        sa.Column("builtin", sa.Boolean(), nullable=False),
        sa.Column("created_by_id", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["created_by_id"],
            ["users.id"],
            name=op.f("fk_protocol_versions_created_by_id_users"),
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_protocol_versions")),
        sa.UniqueConstraint("name", "version", name=op.f("uq_protocol_versions_name_version")),
    )
    op.create_table(
        "qa_sessions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("device_id", sa.Integer(), nullable=False),
        sa.Column("phantom_id", sa.Integer(), nullable=True),
        sa.Column("protocol_name", sa.String(length=100), nullable=True),
        sa.Column("protocol_version", sa.Integer(), nullable=True),
        sa.Column("profile_name", sa.String(length=100), nullable=False),
        sa.Column("profile_version", sa.Integer(), nullable=False),
        sa.Column("requested_by_id", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("conditions", sa.JSON(), nullable=False),
        sa.Column("analysis_options", sa.JSON(), nullable=False),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("failure_reason", sa.Text(), nullable=True),
        sa.Column("progress", sa.JSON(), nullable=True),
        sa.Column("source", sa.String(length=20), nullable=False),
        sa.Column("idempotency_key", sa.String(length=200), nullable=True),
        sa.ForeignKeyConstraint(
            ["device_id"],
            ["devices.id"],
            name=op.f("fk_qa_sessions_device_id_devices"),
            ondelete="RESTRICT",
        ),
        sa.ForeignKeyConstraint(
            ["phantom_id"],
            ["phantoms.id"],
            name=op.f("fk_qa_sessions_phantom_id_phantoms"),
            ondelete="RESTRICT",
        ),
        sa.ForeignKeyConstraint(
            ["requested_by_id"],
            ["users.id"],
            name=op.f("fk_qa_sessions_requested_by_id_users"),
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_qa_sessions")),
        sa.UniqueConstraint(
            "device_id", "idempotency_key", name=op.f("uq_qa_sessions_device_id_idempotency_key")
        ),
    )
    with op.batch_alter_table("qa_sessions", schema=None) as batch_op:
        batch_op.create_index("ix_qa_sessions_created", ["created_at"], unique=False)
        batch_op.create_index(
            "ix_qa_sessions_device_created", ["device_id", "created_at"], unique=False
        )
        batch_op.create_index(
            "ix_qa_sessions_phantom_status", ["phantom_id", "status"], unique=False
        )
        batch_op.create_index("ix_qa_sessions_status", ["status"], unique=False)

    op.create_table(
        "analysis_results",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("created_by_id", sa.Integer(), nullable=True),
        sa.Column("software_version", sa.String(length=40), nullable=False),
        sa.Column("method", sa.String(length=20), nullable=False),
        sa.Column("reference", sa.String(length=20), nullable=False),
        sa.Column("document", sa.JSON(), nullable=False),
        sa.Column("summary", sa.JSON(), nullable=False),
        sa.Column("verdict_status", sa.String(length=20), nullable=False),
        sa.Column("profile_name", sa.String(length=100), nullable=False),
        sa.Column("profile_version", sa.Integer(), nullable=False),
        sa.Column("protocol_snapshot", sa.JSON(), nullable=True),
        sa.Column("profile_snapshot", sa.JSON(), nullable=False),
        sa.Column("is_current", sa.Boolean(), nullable=False),
        sa.ForeignKeyConstraint(
            ["created_by_id"],
            ["users.id"],
            name=op.f("fk_analysis_results_created_by_id_users"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["session_id"],
            ["qa_sessions.id"],
            name=op.f("fk_analysis_results_session_id_qa_sessions"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_analysis_results")),
    )
    with op.batch_alter_table("analysis_results", schema=None) as batch_op:
        batch_op.create_index(
            "ix_analysis_results_session_current", ["session_id", "is_current"], unique=False
        )

    op.create_table(
        "pose_blocks",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("pose_id", sa.String(length=100), nullable=True),
        sa.Column("phase", sa.String(length=40), nullable=True),
        sa.Column("intended_lr_mm", sa.Double(), nullable=True),
        sa.Column("intended_si_mm", sa.Double(), nullable=True),
        sa.Column("intended_ap_mm", sa.Double(), nullable=True),
        sa.Column("intended_pitch_deg", sa.Double(), nullable=True),
        sa.Column("intended_roll_deg", sa.Double(), nullable=True),
        sa.Column("intended_yaw_deg", sa.Double(), nullable=True),
        sa.Column("achieved_lr_mm", sa.Double(), nullable=True),
        sa.Column("achieved_si_mm", sa.Double(), nullable=True),
        sa.Column("achieved_ap_mm", sa.Double(), nullable=True),
        sa.Column("achieved_pitch_deg", sa.Double(), nullable=True),
        sa.Column("achieved_roll_deg", sa.Double(), nullable=True),
        sa.Column("achieved_yaw_deg", sa.Double(), nullable=True),
        sa.Column("t_start_s", sa.Double(), nullable=True),
        sa.Column("t_end_s", sa.Double(), nullable=True),
        sa.Column("n_frames", sa.Integer(), nullable=False),
        sa.Column("frames", sa.LargeBinary(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["session_id"],
            ["qa_sessions.id"],
            name=op.f("fk_pose_blocks_session_id_qa_sessions"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_pose_blocks")),
        sa.UniqueConstraint("session_id", "index", name=op.f("uq_pose_blocks_session_id_index")),
    )
    op.create_table(
        "result_poses",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("result_id", sa.Integer(), nullable=False),
        sa.Column("pose_id", sa.String(length=100), nullable=False),
        sa.Column("phase", sa.String(length=40), nullable=False),
        sa.Column("group", sa.String(length=40), nullable=True),
        sa.Column("position", sa.String(length=60), nullable=True),
        sa.Column("angular_state", sa.String(length=40), nullable=True),
        sa.Column("rmse_lr_mm", sa.Double(), nullable=True),
        sa.Column("rmse_si_mm", sa.Double(), nullable=True),
        sa.Column("rmse_ap_mm", sa.Double(), nullable=True),
        sa.Column("rmse_pitch_deg", sa.Double(), nullable=True),
        sa.Column("rmse_roll_deg", sa.Double(), nullable=True),
        sa.Column("rmse_yaw_deg", sa.Double(), nullable=True),
        sa.Column("error_lr_mm", sa.Double(), nullable=True),
        sa.Column("error_si_mm", sa.Double(), nullable=True),
        sa.Column("error_ap_mm", sa.Double(), nullable=True),
        sa.Column("error_pitch_deg", sa.Double(), nullable=True),
        sa.Column("error_roll_deg", sa.Double(), nullable=True),
        sa.Column("error_yaw_deg", sa.Double(), nullable=True),
        sa.Column("n_frames", sa.Integer(), nullable=True),
        sa.Column("tracked", sa.Boolean(), nullable=False),
        sa.Column("judged", sa.Boolean(), nullable=False),
        sa.Column("status", sa.String(length=20), nullable=True),
        sa.ForeignKeyConstraint(
            ["result_id"],
            ["analysis_results.id"],
            name=op.f("fk_result_poses_result_id_analysis_results"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_result_poses")),
    )
    with op.batch_alter_table("result_poses", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_result_poses_result_id"), ["result_id"], unique=False)

    _create_triggers(op.get_bind().dialect.name)


def downgrade() -> None:
    _drop_triggers(op.get_bind().dialect.name)
    with op.batch_alter_table("result_poses", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_result_poses_result_id"))

    op.drop_table("result_poses")
    op.drop_table("pose_blocks")
    with op.batch_alter_table("analysis_results", schema=None) as batch_op:
        batch_op.drop_index("ix_analysis_results_session_current")

    op.drop_table("analysis_results")
    with op.batch_alter_table("qa_sessions", schema=None) as batch_op:
        batch_op.drop_index("ix_qa_sessions_status")
        batch_op.drop_index("ix_qa_sessions_phantom_status")
        batch_op.drop_index("ix_qa_sessions_device_created")
        batch_op.drop_index("ix_qa_sessions_created")

    op.drop_table("qa_sessions")
    op.drop_table("protocol_versions")
    op.drop_table("profile_versions")
    with op.batch_alter_table("audit_events", schema=None) as batch_op:
        batch_op.drop_index("ix_audit_events_entity")
        batch_op.drop_index(batch_op.f("ix_audit_events_at"))

    op.drop_table("audit_events")
    with op.batch_alter_table("api_tokens", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_api_tokens_user_id"))

    op.drop_table("api_tokens")
    op.drop_table("users")
    op.drop_table("phantoms")
    op.drop_table("devices")
