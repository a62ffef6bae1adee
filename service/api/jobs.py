"""Training runs: queue one by hand, watch it, cancel it."""

from __future__ import annotations

from fastapi import APIRouter
from sqlalchemy import select

from service.api.deps import AnyRole, IdPath, Operator, SessionDep
from service.api.pages import PAGE_RESPONSES, PageDep
from service.core import queue
from service.core.errors import ERROR_RESPONSES, QUEUE_FULL, NotFound
from service.core.lookup import get_environment
from service.core.models import Job
from service.core.schemas import JobOut, from_row

router = APIRouter(tags=["training"], responses=ERROR_RESPONSES)


def job_out(job: Job) -> JobOut:
    return from_row(JobOut, job, progress=job.progress or {}, result=job.result or {})


def _training_run(session: SessionDep, run_id: int) -> Job:
    job = session.get(Job, run_id)
    if job is None or job.kind != "train":
        raise NotFound(f"Training run {run_id} does not exist.")
    return job


@router.post("/environments/{env_id}/training-runs", status_code=201, responses=QUEUE_FULL)
def queue_training_run(env_id: IdPath, session: SessionDep, _who: Operator) -> JobOut:
    """Re-train the area's model on every label so far (409 if a run is queued or running)."""
    env = get_environment(session, env_id)
    return job_out(queue.enqueue_training(session, environment_id=env.id, mission_id=None))


@router.get("/environments/{env_id}/training-runs", responses=PAGE_RESPONSES)
def list_training_runs(
    env_id: IdPath, paging: PageDep, session: SessionDep, _who: AnyRole
) -> list[JobOut]:
    """The area's training runs, oldest first, one page at a time (`Link` names the next)."""
    env = get_environment(session, env_id)
    query = select(Job).where(Job.environment_id == env.id, Job.kind == "train").order_by(Job.id)
    return [job_out(j) for j in paging.of_query(session, query)]


@router.get("/training-runs/{run_id}")
def get_training_run(run_id: IdPath, session: SessionDep, _who: AnyRole) -> JobOut:
    """Status (queued/running/succeeded/failed/cancelled), attempts, progress (epoch, val
    mIoU), result and error."""
    return job_out(_training_run(session, run_id))


@router.post("/training-runs/{run_id}/cancel")
def cancel_training_run(run_id: IdPath, session: SessionDep, _who: Operator) -> JobOut:
    """Cancel a queued run at once, or ask a running one to stop; the previous model stays."""
    return job_out(queue.cancel(session, _training_run(session, run_id)))
