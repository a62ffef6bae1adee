"""event: what changed, for live clients (GET /events, server-sent events)

Revision ID: h14_events
Revises: h10_miou_ci
Create Date: 2026-12-16 18:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

import service.core.models

revision: str = "h14_events"
down_revision: str | None = "h10_miou_ci"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "event",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("environment_id", sa.Integer(), nullable=True),
        sa.Column("kind", sa.String(length=64), nullable=False),
        sa.Column("created_at", service.core.models.UTCDateTime(timezone=True), nullable=False),
        sa.Column("data", sa.JSON(), nullable=False),
        sa.ForeignKeyConstraint(
            ["environment_id"],
            ["environment.id"],
            name=op.f("fk_event_environment_id_environment"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_event")),
    )
    op.create_index(op.f("ix_event_environment_id"), "event", ["environment_id"], unique=False)


def downgrade() -> None:
    op.drop_index(op.f("ix_event_environment_id"), table_name="event")
    op.drop_table("event")
