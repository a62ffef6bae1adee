"""The job table as a queue: enqueue, claim atomically, heartbeat, finish, requeue stale."""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from typing import Any

from sqlalchemy import case, func, or_, select, update
from sqlalchemy.orm import Session

from service.core.errors import Conflict, TooManyRequests
from service.core.events import JOB_FINAL, record_job, record_job_by_id
from service.core.lifecycle import JOB_ACTIVE, JobStatus, check_job_move
from service.core.models import Job, ModelVersion, utcnow
from service.core.settings import Settings
from service.core.wake import on_commit as wake_workers_on_commit

ACTIVE = JOB_ACTIVE


def configured_attempts() -> int:
    """How often a job is tried: IPP_JOB_MAX_ATTEMPTS, read here for every path that queues
    one (requests, the worker's follow-up jobs, the CLI), so no caller can forget it."""
    return Settings().job_max_attempts


# What a refused request is told to wait: a queued job of the area has started by then, or
# most of a tiny one has run.
REFUSED_RETRY_AFTER_S = 30


def enqueue(
    session: Session,
    *,
    kind: str,
    environment_id: int,
    mission_id: int | None = None,
    payload: dict[str, Any] | None = None,
    requested: bool = False,
) -> Job:
    """Queue a job. ``requested``: a request (an operator's, a client's) asks for it, and it is
    refused with 429 while the area has ``queued_jobs_per_area`` jobs queued already; the
    service's own follow-up jobs (the training after the last label, the rebuild after a
    promotion) pass ``requested=False`` and are never refused."""
    if requested:
        limit = Settings().queued_jobs_per_area
        queued = session.scalar(
            select(func.count())
            .select_from(Job)
            .where(Job.environment_id == environment_id, Job.status == JobStatus.QUEUED)
        )
        if (queued or 0) >= limit:
            raise TooManyRequests(
                f"environment {environment_id} has {queued} jobs queued already, the most "
                f"a request may add to (queued_jobs_per_area={limit}); try again when one "
                "has started.",
                retry_after_s=REFUSED_RETRY_AFTER_S,
            )
    job = Job(
        kind=kind,
        environment_id=environment_id,
        mission_id=mission_id,
        status=JobStatus.QUEUED,
        payload=payload or {},
        max_attempts=configured_attempts(),
        progress={},
        result={},
    )
    session.add(job)
    session.flush()
    record_job(session, "job.queued", job, mission_id=mission_id)
    wake_workers_on_commit(session)
    return job


def active_training(session: Session, environment_id: int) -> Job | None:
    return session.scalar(
        select(Job).where(
            Job.environment_id == environment_id, Job.kind == "train", Job.status.in_(ACTIVE)
        )
    )


def enqueue_training(session: Session, *, environment_id: int, mission_id: int | None) -> Job:
    """Queue a re-training of the area that a request asked for; 409 if one is queued or
    running already, 429 past the area's bound on queued jobs."""
    existing = active_training(session, environment_id)
    if existing is not None:
        raise Conflict(
            f"Training run {existing.id} of environment {environment_id} is "
            f"{existing.status} already."
        )
    return enqueue(
        session,
        kind="train",
        environment_id=environment_id,
        mission_id=mission_id,
        requested=True,
    )


# Kinds claimed before any other: people wait on them (a completion makes the tasks that
# annotators label), and they are short next to a training.
FIRST_KINDS = ("complete",)


def claim(session: Session, *, worker: str, kinds: tuple[str, ...] | None = None) -> Job | None:
    """Claim the oldest queued job atomically, ``FIRST_KINDS`` first. PostgreSQL: SELECT ...
    FOR UPDATE SKIP LOCKED; SQLite: a conditional UPDATE (status still 'queued') inside the
    write transaction."""
    first = case((Job.kind.in_(FIRST_KINDS), 0), else_=1)
    query = select(Job.id).where(Job.status == JobStatus.QUEUED).order_by(first, Job.id).limit(1)
    if kinds:
        query = query.where(Job.kind.in_(kinds))
    if session.get_bind().dialect.name == "postgresql":
        query = query.with_for_update(skip_locked=True)
    job_id = session.scalar(query)
    if job_id is None:
        return None
    now = utcnow()
    # On PostgreSQL the row is locked already; the status condition is SQLite's claim.
    claimed = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.status == JobStatus.QUEUED)
        .values(
            status=JobStatus.RUNNING,
            worker=worker,
            heartbeat_at=now,
            started_at=now,
            attempts=Job.attempts + 1,
        )
    )
    if claimed.rowcount != 1:  # type: ignore[attr-defined]
        return None
    job = session.get(Job, job_id, populate_existing=True)
    assert job is not None
    record_job(session, "job.started", job, attempt=job.attempts)
    return job


def _update_if_held(session: Session, job_id: int, worker: str, values: dict[str, Any]) -> bool:
    """Update the job only while this worker still runs it; True when it did."""
    done = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.worker == worker, Job.status == JobStatus.RUNNING)
        .values(**values)
    )
    return done.rowcount == 1  # type: ignore[attr-defined,no-any-return]


def heartbeat(
    session: Session, job_id: int, worker: str, progress: dict[str, Any] | None = None
) -> bool:
    """Renew the claim; False when the job is no longer this worker's (cancelled, requeued)."""
    values: dict[str, Any] = {"heartbeat_at": utcnow()}
    if progress is not None:
        values["progress"] = progress
    renewed = _update_if_held(session, job_id, worker, values)
    cancel = session.scalar(select(Job.cancel_requested).where(Job.id == job_id))
    return renewed and not cancel


def finish(
    session: Session,
    job_id: int,
    worker: str,
    *,
    status: JobStatus,
    error: str | None = None,
    result: dict[str, Any] | None = None,
) -> bool:
    """End a job this worker runs with ``status``; False when it was no longer its."""
    check_job_move(job_id, JobStatus.RUNNING, status)
    values: dict[str, Any] = {"status": status, "finished_at": utcnow(), "error": error}
    if result is not None:
        values["result"] = result
    held = _update_if_held(session, job_id, worker, values)
    if held and status in JOB_FINAL:
        record_job_by_id(session, JOB_FINAL[status], job_id, error=_short(error))
    return held


def _short(error: str | None) -> str | None:
    """An error's first line, for an event (the job row keeps all of it)."""
    if error is None or not error.strip():
        return error
    return error.strip().splitlines()[0][:300]


def requeue(session: Session, job_id: int, worker: str, *, error: str) -> bool:
    """Put a job this worker ran back in the queue after a failed attempt (error kept)."""
    done = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.worker == worker, Job.status == JobStatus.RUNNING)
        .values(status=JobStatus.QUEUED, worker=None, error=error)
    )
    if done.rowcount != 1:  # type: ignore[attr-defined]
        return False
    record_job_by_id(session, "job.queued", job_id, retry=True, error=_short(error))
    wake_workers_on_commit(session)
    return True


# What a job left behind when its work committed before its attempt ended (None: not done).
DoneCheck = Callable[[Session, Job], "dict[str, Any] | None"]


def promoted(session: Session, job: Job) -> dict[str, Any] | None:
    """A job whose model version was promoted did its work (the promotion and the rebuild it
    queues commit together)."""
    made = session.scalar(select(ModelVersion).where(ModelVersion.job_id == job.id))
    if made is None:
        return None
    return {"model_version": made.version, "model_version_id": made.id}


def _succeed_if_done(session: Session, job: Job, worker: str, done: DoneCheck, error: str) -> bool:
    """End ``job`` as succeeded where ``done`` finds its work committed; True if it did."""
    result = done(session, job)
    if result is None:
        return False
    result["recovered"] = f"its work committed before the attempt ended: {_short(error)}"
    finish(session, job.id, worker, status=JobStatus.SUCCEEDED, result=result)
    return True


def fail_attempt(
    session: Session,
    job_id: int,
    worker: str,
    *,
    error: str,
    retry: bool = True,
    done: DoneCheck = promoted,
) -> str | None:
    """One attempt of a job this worker runs has failed (its handler raised, or its process
    died: a signal, the OOM killer). The job goes back to the queue, or after its last attempt
    (or at once where ``retry`` is false: its input is wrong, another attempt fails the same
    way) fails (the caller tells its mission: ``missions.lifecycle.job_ended``, in the same
    transaction). A job whose work committed before its process died (``done``: by default a
    promoted model version) succeeds, whatever the attempt. Returns the job's new status, or
    None when the job was no longer this worker's."""
    job = session.get(Job, job_id, populate_existing=True)
    if job is None or job.status != JobStatus.RUNNING or job.worker != worker:
        return None
    if _succeed_if_done(session, job, worker, done, error):
        return JobStatus.SUCCEEDED
    if retry and job.attempts < job.max_attempts:
        requeue(session, job_id, worker, error=error)
        return JobStatus.QUEUED
    finish(session, job_id, worker, status=JobStatus.FAILED, error=error)
    session.flush()
    return JobStatus.FAILED


def requeue_stale(
    session: Session, *, stale_after_s: float, done: DoneCheck = promoted
) -> list[Job]:
    """Jobs whose heartbeat stopped go back to the queue, or fail after their last attempt,
    or succeed where their work committed (``done``); returns them (the caller tells the
    missions of those that failed)."""
    cutoff = utcnow() - dt.timedelta(seconds=stale_after_s)
    stale = session.scalars(
        select(Job).where(
            Job.status == JobStatus.RUNNING,
            or_(Job.heartbeat_at.is_(None), Job.heartbeat_at < cutoff),
        )
    ).all()
    moved = []
    for job in stale:
        if job.worker is not None and _succeed_if_done(
            session, job, job.worker, done, "stale heartbeat"
        ):
            session.refresh(job)
        elif job.attempts >= job.max_attempts:
            check_job_move(job.id, job.status, JobStatus.FAILED)
            job.status, job.error = (
                JobStatus.FAILED,
                (f"worker {job.worker!r} stopped heartbeating; {job.attempts} attempts used"),
            )
            job.finished_at = utcnow()
            record_job(session, "job.failed", job, error=job.error)
        else:
            check_job_move(job.id, job.status, JobStatus.QUEUED)
            job.status, job.worker = JobStatus.QUEUED, None
            record_job(session, "job.queued", job, retry=True, error="stale heartbeat")
            wake_workers_on_commit(session)
        moved.append(job)
    session.flush()
    return moved


def cancel(session: Session, job: Job) -> Job:
    if job.status == JobStatus.QUEUED:
        job.status, job.finished_at = JobStatus.CANCELLED, utcnow()
        record_job(session, "job.cancelled", job, error="cancelled while queued")
    elif job.status == JobStatus.RUNNING:
        job.cancel_requested = True
    else:
        raise Conflict(
            f"Job {job.id} is {job.status}; only queued or running jobs can be cancelled."
        )
    session.flush()
    return job


__all__ = [
    "DoneCheck",
    "cancel",
    "claim",
    "enqueue",
    "enqueue_training",
    "fail_attempt",
    "finish",
    "heartbeat",
    "promoted",
    "requeue_stale",
]
