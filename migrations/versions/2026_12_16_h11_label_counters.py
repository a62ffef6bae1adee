"""answer counters per task, per (task, annotator) and per (mission, annotator), backfilled

Revision ID: h11_label_counters
Revises: h11_mission_vehicle
Create Date: 2026-12-16 15:31:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "h11_label_counters"
down_revision: str | None = "h11_mission_vehicle"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("label_task", schema=None) as batch_op:
        batch_op.add_column(sa.Column("query_count", sa.Integer(), nullable=True))
        batch_op.add_column(
            sa.Column("answered_count", sa.Integer(), nullable=False, server_default="0")
        )
        batch_op.add_column(
            sa.Column("unsure_count", sa.Integer(), nullable=False, server_default="0")
        )
    op.create_table(
        "label_count",
        sa.Column("task_id", sa.Integer(), nullable=False),
        sa.Column("principal_id", sa.Integer(), nullable=False),
        sa.Column("answered", sa.Integer(), nullable=False),
        sa.Column("unsure", sa.Integer(), nullable=False),
        sa.Column("given", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(
            ["principal_id"], ["principal.id"], name=op.f("fk_label_count_principal_id_principal")
        ),
        sa.ForeignKeyConstraint(
            ["task_id"], ["label_task.id"], name=op.f("fk_label_count_task_id_label_task")
        ),
        sa.PrimaryKeyConstraint("task_id", "principal_id", name=op.f("pk_label_count")),
    )
    op.create_table(
        "annotator_count",
        sa.Column("mission_id", sa.Integer(), nullable=False),
        sa.Column("principal_id", sa.Integer(), nullable=False),
        sa.Column("answered", sa.Integer(), nullable=False),
        sa.Column("unsure", sa.Integer(), nullable=False),
        sa.Column("given", sa.Integer(), nullable=False),
        sa.Column("tasks", sa.Integer(), nullable=False),
        sa.Column("tasks_done", sa.Integer(), nullable=False),
        sa.Column("masks", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(
            ["mission_id"], ["mission.id"], name=op.f("fk_annotator_count_mission_id_mission")
        ),
        sa.ForeignKeyConstraint(
            ["principal_id"],
            ["principal.id"],
            name=op.f("fk_annotator_count_principal_id_principal"),
        ),
        sa.PrimaryKeyConstraint("mission_id", "principal_id", name=op.f("pk_annotator_count")),
    )
    # Backfill from the queries and the answer history (one pass each).
    op.execute(
        """
        UPDATE label_task SET
            query_count = (SELECT COUNT(*) FROM pixel_query q WHERE q.task_id = label_task.id),
            answered_count = (SELECT COUNT(*) FROM pixel_query q
                              WHERE q.task_id = label_task.id AND q.answered),
            unsure_count = (SELECT COUNT(*) FROM pixel_query q
                            WHERE q.task_id = label_task.id AND q.answered
                            AND q.class_id IS NULL)
        """
    )
    op.execute(
        """
        INSERT INTO label_count (task_id, principal_id, answered, unsure, given)
        SELECT task_id, who, SUM(a), SUM(u), SUM(g) FROM (
            SELECT task_id, answered_by_id AS who, 1 AS a,
                   CASE WHEN class_id IS NULL THEN 1 ELSE 0 END AS u, 0 AS g
            FROM pixel_query WHERE answered AND answered_by_id IS NOT NULL
            UNION ALL
            SELECT q.task_id, pa.principal_id, 0, 0, 1
            FROM pixel_answer pa JOIN pixel_query q ON q.id = pa.query_id
        ) AS t
        GROUP BY task_id, who
        """
    )
    op.execute(
        """
        INSERT INTO annotator_count
            (mission_id, principal_id, answered, unsure, given, tasks, tasks_done, masks)
        SELECT t.mission_id, x.who, SUM(x.a), SUM(x.u), SUM(x.g), SUM(x.tk), SUM(x.td), SUM(x.m)
        FROM (
            SELECT lc.task_id, lc.principal_id AS who, lc.answered AS a, lc.unsure AS u,
                   lc.given AS g, CASE WHEN lc.answered > 0 THEN 1 ELSE 0 END AS tk,
                   CASE WHEN lc.answered > 0 AND lt.status = 'done' THEN 1 ELSE 0 END AS td,
                   0 AS m
            FROM label_count lc JOIN label_task lt ON lt.id = lc.task_id
            UNION ALL
            SELECT id, mask_by_id, 0, 0, 0, 1, CASE WHEN status = 'done' THEN 1 ELSE 0 END, 1
            FROM label_task WHERE mask_by_id IS NOT NULL
        ) AS x JOIN label_task t ON t.id = x.task_id
        GROUP BY t.mission_id, x.who
        """
    )


def downgrade() -> None:
    op.drop_table("annotator_count")
    op.drop_table("label_count")
    with op.batch_alter_table("label_task", schema=None) as batch_op:
        batch_op.drop_column("unsure_count")
        batch_op.drop_column("answered_count")
        batch_op.drop_column("query_count")
