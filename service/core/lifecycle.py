"""The statuses of missions, jobs and label tasks, and the moves a mission makes, in one
place: every change of a mission's status goes through :func:`move_mission`, which refuses a
move the table does not hold and records the ``mission.status`` event with it.

A mission flies, is completed (``completing``: a ``complete`` job makes its labelling tasks;
the job queue retries it and takes it over from a dead process), waits for its labels, trains,
and is done; or it is aborted while flying, fails when its training fails for good or is
cancelled, or flies again when its completion fails for good."""

from __future__ import annotations

from enum import StrEnum
from typing import Any

from sqlalchemy.orm import Session

from service.core.events import record_mission_status
from service.core.models import Mission

__all__ = [
    "JOB_ACTIVE",
    "JOB_MOVES",
    "MISSION_MOVES",
    "TASK_MOVES",
    "IllegalTransition",
    "JobStatus",
    "MissionStatus",
    "TaskStatus",
    "check_job_move",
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


# Every kind of job a worker runs (``service.jobs.tasks.HANDLERS`` has one handler each).
JOB_KINDS = ("complete", "train", "rebuild_maps", "pretrain")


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
    # Done making tasks; or back to flying when its completion job failed for good.
    M.COMPLETING: frozenset({M.LABELLING, M.FLYING}),
    M.LABELLING: frozenset({M.TRAINING}),
    M.TRAINING: frozenset({M.DONE, M.FAILED}),
    M.DONE: frozenset(),
    M.FAILED: frozenset(),
    M.ABORTED: frozenset(),
}


J = JobStatus
# A job is claimed, then finishes, or goes back to the queue (a failed attempt, a stale
# heartbeat); a queued job may be cancelled at once (a running one is asked to stop).
JOB_MOVES: dict[JobStatus, frozenset[JobStatus]] = {
    J.QUEUED: frozenset({J.RUNNING, J.CANCELLED}),
    J.RUNNING: frozenset({J.SUCCEEDED, J.FAILED, J.CANCELLED, J.QUEUED}),
    J.SUCCEEDED: frozenset(),
    J.FAILED: frozenset(),
    J.CANCELLED: frozenset(),
}
JOB_ACTIVE: tuple[JobStatus, ...] = (J.QUEUED, J.RUNNING)

T = TaskStatus
# A completion makes its tasks pending and opens them when it commits (or makes an empty one
# done at once); answers finish them.
TASK_MOVES: dict[TaskStatus, frozenset[TaskStatus]] = {
    T.PENDING: frozenset({T.OPEN}),
    T.OPEN: frozenset({T.DONE}),
    T.DONE: frozenset(),
}


class IllegalTransition(RuntimeError):
    """A status change the lifecycle does not allow: a bug in the caller, not bad input."""


def _refuse(what: str, frm: str, to: str, allowed: frozenset[str]) -> IllegalTransition:
    moves = ", ".join(sorted(str(s) for s in allowed)) or "nothing: it is final"
    return IllegalTransition(
        f"{what} cannot go from {str(frm)!r} to {str(to)!r} (from {str(frm)!r}: {moves})"
    )


def check_mission_move(mission_id: int, frm: str, to: MissionStatus) -> None:
    allowed = MISSION_MOVES[MissionStatus(frm)]
    if to not in allowed:
        raise _refuse(f"mission {mission_id}", frm, to, allowed)


def check_job_move(job_id: int, frm: str, to: JobStatus) -> None:
    allowed = JOB_MOVES[JobStatus(frm)]
    if to not in allowed:
        raise _refuse(f"job {job_id}", frm, to, allowed)


def move_mission(session: Session, mission: Mission, to: MissionStatus, **values: Any) -> None:
    """Move ``mission`` (held under its row lock by the caller) to ``to``, setting ``values``
    on it too, and record the ``mission.status`` event; IllegalTransition otherwise."""
    check_mission_move(mission.id, mission.status, to)
    mission.status = to.value
    for name, value in values.items():
        setattr(mission, name, value)
    record_mission_status(session, mission)
