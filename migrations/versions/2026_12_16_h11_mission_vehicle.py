"""a mission is bound to the vehicle that flies it

Revision ID: h11_mission_vehicle
Revises: 0001
Create Date: 2026-12-16 15:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "h11_mission_vehicle"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # Missions flown before this revision stay unbound: the next vehicle to fly one binds it.
    with op.batch_alter_table("mission", schema=None) as batch_op:
        batch_op.add_column(sa.Column("vehicle_id", sa.Integer(), nullable=True))
        batch_op.create_foreign_key(
            batch_op.f("fk_mission_vehicle_id_principal"), "principal", ["vehicle_id"], ["id"]
        )


def downgrade() -> None:
    with op.batch_alter_table("mission", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("fk_mission_vehicle_id_principal"), type_="foreignkey")
        batch_op.drop_column("vehicle_id")
