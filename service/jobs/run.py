"""Entry point of one job's process: ``python -m service.jobs.run JOB_ID WORKER``, or
``--wait WORKER``: a spare process that has made its imports and reads the job's id from its
stdin (it exits quietly at the end of its input: its worker no longer needs it)."""

from __future__ import annotations

import logging
import os
import sys
import threading
import traceback
from typing import Any

from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from service.core import queue
from service.core.db import (
    engine_from_settings,
    make_sessionmaker,
    retry_transaction,
    unit_of_work,
)
from service.core.errors import AppError
from service.core.events import record_job
from service.core.lifecycle import JobStatus
from service.core.models import Job
from service.core.processes import keep_freed_memory, watch_parent
from service.core.settings import Settings
from service.jobs.tasks import HANDLERS
from service.jobs.versions import JobCancelled, JobRun
from service.missions import lifecycle as mission_lifecycle
from service.profiles import budget_summary, settings_profile

log = logging.getLogger("service.jobs.run")


def run_job(
    settings: Settings, job_id: int, worker: str, sessions: sessionmaker[Session] | None = None
) -> int:
    """Run the job ``worker`` claimed; 0 when it ended (done, cancelled), 1 when the attempt
    failed, 2 when it was not this worker's. ``sessions``: run on these (a process that holds
    its own; else an engine is made from the settings and disposed of at the end)."""
    engine = None
    if sessions is None:
        engine = engine_from_settings(settings)
        sessions = make_sessionmaker(engine)
    try:
        return _run_job(settings, sessions, job_id, worker)
    finally:
        if engine is not None:
            engine.dispose()


def _run_job(settings: Settings, sessions: sessionmaker[Session], job_id: int, worker: str) -> int:
    profile = settings_profile(settings)
    with sessions() as session:
        job = session.get(Job, job_id)
        if job is None or job.status != JobStatus.RUNNING or job.worker != worker:
            log.error("job %s is not running under %s", job_id, worker)
            return 2
        session.expunge(job)
    # Under DDP every rank runs this; only rank 0 writes to the database.
    rank_zero = (
        int(os.environ.get("LOCAL_RANK", "0")) == 0 and int(os.environ.get("NODE_RANK", "0")) == 0
    )
    cancelled = threading.Event()
    epochs_told: set[int] = set()

    def progress(values: dict[str, Any]) -> None:
        if not rank_zero:
            return
        epoch = values.get("epoch")
        new_epoch = isinstance(epoch, int) and epoch not in epochs_told
        try:
            with unit_of_work(sessions) as session:
                if not queue.heartbeat(session, job_id, worker, progress=values):
                    cancelled.set()
                elif new_epoch:
                    # One job.epoch per epoch, in the transaction that stores the progress.
                    record_job(
                        session,
                        "job.epoch",
                        job,
                        epoch=epoch,
                        epochs=values.get("max_epochs"),
                        val_miou=values.get("val_miou"),
                        # pretraining counts steps: its epochs with their total and the step
                        **{k: values[k] for k in ("step", "max_steps") if k in values},
                    )
            if new_epoch and isinstance(epoch, int):
                epochs_told.add(epoch)
        except OperationalError as exc:  # a busy database is no reason to stop a fit
            log.warning("progress of job %s not stored, the database is busy (%s)", job_id, exc)
        if cancelled.is_set():
            raise JobCancelled(f"job {job_id} was cancelled")

    try:
        result = HANDLERS[job.kind](JobRun(settings, profile, sessions, job, progress))
    except JobCancelled:
        with unit_of_work(sessions) as session:
            mission_lifecycle.cancelled(session, job_id, worker)
        return 0
    except Exception as exc:  # a failed job records its error; the model stays as it was
        log.exception("job %s failed", job_id)
        if rank_zero:
            detail = f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=8)}"
            # A 4xx-kind error (a dataset or class table that is wrong) fails the same way
            # every time: no retry.
            retry = not (isinstance(exc, AppError) and exc.status_code < 500)
            retry_transaction(
                sessions,
                lambda s: mission_lifecycle.fail_attempt(
                    s, job_id, worker, error=detail, retry=retry
                ),
                what=f"recording the failed attempt of job {job_id}",
            )
        return 1
    if rank_zero:
        # What it trained with, so that a reader can tell a fast run from a full one.
        result = {**result, "training_budget": budget_summary(profile, settings.training_budget)}
        retry_transaction(
            sessions,
            lambda s: queue.finish(s, job_id, worker, status=JobStatus.SUCCEEDED, result=result),
            what=f"finishing job {job_id}",
        )
    return 0


def _wait_for_job() -> int | None:
    try:
        line = sys.stdin.readline()
    except KeyboardInterrupt:  # Ctrl-C on the service: its worker stops too
        return None
    return int(line) if line.strip() else None


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    watch_parent(lambda: os._exit(1))  # the worker is gone: so is this job's claim
    keep_freed_memory()  # one fit per process: reuse its freed activations, no page faults
    if sys.argv[1] == "--wait":
        worker = sys.argv[2]
        job_id = _wait_for_job()
        if job_id is None:
            sys.exit(0)
        # DDP starts its other ranks with this process's argv: they must get the job's id.
        sys.argv[1:] = [str(job_id), worker]
    job_id, worker = int(sys.argv[1]), sys.argv[2]
    code = run_job(Settings(), job_id, worker)
    # Everything is committed and the engine disposed of: skip the interpreter's teardown
    # (a second or more of freeing torch's memory and modules), for which the worker, and
    # the next job, would wait.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    main()
