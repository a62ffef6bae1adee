"""The statuses of missions, jobs and label tasks, and the moves a mission makes, in one
place: every change of a mission's status goes through :func:`move_mission`, which refuses a
move the table does not hold and records the ``mission.status`` event with it.

A mission flies, is claimed for completion (``completing``: its labelling tasks are being
made; a stale claim, its process dead, is taken over), waits for its labels, trains, and is
done; or it is aborted while flying, fails when its training fails for good, or flies again
when a completion fails midway."""

from __future__ import annotations

from enum import StrEnum
from typing import Any

from sqlalchemy.orm import Session

from service.core.events import record_mission_status
from service.core.models import Mission

__all__ = [
    "MISSION_MOVES",
    "IllegalTransition",
    "JobStatus",
    "MissionStatus",
    "TaskStatus",
    "check_mission_move",
    "move_mission",
]


class MissionStatus(StrEnum):
    FLYING = "flying"
    COMPLETING = "completing"
    LABELLING = "labelling"
    TRAINING = "training"
    DONE = "done"
    FAILED = "failed"
    ABORTED = "aborted"


class JobStatus(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


class TaskStatus(StrEnum):
    PENDING = "pending"  # made by a completion that has not committed yet
    OPEN = "open"
    DONE = "done"


M = MissionStatus
MISSION_MOVES: dict[MissionStatus, frozenset[MissionStatus]] = {
    M.FLYING: frozenset({M.COMPLETING, M.ABORTED}),
    # Done making tasks; or back to flying when it failed; or a stale claim taken over.
    M.COMPLETING: frozenset({M.LABELLING, M.FLYING, M.COMPLETING}),
    M.LABELLING: frozenset({M.TRAINING}),
    M.TRAINING: frozenset({M.DONE, M.FAILED}),
    M.DONE: frozenset(),
    M.FAILED: frozenset(),
    M.ABORTED: frozenset(),
}


class IllegalTransition(RuntimeError):
    """A status change the lifecycle does not allow: a bug in the caller, not bad input."""


def check_mission_move(mission_id: int, frm: str, to: MissionStatus) -> None:
    if to not in MISSION_MOVES[MissionStatus(frm)]:
        allowed = sorted(MISSION_MOVES[MissionStatus(frm)]) or "nothing: it is final"
        raise IllegalTransition(
            f"mission {mission_id} cannot go from {frm!r} to {str(to)!r} (from {frm!r}: {allowed})"
        )


def move_mission(session: Session, mission: Mission, to: MissionStatus, **values: Any) -> None:
    """Move ``mission`` (held under its row lock by the caller) to ``to``, setting ``values``
    on it too, and record the ``mission.status`` event; IllegalTransition otherwise."""
    check_mission_move(mission.id, mission.status, to)
    mission.status = to.value
    for name, value in values.items():
        setattr(mission, name, value)
    record_mission_status(session, mission)
