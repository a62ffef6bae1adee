"""The job worker: claims jobs from the shared database and runs each in a process of its own.

The worker process only claims, heartbeats and watches; the job itself (a Lightning fit,
possibly multi-device with DDP, which re-executes its own script) runs in a child
``python -m service.jobs.run JOB_ID`` that dies with the worker. A job whose heartbeat
stops (its worker was killed) is put back in the queue by any worker, up to its attempts.

A busy or unreachable database never kills the worker: a claim, heartbeat or finish that
fails is retried (a heartbeat on the next tick, the rest with backoff). A stopped worker
(SIGTERM, SIGINT, its parent gone) ends its job's process and puts the job back.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass

from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from service.core import queue
from service.core.db import (
    engine_from_settings,
    make_sessionmaker,
    retry_transaction,
    unit_of_work,
)
from service.core.lifecycle import JobStatus
from service.core.models import Job
from service.core.processes import child_env, die_with_parent, stop_process, watch_parent
from service.core.settings import Settings
from service.missions import lifecycle as mission_lifecycle

log = logging.getLogger(__name__)


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"


@dataclass
class Worker:
    settings: Settings
    name: str = ""

    def __post_init__(self) -> None:
        self.name = self.name or worker_name()
        self.engine = engine_from_settings(self.settings)
        self.sessions: sessionmaker[Session] = make_sessionmaker(self.engine)
        self._stop = False

    def stop(self, *_args: object) -> None:
        self._stop = True

    def run(self, *, max_jobs: int | None = None, idle_exit_s: float | None = None) -> int:
        """Claim and run jobs until stopped; returns how many ran."""
        watch_parent(self.stop)
        ran, idle_since = 0, time.monotonic()
        backoff = self.settings.job_poll_s
        while not self._stop and (max_jobs is None or ran < max_jobs):
            try:
                job_id = self._claim_next()
            except OperationalError as exc:
                log.warning(
                    "worker %s: database busy (%s); retrying in %.1f s",
                    self.name,
                    exc.orig,
                    backoff,
                )
                self._sleep(backoff)
                backoff = min(2 * backoff, 30.0)
                continue
            backoff = self.settings.job_poll_s
            if job_id is None:
                if idle_exit_s is not None and time.monotonic() - idle_since > idle_exit_s:
                    break
                self._sleep(self.settings.job_poll_s)
                continue
            self.run_claimed(job_id)
            ran, idle_since = ran + 1, time.monotonic()
        self.engine.dispose()
        return ran

    def _sleep(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while not self._stop and time.monotonic() < deadline:
            time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))

    def _claim_next(self) -> int | None:
        with unit_of_work(self.sessions) as session:
            stale = mission_lifecycle.requeue_stale(
                session, stale_after_s=self.settings.job_stale_after_s
            )
            if stale:
                log.warning("requeued or failed stale jobs %s", stale)
        with unit_of_work(self.sessions) as session:
            job = queue.claim(session, worker=self.name)
            return job.id if job else None

    def run_claimed(self, job_id: int) -> None:
        """Run one claimed job in a child process, heartbeating until it exits."""
        log.info("worker %s runs job %s", self.name, job_id)
        child = subprocess.Popen(
            [sys.executable, "-m", "service.jobs.run", str(job_id), self.name],
            env=child_env({**os.environ, **self.settings.as_env()}),
            preexec_fn=die_with_parent(signal.SIGKILL),
        )
        while child.poll() is None:
            time.sleep(min(self.settings.job_heartbeat_s, 0.5))
            if self._stop:
                self._give_back(job_id, child)
                return
            try:
                with unit_of_work(self.sessions) as session:
                    mine = queue.heartbeat(session, job_id, self.name)
                    cancelled = False
                    if not mine:
                        job = session.get(Job, job_id)
                        cancelled = (
                            job is not None
                            and job.status == JobStatus.RUNNING
                            and job.cancel_requested
                        )
            except OperationalError as exc:  # busy: the next tick tries again
                log.warning("heartbeat of job %s met a busy database (%s)", job_id, exc.orig)
                continue
            if mine or not cancelled or child.poll() is not None:
                continue  # not cancelled: the job process finished the job and is exiting
            log.warning("job %s was cancelled; stopping its process", job_id)
            stop_process(child, timeout_s=30)
            retry_transaction(
                self.sessions,
                lambda s: mission_lifecycle.cancelled(s, job_id, self.name),
                what=f"cancelling job {job_id}",
            )
            return
        if child.returncode != 0:
            retry_transaction(
                self.sessions,
                lambda s: _fail_if_mine(s, job_id, self.name, child.returncode),
                what=f"recording the failure of job {job_id}",
            )

    def _give_back(self, job_id: int, child: subprocess.Popen[bytes]) -> None:
        """The worker is stopping: end the job's process and put the job back in the queue
        (the attempt it used stays counted)."""
        log.warning("worker %s stops; job %s goes back to the queue", self.name, job_id)
        # Lightning defers SIGTERM to the next batch; a job loses nothing by being killed
        # (its results are written in one transaction at its end), so do not wait long.
        stop_process(child, timeout_s=3)
        try:
            retry_transaction(
                self.sessions,
                lambda s: queue.requeue(s, job_id, self.name, error="its worker was stopped"),
                what=f"requeueing job {job_id}",
                attempts=3,
            )
        except OperationalError:
            log.exception("job %s stays 'running' until its heartbeat goes stale", job_id)


def _fail_if_mine(session: Session, job_id: int, worker: str, returncode: int) -> None:
    """The job's process exited without ending its job (killed by a signal, or it crashed):
    that attempt failed like any other, so the job is retried up to its attempts."""
    if returncode < 0:
        try:
            how = f"was killed by {signal.Signals(-returncode).name}"
        except ValueError:
            how = f"was killed by signal {-returncode}"
    else:
        how = f"exited with status {returncode}"
    mission_lifecycle.fail_attempt(session, job_id, worker, error=f"job process {how}")
