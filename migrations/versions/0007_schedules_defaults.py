"""QA schedules per device, and each device's default phantom, protocol and profile.

* ``schedules``: how often a device's QA is due (daily, weekly, monthly, every N days)
  and its due window. Schedules are configuration, not records: they may be changed and
  deleted, and each change is written to the audit log by the application. They go with
  their device (ON DELETE CASCADE).
* ``devices.default_phantom_id``, ``default_protocol_name`` and ``default_profile_name``:
  what the run form proposes.

The device columns are added with a plain ``ALTER TABLE`` on both engines: on SQLite a
batch rebuild of ``devices`` would drop the old table, which sessions reference (and its
implicit delete would refuse, or cascade). For the same reason ``default_phantom_id`` has
no foreign key (SQLite can add only an unnamed one, which the schema comparison cannot
match); the API checks it when it is set, and deleting a phantom clears it.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-16 11:45:00.000000
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "schedules",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("device_id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("kind", sa.String(length=10), nullable=False),
        sa.Column("every_n_days", sa.Integer(), nullable=True),
        sa.Column("window_days", sa.Integer(), nullable=False),
        sa.Column("protocol_name", sa.String(length=100), nullable=True),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["device_id"],
            ["devices.id"],
            name=op.f("fk_schedules_device_id_devices"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_schedules")),
    )
    op.create_index(op.f("ix_schedules_device_id"), "schedules", ["device_id"], unique=False)

    op.execute("ALTER TABLE devices ADD COLUMN default_phantom_id INTEGER")
    op.execute("ALTER TABLE devices ADD COLUMN default_protocol_name VARCHAR(100)")
    op.execute("ALTER TABLE devices ADD COLUMN default_profile_name VARCHAR(100)")


def downgrade() -> None:
    # Plain ALTER TABLE (SQLite >= 3.35): no rebuild of the referenced devices table.
    for column in ("default_profile_name", "default_protocol_name", "default_phantom_id"):
        op.execute(f"ALTER TABLE devices DROP COLUMN {column}")
    op.drop_index(op.f("ix_schedules_device_id"), table_name="schedules")
    op.drop_table("schedules")
