"""Room agents: who runs a phantom (``server`` or ``agent``), when its agent was last
heard from, and agent tokens scoped to one phantom.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16 08:50:00.000000
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("phantoms", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("attachment", sa.String(length=10), server_default="server", nullable=False)
        )
        batch_op.add_column(sa.Column("agent_seen_at", sa.DateTime(timezone=True), nullable=True))

    with op.batch_alter_table("api_tokens", schema=None) as batch_op:
        batch_op.add_column(sa.Column("phantom_id", sa.Integer(), nullable=True))
        batch_op.create_index(batch_op.f("ix_api_tokens_phantom_id"), ["phantom_id"], unique=False)
        batch_op.create_foreign_key(
            batch_op.f("fk_api_tokens_phantom_id_phantoms"),
            "phantoms",
            ["phantom_id"],
            ["id"],
            ondelete="CASCADE",
        )


def downgrade() -> None:
    with op.batch_alter_table("api_tokens", schema=None) as batch_op:
        batch_op.drop_constraint(
            batch_op.f("fk_api_tokens_phantom_id_phantoms"), type_="foreignkey"
        )
        batch_op.drop_index(batch_op.f("ix_api_tokens_phantom_id"))
        batch_op.drop_column("phantom_id")

    with op.batch_alter_table("phantoms", schema=None) as batch_op:
        batch_op.drop_column("agent_seen_at")
        batch_op.drop_column("attachment")
