"""Request and response bodies of the operator / vehicle REST API."""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

POTSDAM_CLASSES: list[dict[str, Any]] = [
    {"id": 0, "name": "void", "color": [0, 0, 0]},
    {"id": 1, "name": "impervious surfaces", "color": [255, 255, 255]},
    {"id": 2, "name": "building", "color": [0, 0, 255]},
    {"id": 3, "name": "low vegetation", "color": [0, 255, 255]},
    {"id": 4, "name": "tree", "color": [0, 255, 0]},
    {"id": 5, "name": "car", "color": [255, 255, 0]},
    {"id": 6, "name": "clutter", "color": [255, 0, 0]},
]


INT32_MAX = 2**31 - 1  # integer columns are 32-bit on PostgreSQL


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


ModelT = TypeVar("ModelT", bound=BaseModel)


def from_row(model: type[ModelT], row: object, **values: Any) -> ModelT:
    """A response ``model`` with each field read from the attribute of ``row`` (an ORM row)
    of the same name, except those given in ``values`` (computed by the caller)."""
    read = {name: getattr(row, name) for name in model.model_fields if name not in values}
    return model.model_validate(read | values)


class ClassSpec(Strict):
    id: int = Field(ge=0, le=255)
    name: str = Field(min_length=1, max_length=100)
    color: tuple[int, int, int]

    @field_validator("color")
    @classmethod
    def _rgb(cls, value: tuple[int, int, int]) -> tuple[int, int, int]:
        if any(not 0 <= c <= 255 for c in value):
            raise ValueError(f"colour {value} has a channel outside 0..255")
        return value


# A map cell is at least a millimetre: finer ones overflow the footprint arithmetic.
MIN_RESOLUTION_M = 1e-3


class EnvironmentCreate(Strict):
    name: str = Field(min_length=1, max_length=200)
    width_m: float = Field(gt=0, le=100_000)
    height_m: float = Field(gt=0, le=100_000)
    resolution_m: float = Field(ge=MIN_RESOLUTION_M, le=100)
    classes: list[ClassSpec] = Field(
        default_factory=lambda: [ClassSpec.model_validate(c) for c in POTSDAM_CLASSES],
        min_length=2,
        max_length=64,
    )
    void_id: int = 0

    @model_validator(mode="after")
    def _consistent(self) -> EnvironmentCreate:
        ids = [c.id for c in self.classes]
        if sorted(ids) != list(range(len(ids))):
            raise ValueError(f"class ids must be 0..{len(ids) - 1} without gaps; got {ids}")
        if self.void_id not in ids:
            raise ValueError(f"void_id {self.void_id} is not one of the class ids {ids}")
        rows, cols = self.shape
        if rows < 1 or cols < 1:
            raise ValueError(
                f"the map would be {rows}x{cols} cells ({self.width_m} m x {self.height_m} m at "
                f"{self.resolution_m} m); it needs at least 1 cell per side"
            )
        return self

    @property
    def shape(self) -> tuple[int, int]:
        """Map size in cells (rows, cols), as ``service.maps.area.area_shape`` rounds it."""
        return round(self.height_m / self.resolution_m), round(self.width_m / self.resolution_m)


class EnvironmentOut(BaseModel):
    id: int
    name: str
    width_m: float
    height_m: float
    resolution_m: float
    rows: int
    cols: int
    classes: list[ClassSpec]
    void_id: int
    current_model_version: int | None
    model_error: str | None = None  # why the current version could not be loaded, if so
    created_at: dt.datetime


class Pose(Strict):
    x: float
    y: float
    z: float


# The largest camera a mission may have (its frames are camera_px² px).
MAX_CAMERA_PX = 4096

# The label selection strategies service.labels.selection implements (its HUMAN_STRATEGIES
# and PSEUDO_STRATEGIES are these); "dense" labels every pixel of the waypoint images.
HumanStrategy = Literal[
    "impurity_random", "impurity_top", "uncertainty_random", "random_uncertainty", "random", "dense"
]
PseudoStrategy = Literal["uncertainty_random", "random", "dist_align", "none"]


def scale_alpha(alpha_ref: int, image_px: int, ref_px: int = 400) -> int:
    """The per-image pixel budget scaled with image area (α = 1000 for a 400² image, the
    paper's; a mission that names no α gets this); >= 1."""
    if alpha_ref < 0 or image_px < 1 or ref_px < 1:
        raise ValueError(
            f"scale_alpha got alpha_ref={alpha_ref}, image_px={image_px}, ref_px={ref_px}; "
            "expected alpha_ref >= 0 and positive sizes"
        )
    return max(1, round(alpha_ref * (image_px / ref_px) ** 2))


class MissionCreate(Strict):
    planner: Literal["frontier", "coverage", "random"] = "frontier"
    budget_s: float = Field(gt=0, le=100_000)
    altitude_m: float = Field(gt=0, le=10_000)
    camera_px: int = Field(gt=0, le=MAX_CAMERA_PX)
    half_fov_deg: float = Field(default=45.0, gt=0, lt=90)
    v_max: float = Field(default=2.0, gt=0, le=1000)
    a_max: float = Field(default=2.0, gt=0, le=1000)
    capture_spacing_m: float = Field(default=20.0, gt=0, le=100_000)
    lane_spacing_m: float | None = Field(default=None, gt=0, le=100_000)
    step_px: int = Field(default=100, gt=0, le=MAX_CAMERA_PX)
    c_u: float = Field(default=0.2, ge=0, le=1e6)
    human_strategy: HumanStrategy = "impurity_random"
    human_alpha: int | None = Field(default=None, gt=0)
    human_beta: float = Field(default=0.05, gt=0, le=1)
    pseudo_strategy: PseudoStrategy = "uncertainty_random"
    pseudo_alpha: int | None = Field(default=None, gt=0)
    pseudo_beta: float = Field(default=0.05, gt=0, le=1)
    seed: int = Field(default=0, ge=0, le=INT32_MAX)
    repeat_share: float | None = Field(
        default=None,
        ge=0,
        le=1,
        description="share of pixel queries asked of two annotators (a third when they "
        "disagree), drawn per query with the mission's seed; null: the service's "
        "IPP_REPEAT_SHARE (default 0: one answer per query)",
    )

    @field_validator("repeat_share", mode="before")
    @classmethod
    def _share_is_a_number(cls, value: object) -> object:
        if isinstance(value, bool):  # JSON true would pass as 1.0
            raise ValueError(f"repeat_share must be a number in [0, 1], got {value!r}")
        return value

    @model_validator(mode="after")
    def _alpha_within_image(self) -> MissionCreate:
        # α pixels are picked per image (Eq. 4): never more than an image has.
        pixels = self.camera_px**2
        for name in ("human_alpha", "pseudo_alpha"):
            alpha = getattr(self, name)
            if alpha is not None and alpha > pixels:
                raise ValueError(
                    f"{name}={alpha} is more than the {pixels} pixels of a "
                    f"{self.camera_px}x{self.camera_px} frame"
                )
        return self


class MissionOut(BaseModel):
    id: int
    environment_id: int
    index: int
    status: str
    planner: str
    budget_s: float
    budget_used_s: float
    budget_left_s: float
    altitude_m: float
    camera_px: int
    half_fov_deg: float
    capture_spacing_m: float
    human_strategy: str
    human_alpha: int
    human_beta: float
    pseudo_strategy: str
    pseudo_alpha: int
    pseudo_beta: float
    repeat_share: float
    start_pose: Pose
    waypoints: list[Pose]
    frames: int
    waypoint_frames: int
    tasks: int
    tasks_done: int
    created_at: dt.datetime
    completed_at: dt.datetime | None
    vehicle_id: int | None = Field(
        default=None, description="the vehicle that flies it (null until one does)"
    )
    error: str | None
    end_reason: str | None = Field(
        default=None,
        description="why the flight ended: the planner's reason (no candidate pose reachable "
        "within the budget left), completed on request before that, or aborted by whom; "
        "null while it flies",
    )
    completion_job_id: int | None = Field(
        default=None,
        description="while it is 'completing': the job that makes its labelling tasks (the "
        "mission's events say when they exist: tasks.created, mission.status)",
    )


class FrameMeta(Strict):
    seq: int = Field(ge=0, le=INT32_MAX)
    kind: Literal["waypoint", "in_between"]
    pose: Pose


class FrameOut(BaseModel):
    id: int
    mission_id: int
    seq: int
    kind: str
    pose: Pose
    width_px: int
    height_px: int
    sha256: str
    captured_at: dt.datetime
    image_url: str


class NextWaypoint(BaseModel):
    done: bool = False
    pose: Pose | None = None
    eta_s: float | None = None
    budget_left_s: float
    reason: str | None = None


class FusionPending(BaseModel):
    """202 from next-waypoint: the mission's frames are still being fused; nothing was charged."""

    pending: bool = True
    frames_pending: int
    retry_after_s: float
    detail: str


class EvaluationImageOut(BaseModel):
    id: int
    environment_id: int
    split: str
    width_px: int
    height_px: int
    sha256: str


class JobOut(BaseModel):
    id: int
    kind: str
    number: int = Field(
        description="its place among the area's jobs of its kind, from 1 (training run 3, "
        "map rebuild 2): ids count every kind together"
    )
    environment_id: int
    mission_id: int | None
    status: str
    attempts: int
    max_attempts: int
    progress: dict[str, Any]
    result: dict[str, Any]
    error: str | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None


class EpochOut(BaseModel):
    """One validated epoch of a training run."""

    epoch: int = Field(ge=1, description="counted from 1, as the runs table counts them")
    val_miou: float | None = Field(description="validation mIoU after it, 0..1")


class WaitTimes(BaseModel):
    """From a mission's last answer (its last labelling task done) to the model trained on
    it: seconds until its training job was queued, started, finished its first epoch, until
    the evaluated model was promoted, and until the area's maps were re-fused with it (its
    map rebuild done: the next mission plans on those maps). Null where a step has no time."""

    labels_done_at: dt.datetime
    queued_s: float | None
    started_s: float | None
    first_epoch_s: float | None
    promoted_s: float | None
    maps_rebuilt_s: float | None = None


class HistoryRow(BaseModel):
    mission_id: int | None
    mission_index: int | None
    model_version: int
    miou: float
    miou_ci_low: float | None = None  # bootstrap 95 % interval over the test images
    miou_ci_high: float | None = None
    test_images: int | None = None
    accuracy: float
    per_class_iou: dict[str, float]
    human_pixels: int
    pseudo_pixels: int
    human_images: int
    pseudo_images: int
    waypoint_frames: int
    mission_started_at: dt.datetime | None
    mission_completed_at: dt.datetime | None
    evaluated_at: dt.datetime
    wait: WaitTimes | None = Field(
        default=None,
        description="the wait from the mission's last answer to this model (missions only)",
    )


class ModelVersionOut(BaseModel):
    id: int
    environment_id: int
    version: int
    parent_id: int | None
    job_id: int | None
    val_miou: float | None
    width: str
    created_at: dt.datetime
    current: bool = Field(description="whether this is the area's current model")
    parent_version: int | None = Field(description="the parent's version number")
    promotion_rule: Literal["pretrained", "newest_labels", "stored"] = Field(
        description="why it became current when it was made: `pretrained` (the area's "
        "starting model), `newest_labels` (every training's model is promoted, whatever its "
        "val mIoU), `stored` (made by no job)"
    )
    promoted_because: str = Field(description="the promotion rule in a sentence")


class ModelActivationOut(BaseModel):
    id: int
    environment_id: int
    model_version_id: int
    version: int = Field(description="the activated model's version number")
    previous_model_version_id: int | None
    previous_version: int | None
    reason: Literal["promoted", "rollback", "activate"]
    principal: str | None = Field(description="who activated it; null for a promotion")
    job_id: int | None = Field(
        description="the training that made it (promoted) or the map rebuild it queued"
    )
    created_at: dt.datetime
