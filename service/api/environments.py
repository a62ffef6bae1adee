"""Operator endpoints of an area: create/list/get, evaluation images, maps, history."""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, File, Form, Query, Response, UploadFile
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from service.api.deps import (
    MAX_ID,
    AnyRole,
    IdPath,
    Operator,
    ReadSessionDep,
    RuntimeDep,
    SessionDep,
)
from service.api.pages import PAGE_RESPONSES, PageDep
from service.core.errors import ERROR_RESPONSES, Conflict, Unprocessable
from service.core.images import sha256
from service.core.lookup import get_environment
from service.core.models import Environment, EvaluationImage, ModelVersion
from service.core.schemas import (
    EnvironmentCreate,
    EnvironmentOut,
    EvaluationImageOut,
    HistoryRow,
    from_row,
)
from service.learning import history
from service.learning.data import LabelledImage
from service.learning.datasets import labelled_pair
from service.maps import view as maps_view
from service.maps.area import area_shape
from service.maps.cache import map_bytes
from service.runtime import Runtime

router = APIRouter(tags=["environments"], responses=ERROR_RESPONSES)


def environment_out(session: SessionDep, env: Environment, runtime: RuntimeDep) -> EnvironmentOut:
    rows, cols = area_shape(env)
    version = None
    if env.current_model_id is not None:
        version = session.scalar(
            select(ModelVersion.version).where(ModelVersion.id == env.current_model_id)
        )
    return from_row(
        EnvironmentOut,
        env,
        rows=rows,
        cols=cols,
        current_model_version=version,
        model_error=runtime.model_errors.get(env.id),
    )


@router.post("/environments", status_code=201)
def create_environment(
    spec: EnvironmentCreate, session: SessionDep, runtime: RuntimeDep, _who: Operator
) -> EnvironmentOut:
    """An area; its maps (cells x classes) must fit in `IPP_MAX_MAP_BYTES`."""
    rows, cols = spec.shape
    size, limit = map_bytes(rows, cols, len(spec.classes)), runtime.settings.max_map_bytes
    if size > limit:
        raise Unprocessable(
            f"the maps of a {rows}x{cols}-cell area with {len(spec.classes)} classes would "
            f"take {size} bytes; at most {limit} (IPP_MAX_MAP_BYTES) are allowed."
        )
    env = Environment(
        name=spec.name,
        width_m=spec.width_m,
        height_m=spec.height_m,
        resolution_m=spec.resolution_m,
        classes=[c.model_dump() for c in spec.classes],
        void_id=spec.void_id,
    )
    try:
        with session.begin_nested():
            session.add(env)
    except IntegrityError as exc:
        raise Conflict(f"An environment named {spec.name!r} exists already.") from exc
    return environment_out(session, env, runtime)


@router.get("/environments", responses=PAGE_RESPONSES)
def list_environments(
    paging: PageDep, session: ReadSessionDep, runtime: RuntimeDep, _who: AnyRole
) -> list[EnvironmentOut]:
    """The areas, oldest first, one page at a time (`Link` names the next page)."""
    envs = paging.of_query(session, select(Environment).order_by(Environment.id))
    return [environment_out(session, e, runtime) for e in envs]


@router.get("/environments/{env_id}")
def get_environment_endpoint(
    env_id: IdPath, session: ReadSessionDep, runtime: RuntimeDep, _who: AnyRole
) -> EnvironmentOut:
    return environment_out(session, get_environment(session, env_id), runtime)


@dataclass(frozen=True)
class LabelledUpload:
    """An area's uploaded RGB PNG and its PNG of class ids (same size), as bytes."""

    env: Environment
    image_png: bytes
    labels_png: bytes
    runtime: Runtime

    def checked(self, *, name: str, class_ids: Collection[int] | None = None) -> LabelledImage:
        """The pair decoded and checked against the area's classes (or ``class_ids``): 422
        naming ``name``."""
        return labelled_pair(
            self.env,
            self.image_png,
            self.labels_png,
            name=name,
            max_pixels=self.runtime.settings.max_image_pixels,
            class_ids=class_ids,
        )


def _labelled_upload(
    env_id: IdPath,
    image: Annotated[UploadFile, File(description="RGB PNG")],
    labels: Annotated[UploadFile, File(description="PNG of class ids, same size")],
    session: SessionDep,
    runtime: RuntimeDep,
) -> LabelledUpload:
    env = get_environment(session, env_id)
    return LabelledUpload(env, image.file.read(), labels.file.read(), runtime)


# The caller is checked first (a dependency listed before it), then the area and the files.
LabelledUploadDep = Annotated[LabelledUpload, Depends(_labelled_upload)]


@router.post("/environments/{env_id}/evaluation-images", status_code=201)
def upload_evaluation_image(
    _who: Operator,
    upload: LabelledUploadDep,
    split: Annotated[Literal["test", "val"], Form()],
    session: SessionDep,
) -> EvaluationImageOut:
    """A dense image and its label mask for evaluation (`test`) or model selection (`val`).
    Operator only: these images decide which model is kept and what the history says."""
    pair = upload.checked(name="evaluation image")
    row = EvaluationImage(
        environment_id=upload.env.id,
        split=split,
        width_px=pair.size[1],
        height_px=pair.size[0],
        image_png=upload.image_png,
        labels_png=upload.labels_png,
        sha256=sha256(upload.image_png),
    )
    session.add(row)
    session.flush()
    return from_row(EvaluationImageOut, row)


@router.get(
    "/environments/{env_id}/maps/{layer}.png",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}},
)
def map_picture(
    env_id: IdPath,
    layer: Literal["semantics", "uncertainty", "coverage"],
    runtime: RuntimeDep,
    _who: AnyRole,
    mission_id: Annotated[
        int | None,
        Query(
            ge=1,
            le=MAX_ID,
            description="The map as it stood at the end of this mission (its snapshot)",
        ),
    ] = None,
    paths: Annotated[bool, Query(description="Draw the mission paths on top")] = True,
) -> Response:
    """A picture of one map layer with the flown paths drawn on top."""
    png = maps_view.render_layer(
        sessions=runtime.readers,  # it only reads: never behind the writers
        live_area=runtime.refresh_area,
        env_id=env_id,
        layer=layer,
        mission_id=mission_id,
        paths=paths,
    )
    return Response(png, media_type="image/png")


@router.get("/environments/{env_id}/history", responses=PAGE_RESPONSES)
def get_history(
    env_id: IdPath, paging: PageDep, session: ReadSessionDep, _who: AnyRole
) -> list[HistoryRow]:
    """One row per evaluation (one per re-training after a mission): mIoU, accuracy,
    per-class IoU, human and pseudo pixels used, model version; one page at a time."""
    env = get_environment(session, env_id)
    rows = history.rows(session, env)  # one per evaluation: as many as re-trainings
    return paging.of_list(rows)
