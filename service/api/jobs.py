"""Training runs: queue one by hand, watch it, cancel it; and every job of an area (training,
pretraining, map rebuilds), numbered per kind."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.api.deps import AnyRole, IdPath, Operator, ReadSessionDep, SessionDep
from service.api.pages import PAGE_RESPONSES, PageDep
from service.core import queue
from service.core.errors import ERROR_RESPONSES, QUEUE_FULL, NotFound
from service.core.lookup import get_environment
from service.core.models import Job
from service.core.schemas import EpochOut, JobOut, from_row
from service.learning.history import epoch_curve
from service.missions import lifecycle as mission_lifecycle

router = APIRouter(tags=["training"], responses=ERROR_RESPONSES)


def job_numbers(session: Session, env_id: int, ids: list[int]) -> dict[int, int]:
    """Each job's number among its area's jobs of its kind (1, 2, ...), in one query."""
    numbered = (
        select(
            Job.id,
            func.row_number().over(partition_by=Job.kind, order_by=Job.id).label("number"),
        )
        .where(Job.environment_id == env_id)
        .subquery()
    )
    rows = session.execute(
        select(numbered.c.id, numbered.c.number).where(numbered.c.id.in_(ids))
    ).all()
    return {int(i): int(n) for i, n in rows}


def job_out(session: Session, job: Job, number: int | None = None) -> JobOut:
    if number is None:
        session.flush()  # a job queued in this transaction is counted
        number = job_numbers(session, job.environment_id, [job.id])[job.id]
    return from_row(
        JobOut, job, number=number, progress=job.progress or {}, result=job.result or {}
    )


def jobs_out(session: Session, env_id: int, jobs: list[Job]) -> list[JobOut]:
    numbers = job_numbers(session, env_id, [j.id for j in jobs]) if jobs else {}
    return [job_out(session, j, numbers[j.id]) for j in jobs]


def _training_run(session: SessionDep, run_id: int) -> Job:
    job = session.get(Job, run_id)
    if job is None or job.kind != "train":
        raise NotFound(f"Training run {run_id} does not exist.")
    return job


@router.post("/environments/{env_id}/training-runs", status_code=201, responses=QUEUE_FULL)
def queue_training_run(env_id: IdPath, session: SessionDep, _who: Operator) -> JobOut:
    """Re-train the area's model on every label so far (409 if a run is queued or running)."""
    env = get_environment(session, env_id)
    return job_out(session, queue.enqueue_training(session, environment_id=env.id, mission_id=None))


@router.get("/environments/{env_id}/training-runs", responses=PAGE_RESPONSES)
def list_training_runs(
    env_id: IdPath, paging: PageDep, session: ReadSessionDep, _who: AnyRole
) -> list[JobOut]:
    """The area's training runs, oldest first, one page at a time (`Link` names the next)."""
    env = get_environment(session, env_id)
    query = select(Job).where(Job.environment_id == env.id, Job.kind == "train").order_by(Job.id)
    return jobs_out(session, env.id, paging.of_query(session, query))


JobKind = Literal["complete", "train", "pretrain", "rebuild_maps"]  # lifecycle.JOB_KINDS


@router.get("/environments/{env_id}/jobs", responses=PAGE_RESPONSES, tags=["jobs"])
def list_jobs(
    env_id: IdPath,
    paging: PageDep,
    session: ReadSessionDep,
    _who: AnyRole,
    kind: Annotated[JobKind | None, Query(description="only jobs of this kind")] = None,
) -> list[JobOut]:
    """Every job of the area (completions, training runs, pretraining, map rebuilds), oldest
    first, a page at a time: status, progress, result, error, and its `number` among its
    kind."""
    env = get_environment(session, env_id)
    query = select(Job).where(Job.environment_id == env.id).order_by(Job.id)
    if kind is not None:
        query = query.where(Job.kind == kind)
    return jobs_out(session, env.id, paging.of_query(session, query))


@router.get("/training-runs/{run_id}")
def get_training_run(run_id: IdPath, session: ReadSessionDep, _who: AnyRole) -> JobOut:
    """Status (queued/running/succeeded/failed/cancelled), attempts, progress (epoch, val
    mIoU), result and error."""
    return job_out(session, _training_run(session, run_id))


@router.get("/training-runs/{run_id}/epochs")
def get_training_run_epochs(
    run_id: IdPath, session: ReadSessionDep, _who: AnyRole
) -> list[EpochOut]:
    """The run's val mIoU after each epoch so far, epochs from 1 (a retried run: its last
    attempt's). With validation images, as many as its `progress.epoch + 1` while it runs
    and its `result.epochs` once it is done (the console's chart and runs table)."""
    return epoch_curve(session, _training_run(session, run_id))


@router.post("/training-runs/{run_id}/cancel")
def cancel_training_run(run_id: IdPath, session: SessionDep, _who: Operator) -> JobOut:
    """Cancel a queued run at once, or ask a running one to stop; the previous model stays, and
    the mission waiting on the run fails, saying so (its labels stay for the next run)."""
    job = queue.cancel(session, _training_run(session, run_id))
    mission_lifecycle.job_ended(session, job)  # cancelled while queued: at once
    return job_out(session, job)
