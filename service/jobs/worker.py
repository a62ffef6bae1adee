"""The job worker: claims jobs from the shared database and runs each in a process of its own.

The worker process only claims, heartbeats and watches; the job itself (a Lightning fit,
possibly multi-device with DDP, which re-executes its own script) runs in a child
``python -m service.jobs.run JOB_ID`` that dies with the worker. A job whose heartbeat
stops (its worker was killed) is put back in the queue by any worker, up to its attempts.

A busy or unreachable database never kills the worker: a claim, heartbeat or finish that
fails is retried (a heartbeat on the next tick, the rest with backoff). A stopped worker
(SIGTERM, SIGINT, its parent gone) ends its job's process and puts the job back.

An idle worker waits for a job's wake (``core.wake``: LISTEN/NOTIFY, a FIFO on SQLite) as well
as polling, and a worker keeps one spare job process started ahead (``--wait``: Python, torch
and Lightning imported, blocked on its stdin for the job's id; a new one as each job starts),
so that a queued job neither waits for the next poll nor for those imports.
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
from service.core.wake import Waker
from service.missions import lifecycle as mission_lifecycle

log = logging.getLogger(__name__)


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"


@dataclass
class Worker:
    settings: Settings
    name: str = ""
    kinds: tuple[str, ...] | None = None  # claim only these job kinds (None: every kind)

    def __post_init__(self) -> None:
        self.name = self.name or worker_name()
        self.engine = engine_from_settings(self.settings)
        self.sessions: sessionmaker[Session] = make_sessionmaker(self.engine)
        self._stop = False
        self._waker = Waker(self.engine)
        self._spare: subprocess.Popen[bytes] | None = None

    def stop(self, *_args: object) -> None:
        self._stop = True

    def run(self, *, max_jobs: int | None = None, idle_exit_s: float | None = None) -> int:
        """Claim and run jobs until stopped; returns how many ran."""
        watch_parent(self.stop)
        try:
            return self._run(max_jobs, idle_exit_s)
        finally:
            self._drop_spare()
            self._waker.close()
            self.engine.dispose()

    def _run(self, max_jobs: int | None, idle_exit_s: float | None) -> int:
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
                self._idle(backoff)
                backoff = min(2 * backoff, 30.0)
                continue
            backoff = self.settings.job_poll_s
            if job_id is None:
                if idle_exit_s is not None and time.monotonic() - idle_since > idle_exit_s:
                    break
                if self.settings.job_spare_process:
                    self._start_spare()
                self._idle(self.settings.job_poll_s)
                continue
            last = max_jobs is not None and ran + 1 >= max_jobs
            self.run_claimed(job_id, next_spare=self.settings.job_spare_process and not last)
            ran, idle_since = ran + 1, time.monotonic()
        return ran

    def _idle(self, seconds: float) -> None:
        """Wait for the next poll or backoff, or less: until a job is queued (its wake: the
        database took a write, so it is not busy either) or a stop."""
        deadline = time.monotonic() + seconds
        while not self._stop and (left := deadline - time.monotonic()) > 0:
            if self._waker.wait(min(0.2, left)):
                return

    def _claim_next(self) -> int | None:
        with unit_of_work(self.sessions) as session:
            stale = mission_lifecycle.requeue_stale(
                session, stale_after_s=self.settings.job_stale_after_s
            )
            if stale:
                log.warning("requeued or failed stale jobs %s", stale)
        with unit_of_work(self.sessions) as session:
            job = queue.claim(session, worker=self.name, kinds=self.kinds)
            return job.id if job else None

    def _spawn(self, *args: str, stdin: int | None = None) -> subprocess.Popen[bytes]:
        return subprocess.Popen(
            [sys.executable, "-m", "service.jobs.run", *args],
            env=child_env({**os.environ, **self.settings.as_env()}),
            preexec_fn=die_with_parent(signal.SIGKILL),
            stdin=stdin,
        )

    def _start_spare(self) -> None:
        if self._spare is None or self._spare.poll() is not None:
            self._spare = self._spawn("--wait", self.name, stdin=subprocess.PIPE)

    def _drop_spare(self) -> None:
        spare, self._spare = self._spare, None
        if spare is None:
            return
        try:
            assert spare.stdin is not None
            spare.stdin.close()  # end of input: a waiting spare exits at once
            spare.wait(timeout=2)
        except (OSError, subprocess.TimeoutExpired):  # still importing, or gone
            stop_process(spare, timeout_s=2)

    def _job_process(self, job_id: int) -> tuple[subprocess.Popen[bytes], bool]:
        """The spare process, told its job; a new process where there is none (or it died).
        The flag: whether it is the spare."""
        spare, self._spare = self._spare, None
        if spare is not None and spare.poll() is None:
            try:
                assert spare.stdin is not None
                spare.stdin.write(f"{job_id}\n".encode())
                spare.stdin.close()
                return spare, True
            except OSError:  # it died between the poll and the write
                stop_process(spare, timeout_s=2)
        return self._spawn(str(job_id), self.name), False

    def run_claimed(self, job_id: int, *, next_spare: bool = False) -> None:
        """Run one claimed job in a child process (the spare where there is one), heartbeating
        until it exits. ``next_spare``: start the next job's spare beside it (a worker's loop;
        not a one-off such as ``ipp pretrain``, which runs no next job)."""
        child, spare = self._job_process(job_id)
        log.info(
            "worker %s runs job %s in %s %s",
            self.name,
            job_id,
            "its spare process" if spare else "a new process",
            child.pid,
        )
        if next_spare:
            # The next job's process imports now, beside this one (whose first seconds read
            # its data on one core), not after it, while the next job waits.
            self._start_spare()
        while child.poll() is None:
            try:  # returns as soon as the process exits: the next job is claimed at once
                child.wait(timeout=min(self.settings.job_heartbeat_s, 0.5))
                break
            except subprocess.TimeoutExpired:
                pass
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
