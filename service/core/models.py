"""ORM models (SQLAlchemy 2, typed). The schema itself is made by Alembic (``migrations/``)."""

from __future__ import annotations

import datetime as dt
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """Timezone-aware UTC on every backend (SQLite drops the offset otherwise)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Dialect) -> Any:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given; use an aware UTC datetime")
        return value.astimezone(dt.UTC)

    def process_result_value(self, value: Any, dialect: Dialect) -> dt.datetime | None:
        if value is None:
            return None
        assert isinstance(value, dt.datetime)
        return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value.astimezone(dt.UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        dt.datetime: UTCDateTime(),
        dict[str, Any]: JSON,
        list[Any]: JSON,
    }


class Principal(Base):
    """Someone holding a bearer token: an operator, a vehicle or an annotator."""

    __tablename__ = "principal"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    role: Mapped[str] = mapped_column(String(20))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    # A token is never deleted: revoking keeps the row, so answers keep their author.
    expires_at: Mapped[dt.datetime | None] = mapped_column()
    revoked_at: Mapped[dt.datetime | None] = mapped_column()


class Environment(Base):
    """An area: its extent, map resolution and class set."""

    __tablename__ = "environment"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    width_m: Mapped[float] = mapped_column(Float)
    height_m: Mapped[float] = mapped_column(Float)
    resolution_m: Mapped[float] = mapped_column(Float)
    classes: Mapped[list[Any]] = mapped_column(JSON)
    void_id: Mapped[int] = mapped_column(Integer, default=0)
    current_model_id: Mapped[int | None] = mapped_column(
        ForeignKey("model_version.id", use_alter=True, ondelete="SET NULL")
    )
    pretrained_model_id: Mapped[int | None] = mapped_column(
        ForeignKey("model_version.id", use_alter=True, ondelete="SET NULL")
    )
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Mission(Base):
    __tablename__ = "mission"
    __table_args__ = (UniqueConstraint("environment_id", "index"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    environment_id: Mapped[int] = mapped_column(ForeignKey("environment.id"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(20), default="flying")
    planner: Mapped[str] = mapped_column(String(20))
    budget_s: Mapped[float] = mapped_column(Float)
    budget_used_s: Mapped[float] = mapped_column(Float, default=0.0)
    altitude_m: Mapped[float] = mapped_column(Float)
    camera_px: Mapped[int] = mapped_column(Integer)
    half_fov_deg: Mapped[float] = mapped_column(Float)
    v_max: Mapped[float] = mapped_column(Float)
    a_max: Mapped[float] = mapped_column(Float)
    capture_spacing_m: Mapped[float] = mapped_column(Float)
    lane_spacing_m: Mapped[float | None] = mapped_column(Float)
    step_px: Mapped[int] = mapped_column(Integer, default=100)
    c_u: Mapped[float] = mapped_column(Float, default=0.2)
    human_strategy: Mapped[str] = mapped_column(String(40))
    human_alpha: Mapped[int] = mapped_column(Integer)
    human_beta: Mapped[float] = mapped_column(Float)
    pseudo_strategy: Mapped[str] = mapped_column(String(40))
    pseudo_alpha: Mapped[int] = mapped_column(Integer)
    pseudo_beta: Mapped[float] = mapped_column(Float)
    seed: Mapped[int] = mapped_column(Integer, default=0)
    # The share of pixel queries asked of two annotators (a third when they disagree).
    repeat_share: Mapped[float] = mapped_column(Float, server_default="0")
    start_x: Mapped[float] = mapped_column(Float)
    start_y: Mapped[float] = mapped_column(Float)
    # Where the vehicle is, as far as the budget account knows (the last waypoint granted).
    pose_x: Mapped[float] = mapped_column(Float)
    pose_y: Mapped[float] = mapped_column(Float)
    waypoints: Mapped[list[Any]] = mapped_column(JSON, default=list)
    # The vehicle that flies it: the one that created it, else the first to fly it.
    vehicle_id: Mapped[int | None] = mapped_column(ForeignKey("principal.id"))
    error: Mapped[str | None] = mapped_column(Text)
    # Why the flight ended: the planner's reason, a completion on request, or an abort.
    end_reason: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    completed_at: Mapped[dt.datetime | None] = mapped_column()


class Frame(Base):
    __tablename__ = "frame"
    __table_args__ = (UniqueConstraint("mission_id", "seq"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    mission_id: Mapped[int] = mapped_column(ForeignKey("mission.id"), index=True)
    seq: Mapped[int] = mapped_column(Integer)
    kind: Mapped[str] = mapped_column(String(20))
    x: Mapped[float] = mapped_column(Float)
    y: Mapped[float] = mapped_column(Float)
    z: Mapped[float] = mapped_column(Float)
    width_px: Mapped[int] = mapped_column(Integer)
    height_px: Mapped[int] = mapped_column(Integer)
    image_png: Mapped[bytes] = mapped_column(LargeBinary)
    sha256: Mapped[str] = mapped_column(String(64))
    captured_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class ModelVersion(Base):
    __tablename__ = "model_version"
    __table_args__ = (UniqueConstraint("environment_id", "version"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    environment_id: Mapped[int] = mapped_column(ForeignKey("environment.id"), index=True)
    version: Mapped[int] = mapped_column(Integer)
    parent_id: Mapped[int | None] = mapped_column(ForeignKey("model_version.id"))
    checkpoint_path: Mapped[str] = mapped_column(String(1000))
    width: Mapped[str] = mapped_column(String(20))
    job_id: Mapped[int | None] = mapped_column(ForeignKey("job.id"))
    val_miou: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class ModelActivation(Base):
    """A change of an area's current model: a promotion after training, or an operator's
    activation of a stored version (``rollback`` to an earlier one, ``activate`` a later)."""

    __tablename__ = "model_activation"
    id: Mapped[int] = mapped_column(primary_key=True)
    environment_id: Mapped[int] = mapped_column(ForeignKey("environment.id"), index=True)
    model_version_id: Mapped[int] = mapped_column(ForeignKey("model_version.id"))
    previous_model_version_id: Mapped[int | None] = mapped_column(ForeignKey("model_version.id"))
    reason: Mapped[str] = mapped_column(String(20))  # promoted | rollback | activate
    # Who made it current: the operator; None for a promotion by a worker's training job.
    principal_id: Mapped[int | None] = mapped_column(ForeignKey("principal.id"))
    # The job that made the version (promotion) or rebuilds the maps with it (activation).
    job_id: Mapped[int | None] = mapped_column(ForeignKey("job.id"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class LabelTask(Base):
    """One per waypoint frame: sparse pixel queries, or one dense mask."""

    __tablename__ = "label_task"
    id: Mapped[int] = mapped_column(primary_key=True)
    mission_id: Mapped[int] = mapped_column(ForeignKey("mission.id"), index=True)
    frame_id: Mapped[int] = mapped_column(ForeignKey("frame.id"), unique=True)
    kind: Mapped[str] = mapped_column(String(10))  # sparse | dense
    status: Mapped[str] = mapped_column(String(10), default="open")  # open | done
    lease_holder_id: Mapped[int | None] = mapped_column(ForeignKey("principal.id"))
    lease_expires_at: Mapped[dt.datetime | None] = mapped_column()
    mask_png: Mapped[bytes | None] = mapped_column(LargeBinary)
    mask_by_id: Mapped[int | None] = mapped_column(ForeignKey("principal.id"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    completed_at: Mapped[dt.datetime | None] = mapped_column()
    # Counters kept with the answers (by the annotator API), so progress reads no queries.
    # query_count is set when the task is made (NULL: counted from pixel_query on read).
    query_count: Mapped[int | None] = mapped_column(Integer)
    answered_count: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    unsure_count: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    # Queries asked of several annotators (0: every query takes one answer, leases as before).
    repeat_count: Mapped[int] = mapped_column(Integer, server_default="0")


class PixelQuery(Base):
    """A pixel to label; its current answer is kept here, every answer in PixelAnswer.

    A repeated query (``votes_needed`` 2, or 3 once two annotators disagreed) keeps one
    answer per annotator in QueryVote; ``answered`` then means it has the answers it needs
    and ``class_id`` is their majority (None: unsure, or a three-way tie)."""

    __tablename__ = "pixel_query"
    __table_args__ = (Index("ix_pixel_query_task_open", "task_id", "answered"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    task_id: Mapped[int] = mapped_column(ForeignKey("label_task.id"), index=True)
    row: Mapped[int] = mapped_column(Integer)
    col: Mapped[int] = mapped_column(Integer)
    answered: Mapped[bool] = mapped_column(Boolean, default=False)
    class_id: Mapped[int | None] = mapped_column(Integer)  # None with answered = unsure
    answered_by_id: Mapped[int | None] = mapped_column(ForeignKey("principal.id"))
    answered_at: Mapped[dt.datetime | None] = mapped_column()
    votes_needed: Mapped[int] = mapped_column(Integer, server_default="1")


class QueryVote(Base):
    """One annotator's current answer to a repeated query (None: unsure)."""

    __tablename__ = "query_vote"
    query_id: Mapped[int] = mapped_column(ForeignKey("pixel_query.id"), primary_key=True)
    principal_id: Mapped[int] = mapped_column(ForeignKey("principal.id"), primary_key=True)
    class_id: Mapped[int | None] = mapped_column(Integer)
    answered_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class LabelCount(Base):
    """Per task and annotator: current answers that are theirs (unsure of those), and every
    answer they gave; kept in the answers' transaction (the annotator API's counters module)."""

    __tablename__ = "label_count"
    task_id: Mapped[int] = mapped_column(ForeignKey("label_task.id"), primary_key=True)
    principal_id: Mapped[int] = mapped_column(ForeignKey("principal.id"), primary_key=True)
    answered: Mapped[int] = mapped_column(Integer, default=0)
    unsure: Mapped[int] = mapped_column(Integer, default=0)
    given: Mapped[int] = mapped_column(Integer, default=0)


class AnnotatorCount(Base):
    """Per mission and annotator, the sums progress shows: current answers that are theirs
    (unsure of those), answers given, tasks holding a current answer or mask of theirs
    (done of those), masks; kept with the answers (the annotator API's counters module)."""

    __tablename__ = "annotator_count"
    mission_id: Mapped[int] = mapped_column(ForeignKey("mission.id"), primary_key=True)
    principal_id: Mapped[int] = mapped_column(ForeignKey("principal.id"), primary_key=True)
    answered: Mapped[int] = mapped_column(Integer, default=0)
    unsure: Mapped[int] = mapped_column(Integer, default=0)
    given: Mapped[int] = mapped_column(Integer, default=0)
    tasks: Mapped[int] = mapped_column(Integer, default=0)
    tasks_done: Mapped[int] = mapped_column(Integer, default=0)
    masks: Mapped[int] = mapped_column(Integer, default=0)


class PixelAnswer(Base):
    """History of answers: who said what, when."""

    __tablename__ = "pixel_answer"
    id: Mapped[int] = mapped_column(primary_key=True)
    query_id: Mapped[int] = mapped_column(ForeignKey("pixel_query.id"), index=True)
    class_id: Mapped[int | None] = mapped_column(Integer)
    principal_id: Mapped[int] = mapped_column(ForeignKey("principal.id"))
    answered_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class PseudoLabel(Base):
    """Sparse pseudo labels of one in-between frame, rendered from the map of one model."""

    __tablename__ = "pseudo_label"
    id: Mapped[int] = mapped_column(primary_key=True)
    frame_id: Mapped[int] = mapped_column(ForeignKey("frame.id"), index=True)
    model_version_id: Mapped[int | None] = mapped_column(ForeignKey("model_version.id"))
    after_mission_id: Mapped[int] = mapped_column(ForeignKey("mission.id"))
    strategy: Mapped[str] = mapped_column(String(40))
    pixels: Mapped[list[Any]] = mapped_column(JSON)  # [[row, col, class_id], ...]
    count: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Job(Base):
    __tablename__ = "job"
    __table_args__ = (Index("ix_job_status_created", "status", "id"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(String(20))  # train | rebuild_maps | pretrain
    environment_id: Mapped[int] = mapped_column(ForeignKey("environment.id"), index=True)
    mission_id: Mapped[int | None] = mapped_column(ForeignKey("mission.id"))
    status: Mapped[str] = mapped_column(String(20), default="queued")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    worker: Mapped[str | None] = mapped_column(String(200))
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column()
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    payload: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    progress: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    result: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column()
    finished_at: Mapped[dt.datetime | None] = mapped_column()


class Evaluation(Base):
    __tablename__ = "evaluation"
    id: Mapped[int] = mapped_column(primary_key=True)
    environment_id: Mapped[int] = mapped_column(ForeignKey("environment.id"), index=True)
    mission_id: Mapped[int | None] = mapped_column(ForeignKey("mission.id"))
    model_version_id: Mapped[int] = mapped_column(ForeignKey("model_version.id"))
    job_id: Mapped[int | None] = mapped_column(ForeignKey("job.id"))
    miou: Mapped[float] = mapped_column(Float)
    accuracy: Mapped[float] = mapped_column(Float)
    per_class_iou: Mapped[dict[str, Any]] = mapped_column(JSON)
    human_pixels: Mapped[int] = mapped_column(Integer)
    pseudo_pixels: Mapped[int] = mapped_column(Integer)
    human_images: Mapped[int] = mapped_column(Integer, default=0)
    pseudo_images: Mapped[int] = mapped_column(Integer, default=0)
    # Bootstrap 95 % interval of the mIoU over the test images (None for older rows).
    miou_ci_low: Mapped[float | None] = mapped_column(Float)
    miou_ci_high: Mapped[float | None] = mapped_column(Float)
    test_images: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class EvaluationImage(Base):
    __tablename__ = "evaluation_image"
    id: Mapped[int] = mapped_column(primary_key=True)
    environment_id: Mapped[int] = mapped_column(ForeignKey("environment.id"), index=True)
    split: Mapped[str] = mapped_column(String(10))  # test | val
    width_px: Mapped[int] = mapped_column(Integer)
    height_px: Mapped[int] = mapped_column(Integer)
    image_png: Mapped[bytes] = mapped_column(LargeBinary)
    labels_png: Mapped[bytes] = mapped_column(LargeBinary)
    sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class MapSnapshot(Base):
    """The maps with one model up to a frame: as they stood when a mission completed (for
    history and pictures), as a rebuild after a re-training made them, or as the service held
    them when a flight ended (its completion job adopts them; removed when it succeeds)."""

    __tablename__ = "map_snapshot"
    id: Mapped[int] = mapped_column(primary_key=True)
    environment_id: Mapped[int] = mapped_column(ForeignKey("environment.id"), index=True)
    mission_id: Mapped[int] = mapped_column(ForeignKey("mission.id"))
    model_version_id: Mapped[int | None] = mapped_column(ForeignKey("model_version.id"))
    kind: Mapped[str] = mapped_column(String(20))  # mission_end | rebuild | flight_end
    last_frame_id: Mapped[int] = mapped_column(Integer)  # every frame up to it is fused
    data_npz: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Event(Base):
    """Something that changed, for live clients (``GET /events``): written in the transaction
    of the change it reports, so an event exists exactly when its change was committed. The id
    orders them (the SSE id a client resumes from)."""

    __tablename__ = "event"
    id: Mapped[int] = mapped_column(primary_key=True, autoincrement=True)
    environment_id: Mapped[int | None] = mapped_column(ForeignKey("environment.id"), index=True)
    kind: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    data: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
