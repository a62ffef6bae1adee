"""Pictures of an area's maps (semantics, uncertainty, coverage) with the flown paths."""

from __future__ import annotations

from collections.abc import Callable

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from service.core.errors import NotFound
from service.core.images import encode_png
from service.core.lookup import get_environment
from service.core.models import Environment, Frame, MapSnapshot, Mission
from service.maps import render as map_render
from service.maps.area import MISSION_END, AreaMap, area_from_snapshot
from service.maps.semantic_map import pose_cell

# One colour per mission, chosen to stand out from the Potsdam class colours.
PATH_COLORS = [(255, 0, 255), (255, 128, 0), (128, 0, 255), (0, 128, 128), (255, 64, 128)]


def _paths(
    sessions: sessionmaker[Session], env: Environment, up_to_mission: int | None
) -> list[list[tuple[int, int]]]:
    """Each mission's flown path: its frames' positions in capture order, in cells."""
    with sessions() as session:
        query = (
            select(Mission.id, Frame.x, Frame.y)
            .join(Frame, Frame.mission_id == Mission.id)
            .where(Mission.environment_id == env.id)
            .order_by(Mission.id, Frame.seq)
        )
        if up_to_mission is not None:
            query = query.where(Mission.id <= up_to_mission)
        rows = session.execute(query).all()
    paths: dict[int, list[tuple[int, int]]] = {}
    for mission_id, x, y in rows:
        paths.setdefault(mission_id, []).append(pose_cell(x, y, env.resolution_m))
    return list(paths.values())


def render_layer(
    *,
    sessions: sessionmaker[Session],
    live_area: Callable[[Environment], AreaMap],
    env_id: int,
    layer: str,
    mission_id: int | None,
    paths: bool,
) -> bytes:
    """One layer of the area's maps as a PNG: the live maps (``live_area``: brought up to date
    with every stored frame), or the snapshot taken at the end of ``mission_id``."""
    with sessions() as session:
        env = get_environment(session, env_id)
        area: AreaMap | None = None
        if mission_id is not None:
            snap = session.scalar(
                select(MapSnapshot)
                .where(
                    MapSnapshot.environment_id == env_id,
                    MapSnapshot.mission_id == mission_id,
                    MapSnapshot.kind == MISSION_END,
                )
                .order_by(MapSnapshot.id.desc())
            )
            if snap is None:
                raise NotFound(
                    f"Mission {mission_id} of environment {env_id} has no map "
                    "snapshot (it has not completed)."
                )
            area = area_from_snapshot(env, snap)
    if area is None:
        area = live_area(env)
    colors = {int(c["id"]): tuple(c["color"]) for c in env.classes}
    with area.lock:
        semantic_map = area.map
        if layer == "semantics":
            rgb = map_render.colorize_semantics(semantic_map.argmax(real_classes_only=True), colors)
        elif layer == "uncertainty":
            bound = map_render.uncertainty_bound(len(env.classes))
            rgb = map_render.colorize_uncertainty(
                semantic_map.uncertainty, semantic_map.observed, bound
            )
        else:
            rgb = map_render.colorize_coverage(semantic_map.hits)
    if paths:
        rgb = map_render.draw_paths(rgb, _paths(sessions, env, mission_id), PATH_COLORS)
    return encode_png(rgb)
