"""Pose blocks record why the dwell ended and when the move began and settled.

A live run's adaptive dwell ends at its target, at its maximum or when tracking is lost;
the result shows which. The move times let the clock-offset estimator centre each move
where it really was, so the phantom's response time is not read as a clock offset.
Plain ``ADD COLUMN`` (no batch copy): the table's append-only triggers stay in place.

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-16 11:45:00.000000
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("pose_blocks", sa.Column("dwell_end", sa.String(length=20), nullable=True))
    op.add_column("pose_blocks", sa.Column("t_move_s", sa.Double(), nullable=True))
    op.add_column("pose_blocks", sa.Column("t_settled_s", sa.Double(), nullable=True))


def downgrade() -> None:
    for name in ("t_settled_s", "t_move_s", "dwell_end"):
        op.drop_column("pose_blocks", name)
