"""A mission's life after its flight, as the jobs that carry it: completing it queues the
``complete`` job that makes its labelling tasks; the last task done queues its training; a
job that ends without doing its work (failed for good, cancelled) moves the mission waiting
on it, saying why. The moves themselves are :mod:`service.core.lifecycle`'s table."""

from __future__ import annotations

from typing import Any

from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from service.core import queue
from service.core.errors import Conflict
from service.core.lifecycle import JOB_ACTIVE, JobStatus, MissionStatus, TaskStatus, move_mission
from service.core.models import Job, LabelTask, MapSnapshot, Mission, utcnow

__all__ = [
    "cancelled",
    "completion_job",
    "fail_attempt",
    "job_ended",
    "job_id_ended",
    "labels_done",
    "requeue_stale",
    "start_completion",
]

COMPLETE = "complete"  # the job kind that makes a flown mission's labelling tasks
# Where a mission is once its completion job has made its tasks.
_COMPLETED = (
    MissionStatus.LABELLING,
    MissionStatus.TRAINING,
    MissionStatus.DONE,
    MissionStatus.FAILED,
)


def completion_job(session: Session, mission_id: int) -> Job | None:
    """The mission's queued or running ``complete`` job, if any."""
    return session.scalar(
        select(Job).where(
            Job.mission_id == mission_id, Job.kind == COMPLETE, Job.status.in_(JOB_ACTIVE)
        )
    )


def start_completion(
    session: Session, mission: Mission, *, flight_map: MapSnapshot | None = None
) -> Job:
    """End the flight of ``mission`` (under its row lock): ``flying`` → ``completing`` and its
    ``complete`` job queued, in the caller's transaction, with ``flight_map`` (the live maps
    as the flight left them, which the job adopts) where given. Asking again answers the same
    job, while it completes and after it has (a vehicle that retries after a lost answer is not
    refused); a mission left 'completing' without a job (a database from before completion
    was a job) gets one. 409 for a mission that was not completed (aborted, not flown)."""
    if mission.status == MissionStatus.COMPLETING:
        job = completion_job(session, mission.id)
        if job is not None:
            return job
        return queue.enqueue(
            session, kind=COMPLETE, environment_id=mission.environment_id, mission_id=mission.id
        )
    if mission.status in _COMPLETED:
        done = session.scalar(
            select(Job)
            .where(
                Job.mission_id == mission.id,
                Job.kind == COMPLETE,
                Job.status == JobStatus.SUCCEEDED,
            )
            .order_by(Job.id.desc())
            .limit(1)
        )
        if done is not None:
            return done
    if mission.status != MissionStatus.FLYING:
        raise Conflict(
            f"Mission {mission.id} is {mission.status!r}; only a flying mission can be completed."
        )
    move_mission(session, mission, MissionStatus.COMPLETING, completed_at=utcnow(), error=None)
    if flight_map is not None:
        # one flight map per mission: an earlier failed completion's is older than this one
        session.execute(
            delete(MapSnapshot).where(
                MapSnapshot.mission_id == mission.id, MapSnapshot.kind == flight_map.kind
            )
        )
        session.add(flight_map)
    return queue.enqueue(
        session, kind=COMPLETE, environment_id=mission.environment_id, mission_id=mission.id
    )


def labels_done(session: Session, mission: Mission) -> Job | None:
    """Call in the transaction that finished one of the mission's tasks (or opened them).
    When every task is done and the mission is still 'labelling', it moves to 'training' and
    its training run is queued (even beside another training of the area: see below), exactly
    once, because the status change and the check happen under the mission row's lock
    (SQLite: the write transaction; PostgreSQL: FOR NO KEY UPDATE, which queues other
    completions but not the KEY SHARE locks that rows referring to the mission take: counters
    and tasks written earlier in the same transactions)."""
    session.refresh(mission, with_for_update={"key_share": True})
    if mission.status != MissionStatus.LABELLING:
        return None
    open_task = session.scalar(
        select(LabelTask.id).where(
            LabelTask.mission_id == mission.id, LabelTask.status != TaskStatus.DONE
        )
    )
    if open_task is not None:
        return None
    move_mission(session, mission, MissionStatus.TRAINING)
    active = queue.active_training(session, mission.environment_id)
    if active is not None and active.status == JobStatus.QUEUED and active.mission_id is None:
        # A run queued by hand and not started reads these labels when it starts, and its
        # rebuild finishes the area's newest mission: this one.
        return None
    # Any other active run has read its labels already (running) or finishes only its own
    # mission (queued for another): this mission gets a run of its own.
    return queue.enqueue(
        session, kind="train", environment_id=mission.environment_id, mission_id=mission.id
    )


def job_ended(session: Session, job: Job) -> None:
    """Call in the transaction that ended ``job`` as failed for good or cancelled: the mission
    waiting on it does not wait for ever. A completion's mission flies again (complete or
    abort it again; the error says why); a mission waiting on its training or the map rebuild
    after it fails, saying why (its labels stay: the next training of the area uses them)."""
    if job.mission_id is None or job.status not in (JobStatus.FAILED, JobStatus.CANCELLED):
        return
    mission = session.get(Mission, job.mission_id, with_for_update=True)
    if mission is None:
        return
    how = (
        "was cancelled"
        if job.status == JobStatus.CANCELLED
        else f"failed after {job.attempts} attempt{'' if job.attempts == 1 else 's'}: {job.error}"
    )
    why = f"{job.kind} job {job.id} {how}"[:2000]
    if job.kind == COMPLETE and mission.status == MissionStatus.COMPLETING:
        move_mission(session, mission, MissionStatus.FLYING, completed_at=None, error=why)
    elif job.kind != COMPLETE and mission.status == MissionStatus.TRAINING:
        move_mission(session, mission, MissionStatus.FAILED, error=why)


def job_id_ended(session: Session, job_id: int) -> None:
    """:func:`job_ended` for a job ended by a statement (its row read afresh)."""
    job_ended(session, session.get_one(Job, job_id, populate_existing=True))


def _work_done(session: Session, job: Job) -> dict[str, Any] | None:
    """What a job left when its work committed before its attempt ended: a training's promoted
    model version; a completion's tasks, once its last commit moved the mission on."""
    if job.kind != COMPLETE:
        return queue.promoted(session, job)
    status = session.scalar(select(Mission.status).where(Mission.id == job.mission_id))
    return {"mission_status": str(status)} if status in _COMPLETED else None


def fail_attempt(
    session: Session, job_id: int, worker: str, *, error: str, retry: bool = True
) -> str | None:
    """:func:`service.core.queue.fail_attempt`, and where that ends the job, its mission is
    told (same transaction). What the worker and a job's process call."""
    status = queue.fail_attempt(session, job_id, worker, error=error, retry=retry, done=_work_done)
    if status == JobStatus.FAILED:
        job_id_ended(session, job_id)
    return status


def requeue_stale(session: Session, *, stale_after_s: float) -> list[int]:
    """:func:`service.core.queue.requeue_stale`, and the missions of the jobs that failed for
    good are told (same transaction); returns the ids of the jobs it moved."""
    moved = queue.requeue_stale(session, stale_after_s=stale_after_s, done=_work_done)
    for job in moved:
        job_ended(session, job)
    return [job.id for job in moved]


def cancelled(session: Session, job_id: int, worker: str) -> bool:
    """End a running job this worker was asked to stop as cancelled, and tell its mission
    (same transaction); False when it was no longer this worker's."""
    held = queue.finish(
        session, job_id, worker, status=JobStatus.CANCELLED, error="cancelled by request"
    )
    if held:
        job_id_ended(session, job_id)
    return held
