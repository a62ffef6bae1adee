"""Pretraining of an area: upload its labelled dataset image by image, queue a run, watch it."""

from __future__ import annotations

import re
from typing import Annotated, Literal

from fastapi import APIRouter, Form
from pydantic import BaseModel
from sqlalchemy.orm import Session

from service.api.deps import AnyRole, IdPath, Operator, RuntimeDep, SessionDep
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
from service.core.models import Job
from service.core.schemas import JobOut
from service.jobs.pretraining import uploaded_dataset_dir
from service.learning.datasets import DatasetError, dataset_files

router = APIRouter(tags=["pretraining"], responses=ERROR_RESPONSES)

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$")


class PretrainingImageOut(BaseModel):
    environment_id: int
    split: Literal["train", "val"]
    name: str
    width_px: int
    height_px: int
    sha256: str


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
    pair = upload.checked(name=stem)
    folder = uploaded_dataset_dir(upload.runtime.settings, env.id) / split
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
def get_pretraining_run(run_id: IdPath, session: SessionDep, _who: AnyRole) -> JobOut:
    """Status, progress (epoch, val mIoU), result and error of a pretraining run."""
    return job_out(session, _pretraining_run(session, run_id))


@router.post("/pretraining-runs/{run_id}/cancel")
def cancel_pretraining_run(run_id: IdPath, session: SessionDep, _who: Operator) -> JobOut:
    """Cancel a queued run at once, or ask a running one to stop (within a few steps); no
    version is made and the area keeps its model. 409 once the run has ended."""
    return job_out(session, queue.cancel(session, _pretraining_run(session, run_id)))
