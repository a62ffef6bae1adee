"""``ipp serve``'s embedded worker, supervised: started beside the server, restarted (with
backoff) whenever it dies, and stopped with the server. The worker dies with the server as
well (PR_SET_PDEATHSIG and the parent-pid watchdog of :mod:`service.core.processes`)."""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable

from service.core.processes import child_env, die_with_parent, stop_process

log = logging.getLogger(__name__)

# A worker that stayed up this long was healthy: its next restart starts the backoff over.
_HEALTHY_S = 60.0
# The supervised command: `ipp worker` (its options follow it).
WORKER_COMMAND = (sys.executable, "-m", "service.cli", "worker")


class WorkerSupervisor:
    def __init__(
        self,
        env: dict[str, str],
        *,
        command: list[str] | None = None,
        restart: Callable[[], bool] = lambda: True,
        check_s: float = 0.5,
        first_backoff_s: float = 1.0,
        max_backoff_s: float = 30.0,
    ) -> None:
        self.command = command or list(WORKER_COMMAND)
        self.env = env
        self.restart = restart  # asked before each restart: False once the server is stopping
        self.check_s, self.first_backoff_s, self.max_backoff_s = (
            check_s,
            first_backoff_s,
            max_backoff_s,
        )
        self.starts = 0
        self.process: subprocess.Popen[bytes] | None = None
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._supervise, name="worker-supervisor")

    def start(self) -> None:
        self._thread.start()

    def _supervise(self) -> None:
        # The worker is spawned from this thread, which lives until stop(): PDEATHSIG fires
        # when the spawning *thread* ends, so it must not be a short-lived one.
        backoff = self.first_backoff_s
        while not self._stopping.is_set():
            with self._lock:
                if self._stopping.is_set():
                    return
                self.process = subprocess.Popen(
                    self.command,
                    env=child_env(self.env),
                    preexec_fn=die_with_parent(signal.SIGTERM),
                )
                self.starts += 1
            started = time.monotonic()
            log.info("worker process %s started (start %d)", self.process.pid, self.starts)
            while self.process.poll() is None:
                if self._stopping.wait(self.check_s):
                    return
            if not self.restart():
                return
            if time.monotonic() - started > _HEALTHY_S:
                backoff = self.first_backoff_s
            log.error(
                "worker process %s exited with status %s; restarting it in %.0f s",
                self.process.pid,
                self.process.returncode,
                backoff,
            )
            if self._stopping.wait(backoff):
                return
            backoff = min(2 * backoff, self.max_backoff_s)

    def stop(self, *, timeout_s: float = 15.0) -> None:
        """Stop supervising and end the worker (SIGTERM; SIGKILL after ``timeout_s``)."""
        with self._lock:
            self._stopping.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join()
        if self.process is not None:
            stop_process(self.process, timeout_s=timeout_s)
