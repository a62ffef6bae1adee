"""Vehicle and operator endpoints of a mission: create, fly (frames, next waypoint), complete."""

from __future__ import annotations

import json
import math
from typing import Annotated

from fastapi import APIRouter, File, Form, Response, UploadFile
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.orm import defer
from starlette.concurrency import run_in_threadpool

from service.api.deps import (
    AnyRole,
    IdPath,
    OperatorOrVehicle,
    ReadSessionDep,
    RuntimeDep,
    SessionDep,
)
from service.api.pages import PAGE_RESPONSES, PageDep
from service.core import lookup
from service.core.errors import ERROR_RESPONSES, NotFound, Unprocessable
from service.core.images import inspect_png, sha256
from service.core.models import Frame, Mission
from service.core.schemas import (
    MAX_CAMERA_PX,
    FrameMeta,
    FrameOut,
    FusionPending,
    MissionCreate,
    MissionOut,
    NextWaypoint,
    Pose,
)
from service.maps.pipeline import Backlog
from service.missions import lifecycle as mission_lifecycle
from service.missions import service as missions

router = APIRouter(tags=["missions"], responses=ERROR_RESPONSES)


def frame_out(frame: Frame) -> FrameOut:
    return FrameOut(
        id=frame.id,
        mission_id=frame.mission_id,
        seq=frame.seq,
        kind=frame.kind,
        pose=Pose(x=frame.x, y=frame.y, z=frame.z),
        width_px=frame.width_px,
        height_px=frame.height_px,
        sha256=frame.sha256,
        captured_at=frame.captured_at,
        image_url=f"/frames/{frame.id}/image",
    )


@router.post("/environments/{env_id}/missions", status_code=201)
def create_mission(
    env_id: IdPath,
    spec: MissionCreate,
    session: SessionDep,
    runtime: RuntimeDep,
    who: OperatorOrVehicle,
) -> MissionOut:
    """Start a mission; the response's `start_pose` is where the vehicle takes its first
    (waypoint) frame before it asks for the next waypoint. A vehicle that creates a mission
    flies it; one an operator creates is bound to the first vehicle that flies it."""
    # The area's row lock orders concurrent creations (index numbering, one flying mission).
    env = lookup.get_environment(session, env_id, for_update=True)
    vehicle_id = who.id if who.role == "vehicle" else None
    mission = missions.create_mission(
        session=session,
        env=env,
        spec=spec,
        vehicle_id=vehicle_id,
        repeat_share=runtime.settings.repeat_share,
    )
    return missions.mission_out(session, mission)


@router.get("/environments/{env_id}/missions", responses=PAGE_RESPONSES)
def list_missions(
    env_id: IdPath, paging: PageDep, session: ReadSessionDep, _who: AnyRole
) -> list[MissionOut]:
    """The area's missions, oldest first: status, budget used, frames, labelling progress
    (`tasks_done` of `tasks`); one page at a time."""
    env = lookup.get_environment(session, env_id)
    query = select(Mission).where(Mission.environment_id == env.id).order_by(Mission.id)
    return [missions.mission_out(session, m) for m in paging.of_query(session, query)]


@router.get("/missions/{mission_id}/frames", responses=PAGE_RESPONSES)
def list_frames(
    mission_id: IdPath, paging: PageDep, session: ReadSessionDep, _who: AnyRole
) -> list[FrameOut]:
    """The mission's frames in the order they were stored, with their poses (the flown
    path); one page at a time."""
    mission = lookup.get_mission(session, mission_id)
    query = (
        select(Frame)
        .options(defer(Frame.image_png))  # the poses, not the pictures
        .where(Frame.mission_id == mission.id)
        .order_by(Frame.id)
    )
    return [frame_out(f) for f in paging.of_query(session, query)]


@router.get("/missions/{mission_id}")
def get_mission(mission_id: IdPath, session: ReadSessionDep, _who: AnyRole) -> MissionOut:
    return missions.mission_out(session, lookup.get_mission(session, mission_id))


def _parse_meta(meta: str) -> FrameMeta:
    try:
        return FrameMeta.model_validate(json.loads(meta))
    except json.JSONDecodeError as exc:
        raise Unprocessable(f"meta is not JSON ({exc.msg} at {exc.pos}): {meta[:80]!r}") from exc
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']} (got {e.get('input')!r})"
            for e in exc.errors()
        )
        raise Unprocessable(f"meta is invalid: {problems}") from exc


@router.post("/missions/{mission_id}/frames", status_code=201)
async def upload_frame(
    mission_id: IdPath,
    image: Annotated[UploadFile, File(description="The frame as an RGB PNG.")],
    meta: Annotated[str, Form(description='JSON {"seq", "kind", "pose": {"x","y","z"}}')],
    response: Response,
    runtime: RuntimeDep,
    who: OperatorOrVehicle,
) -> FrameOut:
    """Store a frame and answer once it is committed; perception and fusion run behind the
    answer, in frame order (``next-waypoint`` waits for them). Same seq and bytes again: 200
    with the stored frame."""
    frame_meta = _parse_meta(meta)

    def work() -> tuple[FrameOut, bool]:
        # One worker-thread hop for the checks, the transaction and the pipeline's wake-up
        # (a plain def endpoint hops to a thread for itself and again for its response).
        png = image.file.read()
        # The expensive checks run before the write transaction, which stays short.
        # Refused from the header beyond the largest camera; inflated in bounded pieces.
        info, digest = inspect_png(png, max_pixels=MAX_CAMERA_PX**2), sha256(png)
        with runtime.unit_of_work() as session:
            mission = lookup.get_mission(session, mission_id)
            missions.fly_as(session, mission, who)
            # The area's row lock makes an area's frames commit in id order, so the perception
            # pipeline's high-water mark never passes a frame that is still being committed.
            env = lookup.get_environment(session, mission.environment_id, for_update=True)
            frame, created = missions.store_frame(
                session=session,
                env=env,
                mission=mission,
                meta=frame_meta,
                png=png,
                info=info,
                digest=digest,
            )
        runtime.frame_stored(env)
        return frame_out(frame), created

    stored, created = await run_in_threadpool(work)
    if not created:
        response.status_code = 200
    return stored


@router.get(
    "/missions/{mission_id}/next-waypoint",
    response_model=NextWaypoint,
    responses={
        202: {
            "model": FusionPending,
            "description": "The mission's frames are still "
            "being fused; ask again after `retry_after_s` (also in Retry-After).",
        }
    },
)
def next_waypoint(
    mission_id: IdPath, runtime: RuntimeDep, who: OperatorOrVehicle
) -> NextWaypoint | JSONResponse:
    """Where to fly next, from the planner over the live maps; the flight time is charged to
    the mission's budget here, so a vehicle can't overspend it. Waits up to
    ``waypoint_wait_s`` for the mission's frames to be fused (the planner must see them); if
    they are not by then, answers 202 with `{"pending": true, "frames_pending", "retry_after_s"}`
    and charges nothing."""
    with runtime.readers() as session:
        mission = lookup.get_mission(session, mission_id)
        env = lookup.get_environment(session, mission.environment_id)
        missions.refuse_waypoint(mission)  # before waiting for fusion, not after
        newest = missions.newest_frame_id(session, mission)
    area = runtime.fused_area(env, mission_id, newest)
    if isinstance(area, Backlog):
        return _fusion_pending(mission_id, area)
    with runtime.unit_of_work() as session:
        mission = lookup.get_mission(session, mission_id, for_update=True)
        missions.fly_as(session, mission, who)
        target, eta, reason = missions.next_waypoint(
            session=session,
            env=env,
            mission=mission,
            area=area,
            coverage_lane_spacings_m=runtime.profile.coverage_lane_spacings_m,
        )
        left = max(0.0, mission.budget_s - mission.budget_used_s)
        if target is None:
            return NextWaypoint(done=True, budget_left_s=left, reason=reason)
        return NextWaypoint(
            pose=Pose(x=target[0], y=target[1], z=mission.altitude_m),
            eta_s=eta,
            budget_left_s=left,
        )


def _fusion_pending(mission_id: int, backlog: Backlog) -> JSONResponse:
    pending, retry = backlog.frames_pending, backlog.retry_after_s
    body = FusionPending(
        frames_pending=pending,
        retry_after_s=retry,
        detail=f"{pending} frame(s) of mission {mission_id} are not fused into the map yet; "
        f"ask again in {retry} s.",
    )
    return JSONResponse(
        body.model_dump(), status_code=202, headers={"Retry-After": str(math.ceil(retry))}
    )


@router.post("/missions/{mission_id}/complete", status_code=202)
def complete_mission(
    mission_id: IdPath, runtime: RuntimeDep, who: OperatorOrVehicle, response: Response
) -> MissionOut:
    """End the flight: the mission is 'completing' and its `complete` job is queued, which
    picks the human pixels per waypoint frame (Eq. 4) as labelling tasks, renders pseudo
    labels from the map and snapshots the maps; 202 with the mission and its
    `completion_job_id`, and the mission moves to 'labelling' when the tasks exist (its
    events say so). Asking again answers the same completion, while it runs and after it has
    made the tasks. Its vehicle or an operator only; 409 for a mission that was not completed
    (aborted, or not flying)."""
    # The live maps, compressed before the write transaction, go in with the job it queues.
    flight_map = runtime.flight_map(mission_id)
    with runtime.unit_of_work() as session:
        mission = lookup.get_mission(session, mission_id, for_update=True)
        missions.fly_as(session, mission, who)
        mission_lifecycle.start_completion(session, mission, flight_map=flight_map)
        response.headers["Location"] = f"/missions/{mission_id}"
        return missions.mission_out(session, mission)


@router.post("/missions/{mission_id}/abort")
def abort_mission(mission_id: IdPath, runtime: RuntimeDep, who: OperatorOrVehicle) -> MissionOut:
    """End a flying mission without labelling or training it (its frames stay in the map),
    so that the area can fly the next one. Its vehicle or an operator only; 409 unless it is
    flying."""
    with runtime.unit_of_work() as session:
        mission = lookup.get_mission(session, mission_id, for_update=True)
        missions.fly_as(session, mission, who)
        missions.abort_mission(session, mission, who)
        return missions.mission_out(session, mission)


@router.get("/frames/{frame_id}")
def get_frame(frame_id: IdPath, session: ReadSessionDep, _who: AnyRole) -> FrameOut:
    """A frame's metadata: seq, kind, pose (annotators and tools use the pose)."""
    frame = session.get(Frame, frame_id)
    if frame is None:
        raise NotFound(f"Frame {frame_id} does not exist.")
    return frame_out(frame)


@router.get(
    "/frames/{frame_id}/image",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}},
)
def frame_image(frame_id: IdPath, session: ReadSessionDep, _who: AnyRole) -> Response:
    frame = session.get(Frame, frame_id)
    if frame is None:
        raise NotFound(f"Frame {frame_id} does not exist.")
    return Response(frame.image_png, media_type="image/png")
