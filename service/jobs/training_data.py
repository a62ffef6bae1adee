"""Training data from the database: every finished labelling task as a sparse (or dense)
mask, the newest pseudo labels of every in-between frame, and the evaluation images."""

from __future__ import annotations

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.core.images import decode_label_png, decode_rgb_png
from service.core.lifecycle import TaskStatus
from service.core.models import (
    Environment,
    EvaluationImage,
    Frame,
    LabelTask,
    Mission,
    PixelQuery,
    PseudoLabel,
)
from service.learning.data import LabelledImage


def human_images(session: Session, env: Environment) -> tuple[list[LabelledImage], int]:
    """Every finished labelling task of the area as a sparse (or dense) mask, void elsewhere."""
    tasks = session.execute(
        select(LabelTask.id, LabelTask.kind, LabelTask.mask_png, Frame.image_png)
        .join(Frame, LabelTask.frame_id == Frame.id)
        .join(Mission, LabelTask.mission_id == Mission.id)
        .where(Mission.environment_id == env.id, LabelTask.status == TaskStatus.DONE)
        .order_by(LabelTask.id)
    ).all()
    images, pixels = [], 0
    for task_id, kind, mask_png, image_png in tasks:
        rgb = decode_rgb_png(image_png)
        if kind == "dense":
            if mask_png is None:
                continue
            mask = decode_label_png(mask_png)
        else:
            answers = session.execute(
                select(PixelQuery.row, PixelQuery.col, PixelQuery.class_id).where(
                    PixelQuery.task_id == task_id, PixelQuery.class_id.is_not(None)
                )
            ).all()
            mask = np.full(rgb.shape[:2], env.void_id, np.uint8)
            if answers:
                a = np.asarray(answers, np.int64)
                mask[a[:, 0], a[:, 1]] = a[:, 2]
        labelled = int(np.count_nonzero(mask != env.void_id))
        if labelled:
            images.append(LabelledImage(rgb=rgb, mask=mask, source="human"))
            pixels += labelled
    return images, pixels


def pseudo_images(session: Session, env: Environment) -> tuple[list[LabelledImage], int]:
    """The newest pseudo labels of every in-between frame of the area."""
    newest = (
        select(func.max(PseudoLabel.id))
        .join(Frame, PseudoLabel.frame_id == Frame.id)
        .join(Mission, Frame.mission_id == Mission.id)
        .where(Mission.environment_id == env.id)
        .group_by(PseudoLabel.frame_id)
    )
    rows = session.execute(
        select(PseudoLabel.pixels, Frame.image_png)
        .join(Frame, PseudoLabel.frame_id == Frame.id)
        .where(PseudoLabel.id.in_(newest), PseudoLabel.count > 0)
        .order_by(PseudoLabel.frame_id)
    ).all()
    images, pixels = [], 0
    for labelled, image_png in rows:
        rgb = decode_rgb_png(image_png)
        mask = np.full(rgb.shape[:2], env.void_id, np.uint8)
        a = np.asarray(labelled, np.int64).reshape(-1, 3)
        a = a[a[:, 2] != env.void_id]
        mask[a[:, 0], a[:, 1]] = a[:, 2]
        images.append(LabelledImage(rgb=rgb, mask=mask, source="pseudo"))
        pixels += len(a)
    return images, pixels


def evaluation_images(session: Session, env_id: int, split: str) -> list[LabelledImage]:
    rows = session.execute(
        select(EvaluationImage.image_png, EvaluationImage.labels_png)
        .where(EvaluationImage.environment_id == env_id, EvaluationImage.split == split)
        .order_by(EvaluationImage.id)
    ).all()
    return [
        LabelledImage(rgb=decode_rgb_png(i), mask=decode_label_png(m), source="human")
        for i, m in rows
    ]
