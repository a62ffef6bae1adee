"""annotator quality: repeated pixel queries (votes per annotator), the mission's repeat share

Revision ID: h14_quality
Revises: h10_miou_ci
Create Date: 2026-12-16 18:40:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "h14_quality"
down_revision: str | None = "h14_console"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("mission", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("repeat_share", sa.Float(), nullable=False, server_default="0")
        )
    with op.batch_alter_table("label_task", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("repeat_count", sa.Integer(), nullable=False, server_default="0")
        )
    with op.batch_alter_table("pixel_query", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("votes_needed", sa.Integer(), nullable=False, server_default="1")
        )
    op.create_table(
        "query_vote",
        sa.Column("query_id", sa.Integer(), nullable=False),
        sa.Column("principal_id", sa.Integer(), nullable=False),
        sa.Column("class_id", sa.Integer(), nullable=True),
        sa.Column("answered_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["principal_id"], ["principal.id"], name=op.f("fk_query_vote_principal_id_principal")
        ),
        sa.ForeignKeyConstraint(
            ["query_id"], ["pixel_query.id"], name=op.f("fk_query_vote_query_id_pixel_query")
        ),
        sa.PrimaryKeyConstraint("query_id", "principal_id", name=op.f("pk_query_vote")),
    )


def downgrade() -> None:
    op.drop_table("query_vote")
    with op.batch_alter_table("pixel_query", schema=None) as batch_op:
        batch_op.drop_column("votes_needed")
    with op.batch_alter_table("label_task", schema=None) as batch_op:
        batch_op.drop_column("repeat_count")
    with op.batch_alter_table("mission", schema=None) as batch_op:
        batch_op.drop_column("repeat_share")
