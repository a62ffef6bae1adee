"""Pretraining of an area: upload its labelled dataset image by image, queue a run, watch it."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Literal

import yaml
from fastapi import APIRouter, Form
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy.orm import Session

from service.api.deps import AnyRole, IdPath, Operator, ReadSessionDep, RuntimeDep, SessionDep
from service.api.environments import LabelledUploadDep
from service.api.jobs import job_out
from service.core import queue
from service.core.errors import (
    ERROR_RESPONSES,
    QUEUE_FULL,
    Conflict,
    NotFound,
    Unprocessable,
)
from service.core.images import sha256
from service.core.lookup import get_environment
from service.core.models import Environment, Job
from service.core.schemas import JobOut
from service.jobs.pretraining import uploaded_dataset_dir
from service.learning.datasets import (
    CLASS_TABLE_NAMES,
    ClassTable,
    DatasetError,
    dataset_files,
    parse_class_table,
    read_class_table,
)
from service.learning.transfer import map_classes

router = APIRouter(tags=["pretraining"], responses=ERROR_RESPONSES)

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$")


class PretrainingImageOut(BaseModel):
    environment_id: int
    split: Literal["train", "val"]
    name: str
    width_px: int
    height_px: int
    sha256: str


class PretrainingClassIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: int = Field(ge=0, le=255, description="the id its label pixels hold")
    name: str = Field(min_length=1, max_length=100)
    area: str | None = Field(
        default=None,
        description="the area class it is, by name; absent: the area class of the same name, "
        "if any; null: none (its head row is not used)",
    )


class PretrainingClasses(BaseModel):
    """A pretraining dataset's own taxonomy (the `classes.yaml` of `ipp pretrain --dataset`)."""

    model_config = ConfigDict(extra="forbid")

    void: int | None = Field(default=None, ge=0, le=255, description="id of unlabelled pixels")
    classes: list[PretrainingClassIn] = Field(min_length=1, max_length=256)


class PretrainingClassesOut(PretrainingClasses):
    mapped: dict[str, str]  # area class -> dataset class whose head row it takes
    reinitialised: list[str]  # area classes with a fresh head row
    unused: list[str]  # dataset classes no area class takes


class PretrainingRunCreate(BaseModel):
    init: Literal["dataset", "random"] = "dataset"


@router.post("/environments/{env_id}/pretraining-images", status_code=201)
def upload_pretraining_image(
    _who: Operator,
    upload: LabelledUploadDep,
    split: Annotated[Literal["train", "val"], Form()],
    name: Annotated[str | None, Form(description="File name; default: the image's hash")] = None,
) -> PretrainingImageOut:
    """One densely labelled image of the area's pretraining dataset (`train` or `val`)."""
    env, image_png, labels_png = upload.env, upload.image_png, upload.labels_png
    stem = name.removesuffix(".png") if name is not None else sha256(image_png)[:16]
    if not _NAME.match(stem):
        raise Unprocessable(f"name {name!r} is not a plain file name (letters, digits, _ . -)")
    root = uploaded_dataset_dir(upload.runtime.settings, env.id)
    table = _stored_table(root)
    pair = upload.checked(name=stem, class_ids=table.label_ids if table else None)
    folder = root / split
    targets = [folder / kind / f"{stem}.png" for kind in ("images", "labels")]
    if targets[0].exists():
        raise Conflict(f"pretraining image {stem!r} exists already in split {split!r}.")
    for target, data in zip(targets, (image_png, labels_png), strict=True):
        target.parent.mkdir(parents=True, exist_ok=True)
        partial = target.with_suffix(".partial")
        partial.write_bytes(data)
        partial.replace(target)
    return PretrainingImageOut(
        environment_id=env.id,
        split=split,
        name=stem,
        width_px=pair.size[1],
        height_px=pair.size[0],
        sha256=sha256(image_png),
    )


def _stored_table(root: Path) -> ClassTable | None:
    try:
        return read_class_table(root)
    except DatasetError as exc:  # written by this service, so only a hand edit gets here
        raise Conflict(f"the area's stored pretraining class table is unreadable: {exc}") from exc


def _classes_out(table: ClassTable, env: Environment) -> PretrainingClassesOut:
    transfer = map_classes(table, env.classes, env.void_id)
    return PretrainingClassesOut.model_validate({**table.as_mapping(), **transfer.as_json()})


@router.put("/environments/{env_id}/pretraining-classes")
def put_pretraining_classes(
    env_id: IdPath,
    spec: PretrainingClasses,
    session: SessionDep,
    runtime: RuntimeDep,
    _who: Operator,
) -> PretrainingClassesOut:
    """The taxonomy of the area's pretraining dataset, where its labels hold classes of their
    own (as Cityscapes' for Potsdam): images uploaded after it are checked against these ids,
    and pretraining re-initialises the head rows of the area classes no dataset class maps
    to. Put it before the first image; the same table again is harmless, another one is a
    409 once images are stored."""
    env = get_environment(session, env_id)
    root = uploaded_dataset_dir(runtime.settings, env.id)
    try:
        table = parse_class_table(spec.model_dump(exclude_unset=True), Path("the class table"))
        out = _classes_out(table, env)  # a class naming an area class the area lacks: 422
    except DatasetError as exc:
        raise Unprocessable(str(exc)) from exc
    stored = _stored_table(root)
    if stored is not None and stored.as_mapping() == table.as_mapping():
        return out
    images = sum(1 for _ in root.glob("*/images/*.png"))
    if images:
        held = "another class table" if stored else "the area's class ids"
        raise Conflict(
            f"environment {env.id} holds {images} pretraining image{'s' * (images != 1)} "
            f"labelled with {held}; "
            "the class table cannot change under them (use a new area)"
        )
    root.mkdir(parents=True, exist_ok=True)
    for other in CLASS_TABLE_NAMES:
        (root / other).unlink(missing_ok=True)
    partial = root / "classes.yaml.partial"
    partial.write_text(yaml.safe_dump(table.as_mapping(), sort_keys=False))
    partial.replace(root / "classes.yaml")
    return out


@router.get("/environments/{env_id}/pretraining-classes")
def get_pretraining_classes(
    env_id: IdPath, session: ReadSessionDep, runtime: RuntimeDep, _who: AnyRole
) -> PretrainingClassesOut:
    """The pretraining dataset's class table and the head rows it maps; 404 where the
    dataset's labels are the area's own ids."""
    env = get_environment(session, env_id)
    table = _stored_table(uploaded_dataset_dir(runtime.settings, env.id))
    if table is None:
        raise NotFound(
            f"environment {env.id} has no pretraining class table: its pretraining labels "
            "hold the area's class ids"
        )
    try:
        return _classes_out(table, env)
    except DatasetError as exc:
        raise Unprocessable(str(exc)) from exc


@router.post("/environments/{env_id}/pretraining-runs", status_code=201, responses=QUEUE_FULL)
def queue_pretraining_run(
    env_id: IdPath,
    spec: PretrainingRunCreate,
    session: SessionDep,
    runtime: RuntimeDep,
    _who: Operator,
) -> JobOut:
    """Store model version 0: pretrained on the uploaded dataset, or a random init."""
    env = get_environment(session, env_id)
    if spec.init == "dataset":
        try:
            dataset_files(uploaded_dataset_dir(runtime.settings, env.id))
        except DatasetError as exc:
            raise Unprocessable(
                f"environment {env.id} has no usable pretraining dataset: {exc}"
            ) from exc
    job = queue.enqueue(
        session,
        kind="pretrain",
        environment_id=env.id,
        payload={"init": spec.init},
        requested=True,
    )
    return job_out(session, job)


def _pretraining_run(session: Session, run_id: int) -> Job:
    job = session.get(Job, run_id)
    if job is None or job.kind != "pretrain":
        raise NotFound(f"Pretraining run {run_id} does not exist.")
    return job


@router.get("/pretraining-runs/{run_id}")
def get_pretraining_run(run_id: IdPath, session: ReadSessionDep, _who: AnyRole) -> JobOut:
    """Status, progress (epoch, val mIoU), result and error of a pretraining run."""
    return job_out(session, _pretraining_run(session, run_id))


@router.post("/pretraining-runs/{run_id}/cancel")
def cancel_pretraining_run(run_id: IdPath, session: SessionDep, _who: Operator) -> JobOut:
    """Cancel a queued run at once, or ask a running one to stop (within a few steps); no
    version is made and the area keeps its model. 409 once the run has ended."""
    return job_out(session, queue.cancel(session, _pretraining_run(session, run_id)))
