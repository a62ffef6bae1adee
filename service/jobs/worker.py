"""The job worker: claims jobs from the shared database and runs each in a process of its own.

The worker process only claims, heartbeats and watches; the job itself (a Lightning fit,
possibly multi-device with DDP, which re-executes its own script) runs in a child
``python -m service.jobs.run JOB_ID`` that dies with the worker. A job whose heartbeat
stops (its worker was killed) is put back in the queue by any worker, up to its attempts.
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

from sqlalchemy.orm import Session, sessionmaker

from service.core.db import engine_from_settings, make_sessionmaker, unit_of_work
from service.core.models import Job
from service.core.settings import Settings
from service.jobs import queue

log = logging.getLogger(__name__)


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, signal.SIGKILL)
    except OSError:
        pass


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
        ran, idle_since = 0, time.monotonic()
        while not self._stop and (max_jobs is None or ran < max_jobs):
            with unit_of_work(self.sessions) as session:
                requeued = queue.requeue_stale(
                    session, stale_after_s=self.settings.job_stale_after_s
                )
                if requeued:
                    log.warning("requeued stale jobs %s", requeued)
            with unit_of_work(self.sessions) as session:
                job = queue.claim(session, worker=self.name)
                job_id = job.id if job else None
            if job_id is None:
                if idle_exit_s is not None and time.monotonic() - idle_since > idle_exit_s:
                    break
                time.sleep(self.settings.job_poll_s)
                continue
            self.run_claimed(job_id)
            ran, idle_since = ran + 1, time.monotonic()
        self.engine.dispose()
        return ran

    def run_claimed(self, job_id: int) -> None:
        """Run one claimed job in a child process, heartbeating until it exits."""
        log.info("worker %s runs job %s", self.name, job_id)
        child = subprocess.Popen(
            [sys.executable, "-m", "service.jobs.run", str(job_id), self.name],
            env={**os.environ, **self.settings.as_env()},
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
        )
        while child.poll() is None:
            time.sleep(min(self.settings.job_heartbeat_s, 1.0))
            with unit_of_work(self.sessions) as session:
                mine = queue.heartbeat(session, job_id, self.name)
            if mine or child.poll() is not None:
                continue
            with self.sessions() as session:
                job = session.get(Job, job_id)
                cancelled = job is not None and job.status == "running" and job.cancel_requested
            if not cancelled:
                continue  # the job process finished the job itself and is exiting
            log.warning("job %s was cancelled; stopping its process", job_id)
            child.terminate()
            try:
                child.wait(timeout=30)
            except subprocess.TimeoutExpired:
                child.kill()
            with unit_of_work(self.sessions) as session:
                queue.finish(
                    session, job_id, self.name, status="cancelled", error="cancelled by request"
                )
            return
        if child.returncode != 0:
            with unit_of_work(self.sessions) as session:
                job = session.get(Job, job_id)
                if job is not None and job.status == "running" and job.worker == self.name:
                    queue.finish(
                        session,
                        job_id,
                        self.name,
                        status="failed",
                        error=f"job process exited with status {child.returncode}",
                    )
