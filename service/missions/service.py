"""Missions: creation with a start pose, the frame store, and the budget account."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.core.errors import Conflict, Forbidden, Unprocessable
from service.core.events import record_event, record_mission_status, waypoints_done_recorded
from service.core.images import PngInfo
from service.core.lifecycle import MissionStatus, TaskStatus, move_mission
from service.core.models import Environment, Frame, LabelTask, Mission, Principal, utcnow
from service.core.schemas import FrameMeta, MissionCreate, MissionOut, Pose, from_row, scale_alpha
from service.maps.area import AreaMap, area_shape
from service.maps.semantic_map import footprint_center_xy, footprint_window, pose_cell
from service.missions import baselines, flight_time, frontier, lifecycle


def fly_as(session: Session, mission: Mission, who: Principal) -> None:
    """A vehicle flies only its own mission: the one it created, or the first it flew (a
    conditional UPDATE binds an unbound mission, so of two racing vehicles one wins). The
    operator may fly, complete or abort any mission. 403 for another vehicle."""
    if who.role != "vehicle":
        return
    if mission.vehicle_id is None:
        session.execute(
            update(Mission)
            .where(Mission.id == mission.id, Mission.vehicle_id.is_(None))
            .values(vehicle_id=who.id)
            .execution_options(synchronize_session=False)
        )
        session.refresh(mission, ["vehicle_id"])
    if mission.vehicle_id != who.id:
        raise Forbidden(
            f"Mission {mission.id} is flown by vehicle {mission.vehicle_id}, not by "
            f"{who.name!r} ({who.id}); only that vehicle or an operator may fly or complete it."
        )


def abort_mission(session: Session, mission: Mission, who: Principal) -> None:
    """End a flying mission (held under its row lock) without labelling or training it: its
    frames stay in the map they were fused into, and the area is free for the next mission.
    409 for a mission that is not flying (one being completed finishes first)."""
    if mission.status != MissionStatus.FLYING:
        raise Conflict(
            f"Mission {mission.id} is {mission.status!r}; only a flying mission can be aborted."
        )
    move_mission(
        session,
        mission,
        MissionStatus.ABORTED,
        completed_at=utcnow(),
        end_reason=f"aborted by {who.role} {who.name!r}",
    )


def refuse_waypoint(mission: Mission) -> None:
    """409 where the mission can have no next waypoint: asked before the planner waits for the
    mission's frames to be fused (a refusal must not wait), and again under its lock."""
    if mission.status != "flying":
        raise Conflict(f"Mission {mission.id} is {mission.status!r}; it has no next waypoint.")


def footprint_cells(env: Environment, altitude_m: float, half_fov_deg: float) -> int:
    return footprint_window(0.0, 0.0, altitude_m, half_fov_deg, env.resolution_m).rows


def rc_to_xy(env: Environment, row: int, col: int, side: int) -> tuple[float, float]:
    """The pose whose footprint is the planner's footprint of side ``side`` at (row, col)."""
    x, y = footprint_center_xy(row, col, side, env.resolution_m)
    return round(x, 6), round(y, 6)


def pose_rc(env: Environment, x: float, y: float) -> tuple[int, int]:
    """The planner cell of a pose (the inverse of :func:`rc_to_xy` for either parity)."""
    return pose_cell(x, y, env.resolution_m)


def create_mission(
    *,
    session: Session,
    env: Environment,
    spec: MissionCreate,
    vehicle_id: int | None = None,
    repeat_share: float = 0.0,
) -> Mission:
    flying = session.scalar(
        select(Mission.id).where(
            Mission.environment_id == env.id,
            Mission.status.in_((MissionStatus.FLYING, MissionStatus.COMPLETING)),
        )
    )
    if flying is not None:
        raise Conflict(
            f"Mission {flying} of environment {env.id} is still flying; complete it "
            "before starting another."
        )
    rows, cols = area_shape(env)
    side = footprint_cells(env, spec.altitude_m, spec.half_fov_deg)
    if side < 1:
        raise Unprocessable(
            f"At altitude_m={spec.altitude_m} the footprint is under one "
            f"{env.resolution_m} m cell; fly higher."
        )
    if side > min(rows, cols):
        raise Unprocessable(
            f"At altitude_m={spec.altitude_m} the footprint is {side} cells wide, larger than "
            f"the {rows}x{cols}-cell area."
        )
    start_row, start_col = baselines.start_pose_rc(rows, cols, side)
    x, y = rc_to_xy(env, start_row, start_col, side)
    index = (
        session.scalar(select(func.max(Mission.index)).where(Mission.environment_id == env.id)) or 0
    ) + 1
    alpha = scale_alpha(1000, spec.camera_px)
    mission = Mission(
        environment_id=env.id,
        index=index,
        status=MissionStatus.FLYING.value,
        planner=spec.planner,
        budget_s=spec.budget_s,
        budget_used_s=0.0,
        altitude_m=spec.altitude_m,
        camera_px=spec.camera_px,
        half_fov_deg=spec.half_fov_deg,
        v_max=spec.v_max,
        a_max=spec.a_max,
        capture_spacing_m=spec.capture_spacing_m,
        lane_spacing_m=spec.lane_spacing_m,
        step_px=spec.step_px,
        c_u=spec.c_u,
        human_strategy=spec.human_strategy,
        human_alpha=spec.human_alpha or alpha,
        human_beta=spec.human_beta,
        pseudo_strategy=spec.pseudo_strategy,
        pseudo_alpha=spec.pseudo_alpha or alpha,
        pseudo_beta=spec.pseudo_beta,
        seed=spec.seed,
        repeat_share=repeat_share if spec.repeat_share is None else spec.repeat_share,
        start_x=x,
        start_y=y,
        pose_x=x,
        pose_y=y,
        waypoints=[],
        vehicle_id=vehicle_id,
    )
    session.add(mission)
    session.flush()
    record_mission_status(session, mission)
    return mission


def completion_job_id(session: Session, mission_id: int) -> int | None:
    job = lifecycle.completion_job(session, mission_id)
    return None if job is None else job.id


def mission_out(session: Session, mission: Mission) -> MissionOut:
    counts = session.execute(
        select(func.count(Frame.id), func.count(Frame.id).filter(Frame.kind == "waypoint")).where(
            Frame.mission_id == mission.id
        )
    ).one()
    task_counts = session.execute(
        select(
            func.count(LabelTask.id),
            func.count(LabelTask.id).filter(LabelTask.status == TaskStatus.DONE),
        ).where(LabelTask.mission_id == mission.id)
    ).one()
    return from_row(
        MissionOut,
        mission,
        budget_left_s=max(0.0, mission.budget_s - mission.budget_used_s),
        start_pose=Pose(x=mission.start_x, y=mission.start_y, z=mission.altitude_m),
        waypoints=[Pose(x=w[0], y=w[1], z=mission.altitude_m) for w in mission.waypoints],
        frames=counts[0],
        waypoint_frames=counts[1],
        tasks=task_counts[0],
        tasks_done=task_counts[1],
        completion_job_id=(
            completion_job_id(session, mission.id)
            if mission.status == MissionStatus.COMPLETING
            else None
        ),
    )


def validate_frame(env: Environment, mission: Mission, meta: FrameMeta, info: PngInfo) -> None:
    """Everything about an upload that can be refused, checked before anything is stored."""
    if mission.status != "flying":
        raise Conflict(
            f"Mission {mission.id} is {mission.status!r}; frames are accepted only "
            "while it is 'flying'."
        )
    if meta.pose.z <= 0:
        raise Unprocessable(f"pose.z={meta.pose.z} is not a positive altitude.")
    if (info.channels, info.bit_depth) != (3, 8):
        raise Unprocessable(
            f"image must be 8-bit RGB; got {info.channels} channel(s) of {info.bit_depth} bits."
        )
    height, width = info.height, info.width
    if (height, width) != (mission.camera_px, mission.camera_px):
        raise Unprocessable(
            f"image is {width}x{height} px; mission {mission.id}'s camera takes "
            f"{mission.camera_px}x{mission.camera_px}."
        )
    window = footprint_window(
        meta.pose.x, meta.pose.y, meta.pose.z, mission.half_fov_deg, env.resolution_m
    )
    if not window.inside(area_shape(env)):
        raise Unprocessable(
            f"pose (x={meta.pose.x}, y={meta.pose.y}, z={meta.pose.z}) puts the footprint "
            f"(rows {window.row0}..{window.row0 + window.rows}, cols {window.col0}.."
            f"{window.col0 + window.cols}) outside the {env.width_m} m x {env.height_m} m area."
        )


def store_frame(
    *,
    session: Session,
    env: Environment,
    mission: Mission,
    meta: FrameMeta,
    png: bytes,
    info: PngInfo,
    digest: str,
) -> tuple[Frame, bool]:
    """Store a frame whose PNG was inspected (``info``, ``digest``, outside the transaction);
    returns (frame, created). A retry with the same seq and bytes gets the stored frame back;
    the same seq with other bytes is a conflict."""
    existing = session.scalar(
        select(Frame).where(Frame.mission_id == mission.id, Frame.seq == meta.seq)
    )
    if existing is not None:
        return _same_or_conflict(existing, digest, meta), False
    validate_frame(env, mission, meta, info)
    frame = Frame(
        mission_id=mission.id,
        seq=meta.seq,
        kind=meta.kind,
        x=meta.pose.x,
        y=meta.pose.y,
        z=meta.pose.z,
        width_px=mission.camera_px,
        height_px=mission.camera_px,
        image_png=png,
        sha256=digest,
        captured_at=utcnow(),
    )
    try:
        with session.begin_nested():
            session.add(frame)
    except IntegrityError:
        # Two uploads of one seq raced; the other one won.
        existing = session.scalar(
            select(Frame).where(Frame.mission_id == mission.id, Frame.seq == meta.seq)
        )
        assert existing is not None
        return _same_or_conflict(existing, digest, meta), False
    record_event(
        session,
        kind="frame.stored",
        environment_id=env.id,
        mission_id=mission.id,
        frame_id=frame.id,
        seq=frame.seq,
        frame_kind=frame.kind,
    )
    return frame, True


def newest_frame_id(session: Session, mission: Mission) -> int:
    """The id of the mission's newest stored frame (0 before its first)."""
    newest = session.scalar(select(func.max(Frame.id)).where(Frame.mission_id == mission.id))
    return int(newest or 0)


def _same_or_conflict(existing: Frame, digest: str, meta: FrameMeta) -> Frame:
    if existing.sha256 != digest:
        raise Conflict(
            f"Frame seq {meta.seq} of mission {existing.mission_id} is already stored with "
            f"other image bytes (sha256 {existing.sha256[:12]}…, this upload {digest[:12]}…)."
        )
    return existing


def next_waypoint(
    *,
    session: Session,
    env: Environment,
    mission: Mission,
    area: AreaMap,
    coverage_lane_spacings_m: Sequence[float] | None = None,
) -> tuple[tuple[float, float] | None, float, str | None]:
    """Grant the next waypoint and charge its flight time to the mission budget.

    ``coverage_lane_spacings_m`` are the coverage planner's lane spacings, cycled over missions
    (the profile's; the paper's fractions of the footprint where None).

    Asking again before the granted waypoint's frame has arrived returns the same waypoint
    (a vehicle retrying after a dropped connection is not charged twice)."""
    refuse_waypoint(mission)
    waypoint_frames = (
        session.scalar(
            select(func.count(Frame.id)).where(
                Frame.mission_id == mission.id, Frame.kind == "waypoint"
            )
        )
        or 0
    )
    if waypoint_frames == 0:
        raise Conflict(
            f"Mission {mission.id} has no frame at its start pose yet; upload the "
            "start pose's waypoint frame first."
        )
    if waypoint_frames <= len(mission.waypoints):
        x, y, eta = mission.waypoints[-1]
        return (x, y), float(eta), None
    budget_left = mission.budget_s - mission.budget_used_s
    rows, cols = area_shape(env)
    side = footprint_cells(env, mission.altitude_m, mission.half_fov_deg)
    current = pose_rc(env, mission.pose_x, mission.pose_y)
    rng = np.random.default_rng([mission.seed, mission.id, len(mission.waypoints)])
    result: flight_time.PlanResult | None
    with area.lock:
        if mission.planner == "frontier":
            known = area.observed()
            result = frontier.plan_next_waypoint(
                known=known,
                uncertainty=area.map.uncertainty,
                train_count=area.map.train_hits,
                current_rc=current,
                budget_left_s=budget_left,
                resolution_m=env.resolution_m,
                footprint_cells=side,
                step_px=mission.step_px,
                c_u=mission.c_u,
                v_max=mission.v_max,
                a_max=mission.a_max,
                rng=rng,
                # Eq. 2 tables kept per map version: only rows fused since the last step change.
                tables=area.score_tables(mission.c_u, known),
            )
        elif mission.planner == "coverage":
            result = _next_coverage(
                env, mission, rows, cols, side, current, budget_left, coverage_lane_spacings_m
            )
        else:
            result = baselines.random_waypoint(
                rows,
                cols,
                side,
                current,
                budget_left,
                env.resolution_m,
                mission.v_max,
                mission.a_max,
                rng,
            )
    if result is None:
        if not waypoints_done_recorded(session, mission):
            record_event(
                session,
                kind="waypoint.planned",
                environment_id=env.id,
                mission_id=mission.id,
                done=True,
                budget_left_s=max(0.0, budget_left),
            )
        reason = "no candidate pose is reachable within the remaining budget"
        mission.end_reason = reason
        return None, 0.0, reason
    x, y = rc_to_xy(env, result.row, result.col, side)
    mission.budget_used_s += result.eta_s
    mission.pose_x, mission.pose_y = x, y
    mission.waypoints = [*mission.waypoints, [x, y, result.eta_s]]
    record_event(
        session,
        kind="waypoint.planned",
        environment_id=env.id,
        mission_id=mission.id,
        pose={"x": x, "y": y, "z": mission.altitude_m},
        eta_s=result.eta_s,
        budget_left_s=max(0.0, mission.budget_s - mission.budget_used_s),
    )
    return (x, y), result.eta_s, None


def _next_coverage(
    env: Environment,
    mission: Mission,
    rows: int,
    cols: int,
    side: int,
    current: tuple[int, int],
    budget_left: float,
    lane_spacings_m: Sequence[float] | None,
) -> flight_time.PlanResult | None:
    # A mission's own lane spacing wins; otherwise spacing and orientation follow the mission's
    # index in its area (not its seed: a campaign seeds each mission differently).
    if mission.lane_spacing_m:
        spacings: Sequence[float] = (mission.lane_spacing_m,)
    elif lane_spacings_m:
        spacings = lane_spacings_m
    else:
        spacings = [f * side * env.resolution_m for f in baselines.PAPER_LANE_FRACTIONS]
    lane, along_columns = baselines.coverage_pattern(mission.index, spacings)
    lane_cells = max(1, round(lane / env.resolution_m))
    start = pose_rc(env, mission.start_x, mission.start_y)
    path = baselines.coverage_waypoints(
        rows, cols, side, lane_cells, start, along_columns=along_columns
    )
    index = len(mission.waypoints)
    while index < len(path) and tuple(path[index]) == current:
        index += 1
    if index >= len(path):
        return None
    row, col = path[index]
    distance = math.hypot(row - current[0], col - current[1]) * env.resolution_m
    eta = flight_time.flight_time(distance, mission.v_max, mission.a_max)
    if eta > budget_left:
        return None
    return flight_time.PlanResult(row=int(row), col=int(col), score=0.0, eta_s=eta)
