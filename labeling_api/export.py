"""Operator export of a mission's labels: human answers, dense masks and pseudo labels.

Human labels are the current answers of the mission's answered queries (unsure left out);
pseudo labels are the ``pseudo_label`` rows rendered after this mission (they sit on the
in-between frames of this and earlier missions). Where a frame has several pseudo-label rows
for the mission (maps rebuilt), the newest one counts.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Query, Response
from pydantic import BaseModel, Field
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.api.deps import MAX_ID, IdPath, Operator, SessionDep
from service.core.errors import ERROR_RESPONSES, NotFound, Unprocessable
from service.core.images import decode_label_png, encode_png
from service.core.models import Environment, Frame, LabelTask, Mission, PixelQuery, PseudoLabel

export_router = APIRouter(tags=["labels"], responses=ERROR_RESPONSES)


class FrameLabels(BaseModel):
    frame_id: int
    width_px: int
    height_px: int
    pixels: list[tuple[int, int, int]] = Field(description="[row, col, class_id] each")


class HumanLabels(FrameLabels):
    task_id: int


class DenseLabels(BaseModel):
    frame_id: int
    task_id: int
    width_px: int
    height_px: int
    mask_url: str


class PseudoLabels(FrameLabels):
    pseudo_label_id: int
    model_version_id: int | None
    strategy: str


class MissionLabels(BaseModel):
    mission_id: int
    environment_id: int
    void_id: int
    human: list[HumanLabels]
    dense: list[DenseLabels]
    pseudo: list[PseudoLabels]


def _mission(session: Session, mission_id: int) -> tuple[Mission, Environment]:
    mission = session.get(Mission, mission_id)
    if mission is None:
        raise NotFound(f"Mission {mission_id} does not exist.")
    env = session.get(Environment, mission.environment_id)
    assert env is not None
    return mission, env


def _human(session: Session, mission_id: int, frame_id: int | None) -> list[HumanLabels]:
    query = (
        select(
            LabelTask.id,
            LabelTask.frame_id,
            Frame.width_px,
            Frame.height_px,
            PixelQuery.row,
            PixelQuery.col,
            PixelQuery.class_id,
        )
        .join(PixelQuery, PixelQuery.task_id == LabelTask.id)
        .join(Frame, Frame.id == LabelTask.frame_id)
        .where(
            LabelTask.mission_id == mission_id,
            PixelQuery.answered,
            PixelQuery.class_id.is_not(None),
        )
        .order_by(LabelTask.frame_id, PixelQuery.id)
    )
    if frame_id is not None:
        query = query.where(LabelTask.frame_id == frame_id)
    out: dict[int, HumanLabels] = {}
    for task_id, fid, width, height, row, col, class_id in session.execute(query):
        labels = out.get(fid)
        if labels is None:
            labels = out[fid] = HumanLabels(
                frame_id=fid, task_id=task_id, width_px=width, height_px=height, pixels=[]
            )
        assert class_id is not None  # unsure answers are filtered out above
        labels.pixels.append((row, col, class_id))
    return list(out.values())


def _dense(
    session: Session, mission_id: int, frame_id: int | None
) -> list[tuple[LabelTask, Frame]]:
    query = (
        select(LabelTask, Frame)
        .join(Frame, Frame.id == LabelTask.frame_id)
        .where(LabelTask.mission_id == mission_id, LabelTask.mask_png.is_not(None))
        .order_by(LabelTask.frame_id)
    )
    if frame_id is not None:
        query = query.where(LabelTask.frame_id == frame_id)
    return list(session.execute(query))


def _pseudo(session: Session, mission_id: int, frame_id: int | None) -> list[PseudoLabels]:
    query = (
        select(PseudoLabel, Frame.width_px, Frame.height_px)
        .join(Frame, Frame.id == PseudoLabel.frame_id)
        .where(PseudoLabel.after_mission_id == mission_id)
        .order_by(PseudoLabel.frame_id, PseudoLabel.id)
    )
    if frame_id is not None:
        query = query.where(PseudoLabel.frame_id == frame_id)
    newest: dict[int, PseudoLabels] = {}
    for label, width, height in session.execute(query):
        newest[label.frame_id] = PseudoLabels(
            frame_id=label.frame_id,
            pseudo_label_id=label.id,
            model_version_id=label.model_version_id,
            strategy=label.strategy,
            width_px=width,
            height_px=height,
            pixels=[(int(r), int(c), int(k)) for r, c, k in label.pixels],
        )
    return list(newest.values())


def mission_labels(*, session: Session, mission_id: int) -> MissionLabels:
    mission, env = _mission(session, mission_id)
    return MissionLabels(
        mission_id=mission.id,
        environment_id=env.id,
        void_id=env.void_id,
        human=_human(session, mission.id, None),
        dense=[
            DenseLabels(
                frame_id=task.frame_id,
                task_id=task.id,
                width_px=frame.width_px,
                height_px=frame.height_px,
                mask_url=f"/missions/{mission.id}/labels?format=png&frame_id={task.frame_id}",
            )
            for task, frame in _dense(session, mission.id, None)
        ],
        pseudo=_pseudo(session, mission.id, None),
    )


def _paint(mask: np.ndarray[Any, np.dtype[np.uint8]], pixels: list[tuple[int, int, int]]) -> None:
    if not pixels:
        return
    table = np.asarray(pixels, dtype=np.int64)
    height, width = mask.shape
    inside = (table[:, 0] >= 0) & (table[:, 0] < height) & (table[:, 1] >= 0)
    inside &= table[:, 1] < width
    table = table[inside]
    mask[table[:, 0], table[:, 1]] = table[:, 2].astype(np.uint8)


def frame_mask_png(*, session: Session, mission_id: int, frame_id: int) -> bytes:
    """One frame's labels of the mission as a PNG of class ids, void where unlabelled; human
    labels win over pseudo labels on the (unusual) frame that has both."""
    mission, env = _mission(session, mission_id)
    frame = session.get(Frame, frame_id)
    if frame is None:
        raise NotFound(f"Frame {frame_id} does not exist.")
    dense = _dense(session, mission.id, frame_id)
    if dense:
        stored = dense[0][0].mask_png
        assert stored is not None
        # Re-encoded so the export is always the canonical single-channel PNG.
        return encode_png(decode_label_png(stored), rgb=False)
    human = _human(session, mission.id, frame_id)
    pseudo = _pseudo(session, mission.id, frame_id)
    if not human and not pseudo:
        raise NotFound(f"Frame {frame_id} has no human or pseudo labels in mission {mission.id}.")
    mask = np.full((frame.height_px, frame.width_px), env.void_id, dtype=np.uint8)
    for labels in pseudo:
        _paint(mask, labels.pixels)
    for human_labels in human:
        _paint(mask, human_labels.pixels)
    return encode_png(mask, rgb=False)


@export_router.get(
    "/missions/{mission_id}/labels",
    response_model=MissionLabels,
    responses={200: {"content": {"image/png": {}}}},
)
def export_labels(
    mission_id: IdPath,
    session: SessionDep,
    _operator: Operator,
    format: Annotated[Literal["json", "png"], Query()] = "json",
    frame_id: Annotated[
        int | None, Query(ge=1, le=MAX_ID, description="required with format=png")
    ] = None,
) -> MissionLabels | Response:
    """The mission's human labels (current answers, unsure left out), dense masks and
    pseudo labels as pixel lists per frame; with `format=png&frame_id=N` one frame's labels
    as a single-channel PNG of class ids with void elsewhere."""
    if format == "png":
        if frame_id is None:
            raise Unprocessable("format=png needs frame_id=<id> (got none).")
        png = frame_mask_png(session=session, mission_id=mission_id, frame_id=frame_id)
        return Response(png, media_type="image/png")
    return mission_labels(session=session, mission_id=mission_id)
