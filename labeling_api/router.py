"""Annotator endpoints (``/labeling/...``), the annotator web page, and the operator's label
export. Thin: each endpoint checks the caller, calls one function of ``queue``,
``answers``, ``progress`` or ``export`` and shapes the response."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Body, Depends, Query, Response
from fastapi.responses import FileResponse, RedirectResponse
from sqlalchemy import exists, select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from labeling_api.answers import Answer, AnswerOutcome, submit_answers, submit_mask
from labeling_api.export import export_router
from labeling_api.progress import progress
from labeling_api.quality import annotator_quality
from labeling_api.queue import lease_next_task, release_task, task_image, task_view
from labeling_api.schemas import (
    MAX_ANSWERS_PER_REQUEST,
    AnnotatorQuality,
    AnswerIn,
    AnswerResult,
    LeasedTask,
    MaskResult,
    Progress,
    ReleaseResult,
)
from service.api.deps import (
    MAX_ID,
    Annotator,
    IdPath,
    Operator,
    RuntimeDep,
    SessionDep,
    require,
)
from service.api.pages import PAGE_RESPONSES, PageDep
from service.core.auth import Role
from service.core.errors import ERROR_RESPONSES, NotFound
from service.core.models import PixelAnswer, Principal
from service.core.schemas import from_row

labeling = APIRouter(prefix="/labeling", tags=["labeling"], responses=ERROR_RESPONSES)

# The two hot endpoints (every annotator cycle is a lease and its answers batches) are async
# and run their one unit of work, committed before the response, on one worker thread: a
# plain def endpoint with a session dependency costs four thread hops (session in, endpoint,
# response check, session out), each a GIL handoff under load.

# Operators look over annotators' shoulders (progress, images); only annotators label.
AnnotatorOrOperator = Annotated[Principal, Depends(require(Role.annotator, Role.operator))]

STATIC_DIR = Path(__file__).parent / "static"
STATIC_TYPES = {"app.js": "text/javascript", "app.css": "text/css"}


@labeling.post(
    "/tasks/lease",
    response_model=LeasedTask,
    responses={204: {"description": "Nothing is open to label."}},
)
async def lease(
    runtime: RuntimeDep,
    annotator: Annotator,
    queries_limit: Annotated[
        int,
        Query(
            ge=1,
            le=MAX_ANSWERS_PER_REQUEST,
            description="the most open queries in the response (one answers request's "
            "worth); answer them and lease again (the same task comes back) for the next",
        ),
    ] = MAX_ANSWERS_PER_REQUEST,
) -> LeasedTask | Response:
    """Lease the oldest open task (or get back the one you hold), for
    `lease_ttl_s` seconds; every answer renews the lease. 204 when nothing is open. The
    open queries come a page at a time: `total - answered` says how many are open."""

    def work(session: Session) -> LeasedTask | None:
        task = lease_next_task(
            session=session, annotator=annotator, ttl_s=runtime.settings.lease_ttl_s
        )
        return None if task is None else task_view(session, task, limit=queries_limit)

    view = await run_in_threadpool(runtime.transaction, work)
    return Response(status_code=204) if view is None else view


@labeling.post("/tasks/{task_id}/answers")
async def answer(
    task_id: IdPath,
    answers: Annotated[list[AnswerIn], Body(max_length=MAX_ANSWERS_PER_REQUEST)],
    runtime: RuntimeDep,
    annotator: Annotator,
) -> AnswerResult:
    """Answer some or all of a leased sparse task's queries: `class_id` a class of the area
    (not void) or null for unsure. Unchanged answers are no-ops; changed ones are kept in
    the history. The task is done when no query is left open."""

    def work(session: Session) -> AnswerOutcome:
        return submit_answers(
            session=session,
            task_id=task_id,
            annotator=annotator,
            answers=[Answer(query_id=a.query_id, class_id=a.class_id) for a in answers],
            ttl_s=runtime.settings.lease_ttl_s,
        )

    return from_row(AnswerResult, await run_in_threadpool(runtime.transaction, work))


@labeling.put("/tasks/{task_id}/mask")
def put_mask(
    task_id: IdPath,
    png: Annotated[
        bytes,
        Body(
            media_type="image/png",
            description="single-channel 8-bit PNG of class ids, the frame's size; send it "
            "with Content-Type: image/png",
        ),
    ],
    session: SessionDep,
    runtime: RuntimeDep,
    annotator: Annotator,
) -> MaskResult:
    """Label a leased dense task with one mask; the task is done."""
    outcome = submit_mask(
        session=session,
        task_id=task_id,
        annotator=annotator,
        png=png,
        ttl_s=runtime.settings.lease_ttl_s,
    )
    return from_row(MaskResult, outcome, done=True)


@labeling.post("/tasks/{task_id}/release")
def release(task_id: IdPath, session: SessionDep, annotator: Annotator) -> ReleaseResult:
    """Hand a leased task back to the queue; its answers stay."""
    released = release_task(session=session, task_id=task_id, annotator=annotator)
    return ReleaseResult(task_id=task_id, released=released)


@labeling.get(
    "/tasks/{task_id}/image",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}},
)
def image(task_id: IdPath, session: SessionDep, _who: AnnotatorOrOperator) -> Response:
    """The task's frame as PNG."""
    # Frames never change once stored, so the browser may keep the image.
    return Response(
        task_image(session=session, task_id=task_id),
        media_type="image/png",
        headers={"Cache-Control": "private, max-age=86400, immutable"},
    )


@labeling.get("/progress")
def get_progress(
    session: SessionDep,
    _who: AnnotatorOrOperator,
    mission_id: Annotated[
        int | None, Query(ge=1, le=MAX_ID, description="only this mission")
    ] = None,
) -> Progress:
    """Tasks and queries per mission, and each annotator's share."""
    return progress(session=session, mission_id=mission_id)


@labeling.get("/annotators", responses=PAGE_RESPONSES)
def get_annotators(
    paging: PageDep, session: SessionDep, _operator: Operator
) -> list[AnnotatorQuality]:
    """Per annotator who has answered (oldest token first, a page at a time): answers,
    answers per minute of active time, unsure share, and agreement with the majority on the
    decided repeated queries they answered (missions with `repeat_share` > 0)."""
    answered = exists().where(PixelAnswer.principal_id == Principal.id)
    page = paging.of_query(session, select(Principal).where(answered).order_by(Principal.id))
    return annotator_quality(session, page)


@labeling.get("", include_in_schema=False)
def page_redirect() -> RedirectResponse:
    return RedirectResponse("/labeling/")


@labeling.get("/", include_in_schema=False)
def page() -> FileResponse:
    """The annotator web page; it asks for a token and talks to the API above."""
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html")


@labeling.get("/static/{name}", include_in_schema=False)
def static(name: str) -> FileResponse:
    # Only the page's own files, by name: no path from the URL ever reaches the filesystem.
    media_type = STATIC_TYPES.get(name)
    if media_type is None:
        raise NotFound(f"No static file {name!r}; there are {sorted(STATIC_TYPES)}.")
    return FileResponse(STATIC_DIR / name, media_type=media_type)


# The app includes this one router; the operator's export lives beside the annotator API.
router = APIRouter()
router.include_router(labeling)
router.include_router(export_router)
