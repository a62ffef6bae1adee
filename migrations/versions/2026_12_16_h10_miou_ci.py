"""evaluation: bootstrap confidence interval of the mIoU over the test images

Revision ID: h10_miou_ci
Revises: h11b_token_lifecycle
Create Date: 2026-12-16 15:45:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "h10_miou_ci"
down_revision: str | None = "h11b_token_lifecycle"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("evaluation") as batch:
        batch.add_column(sa.Column("miou_ci_low", sa.Float(), nullable=True))
        batch.add_column(sa.Column("miou_ci_high", sa.Float(), nullable=True))
        batch.add_column(sa.Column("test_images", sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("evaluation") as batch:
        batch.drop_column("test_images")
        batch.drop_column("miou_ci_high")
        batch.drop_column("miou_ci_low")
