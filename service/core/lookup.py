"""Rows by id, or a 404 naming the id: the lookups every room makes."""

from __future__ import annotations

from sqlalchemy.orm import Session

from service.core.errors import NotFound
from service.core.models import Environment, Mission


def get_environment(session: Session, env_id: int, *, for_update: bool = False) -> Environment:
    env = session.get(Environment, env_id, with_for_update=for_update)
    if env is None:
        raise NotFound(f"Environment {env_id} does not exist.")
    return env


def get_mission(session: Session, mission_id: int, *, for_update: bool = False) -> Mission:
    mission = session.get(Mission, mission_id, with_for_update=for_update)
    if mission is None:
        raise NotFound(f"Mission {mission_id} does not exist.")
    return mission
