"""token lifecycle: expiry and revocation of principals

Revision ID: h11b_token_lifecycle
Revises: h11_label_counters
Create Date: 2026-12-16 15:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

import service.core.models

revision: str = "h11b_token_lifecycle"
down_revision: str | None = "h11_label_counters"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("principal") as batch:
        batch.add_column(
            sa.Column("expires_at", service.core.models.UTCDateTime(timezone=True), nullable=True)
        )
        batch.add_column(
            sa.Column("revoked_at", service.core.models.UTCDateTime(timezone=True), nullable=True)
        )


def downgrade() -> None:
    with op.batch_alter_table("principal") as batch:
        batch.drop_column("revoked_at")
        batch.drop_column("expires_at")
