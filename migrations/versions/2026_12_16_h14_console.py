"""model_activation: every change of an area's current model (promotion, rollback, activate)

Revision ID: h14_console
Revises: h14_events
Create Date: 2026-12-16 18:40:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

from service.core.models import UTCDateTime

revision: str = "h14_console"
down_revision: str | None = "h14_events"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "model_activation",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("environment_id", sa.Integer(), nullable=False),
        sa.Column("model_version_id", sa.Integer(), nullable=False),
        sa.Column("previous_model_version_id", sa.Integer(), nullable=True),
        sa.Column("reason", sa.String(length=20), nullable=False),
        sa.Column("principal_id", sa.Integer(), nullable=True),
        sa.Column("job_id", sa.Integer(), nullable=True),
        sa.Column("created_at", UTCDateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["environment_id"],
            ["environment.id"],
            name=op.f("fk_model_activation_environment_id_environment"),
        ),
        sa.ForeignKeyConstraint(
            ["job_id"], ["job.id"], name=op.f("fk_model_activation_job_id_job")
        ),
        sa.ForeignKeyConstraint(
            ["model_version_id"],
            ["model_version.id"],
            name=op.f("fk_model_activation_model_version_id_model_version"),
        ),
        sa.ForeignKeyConstraint(
            ["previous_model_version_id"],
            ["model_version.id"],
            name=op.f("fk_model_activation_previous_model_version_id_model_version"),
        ),
        sa.ForeignKeyConstraint(
            ["principal_id"],
            ["principal.id"],
            name=op.f("fk_model_activation_principal_id_principal"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_model_activation")),
    )
    op.create_index(
        op.f("ix_model_activation_environment_id"),
        "model_activation",
        ["environment_id"],
        unique=False,
    )


def downgrade() -> None:
    op.drop_index(op.f("ix_model_activation_environment_id"), table_name="model_activation")
    op.drop_table("model_activation")
