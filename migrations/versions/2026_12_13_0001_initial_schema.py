"""initial schema

Revision ID: 0001
Revises:
Create Date: 2026-12-13 01:22:40.269160
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

import service.core.models


revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "environment",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("width_m", sa.Float(), nullable=False),
        sa.Column("height_m", sa.Float(), nullable=False),
        sa.Column("resolution_m", sa.Float(), nullable=False),
        sa.Column("classes", sa.JSON(), nullable=False),
        sa.Column("void_id", sa.Integer(), nullable=False),
        sa.Column("current_model_id", sa.Integer(), nullable=True),
        sa.Column("pretrained_model_id", sa.Integer(), nullable=True),
        sa.Column("created_at", service.core.models.UTCDateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_environment")),
        sa.UniqueConstraint("name", name=op.f("uq_environment_name")),
    )
    op.create_table(
        "principal",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("role", sa.String(length=20), nullable=False),
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("created_at", service.core.models.UTCDateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_principal")),
        sa.UniqueConstraint("token_hash", name=op.f("uq_principal_token_hash")),
    )
    op.create_table(
        "evaluation_image",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("environment_id", sa.Integer(), nullable=False),
        sa.Column("split", sa.String(length=10), nullable=False),
        sa.Column("width_px", sa.Integer(), nullable=False),
        sa.Column("height_px", sa.Integer(), nullable=False),
        sa.Column("image_png", sa.LargeBinary(), nullable=False),
        sa.Column("labels_png", sa.LargeBinary(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("created_at", service.core.models.UTCDateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["environment_id"],
            ["environment.id"],
            name=op.f("fk_evaluation_image_environment_id_environment"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_evaluation_image")),
    )
    with op.batch_alter_table("evaluation_image", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_evaluation_image_environment_id"), ["environment_id"], unique=False
        )

    op.create_table(
        "mission",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("environment_id", sa.Integer(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("planner", sa.String(length=20), nullable=False),
        sa.Column("budget_s", sa.Float(), nullable=False),
        sa.Column("budget_used_s", sa.Float(), nullable=False),
        sa.Column("altitude_m", sa.Float(), nullable=False),
        sa.Column("camera_px", sa.Integer(), nullable=False),
        sa.Column("half_fov_deg", sa.Float(), nullable=False),
        sa.Column("v_max", sa.Float(), nullable=False),
        sa.Column("a_max", sa.Float(), nullable=False),
        sa.Column("capture_spacing_m", sa.Float(), nullable=False),
        sa.Column("lane_spacing_m", sa.Float(), nullable=True),
        sa.Column("step_px", sa.Integer(), nullable=False),
        sa.Column("c_u", sa.Float(), nullable=False),
        sa.Column("human_strategy", sa.String(length=40), nullable=False),
        sa.Column("human_alpha", sa.Integer(), nullable=False),
        sa.Column("human_beta", sa.Float(), nullable=False),
        sa.Column("pseudo_strategy", sa.String(length=40), nullable=False),
        sa.Column("pseudo_alpha", sa.Integer(), nullable=False),
        sa.Column("pseudo_beta", sa.Float(), nullable=False),
        sa.Column("seed", sa.Integer(), nullable=False),
        sa.Column("start_x", sa.Float(), nullable=False),
        sa.Column("start_y", sa.Float(), nullable=False),
        sa.Column("pose_x", sa.Float(), nullable=False),
        sa.Column("pose_y", sa.Float(), nullable=False),
        sa.Column("waypoints", sa.JSON(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("created_at", service.core.models.UTCDateTime(timezone=True), nullable=False),
        sa.Column("completed_at", service.core.models.UTCDateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["environment_id"],
            ["environment.id"],
            name=op.f("fk_mission_environment_id_environment"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_mission")),
        sa.UniqueConstraint("environment_id", "index", name=op.f("uq_mission_environment_id")),
    )
    with op.batch_alter_table("mission", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_mission_environment_id"), ["environment_id"], unique=False
        )

    op.create_table(
        "frame",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("mission_id", sa.Integer(), nullable=False),
        sa.Column("seq", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=20), nullable=False),
        sa.Column("x", sa.Float(), nullable=False),
        sa.Column("y", sa.Float(), nullable=False),
        sa.Column("z", sa.Float(), nullable=False),
        sa.Column("width_px", sa.Integer(), nullable=False),
        sa.Column("height_px", sa.Integer(), nullable=False),
        sa.Column("image_png", sa.LargeBinary(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("captured_at", service.core.models.UTCDateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["mission_id"], ["mission.id"], name=op.f("fk_frame_mission_id_mission")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_frame")),
        sa.UniqueConstraint("mission_id", "seq", name=op.f("uq_frame_mission_id")),
    )
    with op.batch_alter_table("frame", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_frame_mission_id"), ["mission_id"], unique=False)

    op.create_table(
        "job",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=20), nullable=False),
        sa.Column("environment_id", sa.Integer(), nullable=False),
        sa.Column("mission_id", sa.Integer(), nullable=True),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("max_attempts", sa.Integer(), nullable=False),
        sa.Column("worker", sa.String(length=200), nullable=True),
        sa.Column("heartbeat_at", service.core.models.UTCDateTime(timezone=True), nullable=True),
        sa.Column("cancel_requested", sa.Boolean(), nullable=False),
        sa.Column("payload", sa.JSON(), nullable=False),
        sa.Column("progress", sa.JSON(), nullable=False),
        sa.Column("result", sa.JSON(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("created_at", service.core.models.UTCDateTime(timezone=True), nullable=False),
        sa.Column("started_at", service.core.models.UTCDateTime(timezone=True), nullable=True),
        sa.Column("finished_at", service.core.models.UTCDateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["environment_id"], ["environment.id"], name=op.f("fk_job_environment_id_environment")
        ),
        sa.ForeignKeyConstraint(
            ["mission_id"], ["mission.id"], name=op.f("fk_job_mission_id_mission")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_job")),
    )
    with op.batch_alter_table("job", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_job_environment_id"), ["environment_id"], unique=False)
        batch_op.create_index("ix_job_status_created", ["status", "id"], unique=False)

    op.create_table(
        "label_task",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("mission_id", sa.Integer(), nullable=False),
        sa.Column("frame_id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=10), nullable=False),
        sa.Column("status", sa.String(length=10), nullable=False),
        sa.Column("lease_holder_id", sa.Integer(), nullable=True),
        sa.Column("lease_expires_at", service.core.models.UTCDateTime(timezone=True), nullable=True),
        sa.Column("mask_png", sa.LargeBinary(), nullable=True),
        sa.Column("mask_by_id", sa.Integer(), nullable=True),
        sa.Column("created_at", service.core.models.UTCDateTime(timezone=True), nullable=False),
        sa.Column("completed_at", service.core.models.UTCDateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["frame_id"], ["frame.id"], name=op.f("fk_label_task_frame_id_frame")
        ),
        sa.ForeignKeyConstraint(
            ["lease_holder_id"],
            ["principal.id"],
            name=op.f("fk_label_task_lease_holder_id_principal"),
        ),
        sa.ForeignKeyConstraint(
            ["mask_by_id"], ["principal.id"], name=op.f("fk_label_task_mask_by_id_principal")
        ),
        sa.ForeignKeyConstraint(
            ["mission_id"], ["mission.id"], name=op.f("fk_label_task_mission_id_mission")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_label_task")),
        sa.UniqueConstraint("frame_id", name=op.f("uq_label_task_frame_id")),
    )
    with op.batch_alter_table("label_task", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_label_task_mission_id"), ["mission_id"], unique=False)

    op.create_table(
        "model_version",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("environment_id", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("parent_id", sa.Integer(), nullable=True),
        sa.Column("checkpoint_path", sa.String(length=1000), nullable=False),
        sa.Column("width", sa.String(length=20), nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=True),
        sa.Column("val_miou", sa.Float(), nullable=True),
        sa.Column("created_at", service.core.models.UTCDateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["environment_id"],
            ["environment.id"],
            name=op.f("fk_model_version_environment_id_environment"),
        ),
        sa.ForeignKeyConstraint(["job_id"], ["job.id"], name=op.f("fk_model_version_job_id_job")),
        sa.ForeignKeyConstraint(
            ["parent_id"],
            ["model_version.id"],
            name=op.f("fk_model_version_parent_id_model_version"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_model_version")),
        sa.UniqueConstraint(
            "environment_id", "version", name=op.f("uq_model_version_environment_id")
        ),
    )
    # environment and model_version refer to each other: add environment's side afterwards.
    with op.batch_alter_table("environment", schema=None) as batch_op:
        batch_op.create_foreign_key(
            op.f("fk_environment_current_model_id_model_version"),
            "model_version",
            ["current_model_id"],
            ["id"],
            ondelete="SET NULL",
        )
        batch_op.create_foreign_key(
            op.f("fk_environment_pretrained_model_id_model_version"),
            "model_version",
            ["pretrained_model_id"],
            ["id"],
            ondelete="SET NULL",
        )

    with op.batch_alter_table("model_version", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_model_version_environment_id"), ["environment_id"], unique=False
        )

    op.create_table(
        "evaluation",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("environment_id", sa.Integer(), nullable=False),
        sa.Column("mission_id", sa.Integer(), nullable=True),
        sa.Column("model_version_id", sa.Integer(), nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=True),
        sa.Column("miou", sa.Float(), nullable=False),
        sa.Column("accuracy", sa.Float(), nullable=False),
        sa.Column("per_class_iou", sa.JSON(), nullable=False),
        sa.Column("human_pixels", sa.Integer(), nullable=False),
        sa.Column("pseudo_pixels", sa.Integer(), nullable=False),
        sa.Column("human_images", sa.Integer(), nullable=False),
        sa.Column("pseudo_images", sa.Integer(), nullable=False),
        sa.Column("created_at", service.core.models.UTCDateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["environment_id"],
            ["environment.id"],
            name=op.f("fk_evaluation_environment_id_environment"),
        ),
        sa.ForeignKeyConstraint(["job_id"], ["job.id"], name=op.f("fk_evaluation_job_id_job")),
        sa.ForeignKeyConstraint(
            ["mission_id"], ["mission.id"], name=op.f("fk_evaluation_mission_id_mission")
        ),
        sa.ForeignKeyConstraint(
            ["model_version_id"],
            ["model_version.id"],
            name=op.f("fk_evaluation_model_version_id_model_version"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_evaluation")),
    )
    with op.batch_alter_table("evaluation", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_evaluation_environment_id"), ["environment_id"], unique=False
        )

    op.create_table(
        "map_snapshot",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("environment_id", sa.Integer(), nullable=False),
        sa.Column("mission_id", sa.Integer(), nullable=False),
        sa.Column("model_version_id", sa.Integer(), nullable=True),
        sa.Column("kind", sa.String(length=20), nullable=False),
        sa.Column("last_frame_id", sa.Integer(), nullable=False),
        sa.Column("data_npz", sa.LargeBinary(), nullable=False),
        sa.Column("created_at", service.core.models.UTCDateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["environment_id"],
            ["environment.id"],
            name=op.f("fk_map_snapshot_environment_id_environment"),
        ),
        sa.ForeignKeyConstraint(
            ["mission_id"], ["mission.id"], name=op.f("fk_map_snapshot_mission_id_mission")
        ),
        sa.ForeignKeyConstraint(
            ["model_version_id"],
            ["model_version.id"],
            name=op.f("fk_map_snapshot_model_version_id_model_version"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_map_snapshot")),
    )
    with op.batch_alter_table("map_snapshot", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_map_snapshot_environment_id"), ["environment_id"], unique=False
        )

    op.create_table(
        "pixel_query",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("task_id", sa.Integer(), nullable=False),
        sa.Column("row", sa.Integer(), nullable=False),
        sa.Column("col", sa.Integer(), nullable=False),
        sa.Column("answered", sa.Boolean(), nullable=False),
        sa.Column("class_id", sa.Integer(), nullable=True),
        sa.Column("answered_by_id", sa.Integer(), nullable=True),
        sa.Column("answered_at", service.core.models.UTCDateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["answered_by_id"],
            ["principal.id"],
            name=op.f("fk_pixel_query_answered_by_id_principal"),
        ),
        sa.ForeignKeyConstraint(
            ["task_id"], ["label_task.id"], name=op.f("fk_pixel_query_task_id_label_task")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_pixel_query")),
    )
    with op.batch_alter_table("pixel_query", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_pixel_query_task_id"), ["task_id"], unique=False)
        batch_op.create_index("ix_pixel_query_task_open", ["task_id", "answered"], unique=False)

    op.create_table(
        "pseudo_label",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("frame_id", sa.Integer(), nullable=False),
        sa.Column("model_version_id", sa.Integer(), nullable=True),
        sa.Column("after_mission_id", sa.Integer(), nullable=False),
        sa.Column("strategy", sa.String(length=40), nullable=False),
        sa.Column("pixels", sa.JSON(), nullable=False),
        sa.Column("count", sa.Integer(), nullable=False),
        sa.Column("created_at", service.core.models.UTCDateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["after_mission_id"],
            ["mission.id"],
            name=op.f("fk_pseudo_label_after_mission_id_mission"),
        ),
        sa.ForeignKeyConstraint(
            ["frame_id"], ["frame.id"], name=op.f("fk_pseudo_label_frame_id_frame")
        ),
        sa.ForeignKeyConstraint(
            ["model_version_id"],
            ["model_version.id"],
            name=op.f("fk_pseudo_label_model_version_id_model_version"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_pseudo_label")),
    )
    with op.batch_alter_table("pseudo_label", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_pseudo_label_frame_id"), ["frame_id"], unique=False)

    op.create_table(
        "pixel_answer",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("query_id", sa.Integer(), nullable=False),
        sa.Column("class_id", sa.Integer(), nullable=True),
        sa.Column("principal_id", sa.Integer(), nullable=False),
        sa.Column("answered_at", service.core.models.UTCDateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["principal_id"], ["principal.id"], name=op.f("fk_pixel_answer_principal_id_principal")
        ),
        sa.ForeignKeyConstraint(
            ["query_id"], ["pixel_query.id"], name=op.f("fk_pixel_answer_query_id_pixel_query")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_pixel_answer")),
    )
    with op.batch_alter_table("pixel_answer", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_pixel_answer_query_id"), ["query_id"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("environment", schema=None) as batch_op:
        batch_op.drop_constraint(
            op.f("fk_environment_current_model_id_model_version"), type_="foreignkey"
        )
        batch_op.drop_constraint(
            op.f("fk_environment_pretrained_model_id_model_version"), type_="foreignkey"
        )
    with op.batch_alter_table("pixel_answer", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_pixel_answer_query_id"))

    op.drop_table("pixel_answer")
    with op.batch_alter_table("pseudo_label", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_pseudo_label_frame_id"))

    op.drop_table("pseudo_label")
    with op.batch_alter_table("pixel_query", schema=None) as batch_op:
        batch_op.drop_index("ix_pixel_query_task_open")
        batch_op.drop_index(batch_op.f("ix_pixel_query_task_id"))

    op.drop_table("pixel_query")
    with op.batch_alter_table("map_snapshot", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_map_snapshot_environment_id"))

    op.drop_table("map_snapshot")
    with op.batch_alter_table("evaluation", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_evaluation_environment_id"))

    op.drop_table("evaluation")
    with op.batch_alter_table("model_version", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_model_version_environment_id"))

    op.drop_table("model_version")
    with op.batch_alter_table("label_task", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_label_task_mission_id"))

    op.drop_table("label_task")
    with op.batch_alter_table("job", schema=None) as batch_op:
        batch_op.drop_index("ix_job_status_created")
        batch_op.drop_index(batch_op.f("ix_job_environment_id"))

    op.drop_table("job")
    with op.batch_alter_table("frame", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_frame_mission_id"))

    op.drop_table("frame")
    with op.batch_alter_table("mission", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_mission_environment_id"))

    op.drop_table("mission")
    with op.batch_alter_table("evaluation_image", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_evaluation_image_environment_id"))

    op.drop_table("evaluation_image")
    op.drop_table("principal")
    op.drop_table("environment")
