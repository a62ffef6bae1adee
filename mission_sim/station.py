"""A ground station as a child process: ``ipp`` commands and ``ipp serve`` on a free
loopback port, for the demo and study runners. Only the CLI and REST are used, as an
operator would; the simulator imports nothing of the service."""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager, suppress
from pathlib import Path

import httpx

# `ipp serve` stops (and stops its worker and jobs) when the process named here is gone.
PARENT_PID_ENV = "IPP_PARENT_PID"
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Linux: SIGTERM to the child when this process dies (the pid watch covers the rest)."""
    if sys.platform.startswith("linux"):
        with suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)


class StationError(RuntimeError):
    """The service or one of its commands failed; the message says where to look."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ipp_executable() -> str:
    """The ``ipp`` beside this interpreter (the same environment), else the one on PATH."""
    beside = Path(sys.executable).parent / "ipp"
    if beside.exists():
        return str(beside)
    found = shutil.which("ipp")
    if found is None:
        raise StationError("the `ipp` command is not installed in this environment")
    return found


def ipp(args: list[str], env: Mapping[str, str], *, timeout_s: float = 600.0) -> str:
    """Run one ``ipp`` command with these IPP_* variables; its stdout, or a clear error."""
    done = subprocess.run(
        [ipp_executable(), *args],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )
    if done.returncode != 0:
        raise StationError(
            f"`ipp {' '.join(args)}` exited with {done.returncode}: "
            f"{(done.stderr or done.stdout).strip()[-2000:]}"
        )
    return done.stdout


def wait_for_health(
    url: str, proc: subprocess.Popen[bytes], log: Path, *, timeout_s: float = 120.0
) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            raise StationError(f"the service exited with {proc.returncode}; see {log}")
        try:
            if httpx.get(f"{url}/health", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            raise StationError(
                f"the service did not answer /health within {timeout_s} s; see {log}"
            )
        time.sleep(0.2)


@contextmanager
def running_service(
    env: Mapping[str, str], log: Path, *, host: str = "127.0.0.1", port: int | None = None
) -> Iterator[str]:
    """``ipp serve`` (with its embedded worker) on loopback; yields its URL once /health
    answers and stops it cleanly (uvicorn first, then its worker) on exit."""
    port = port or free_port()
    url = f"http://{host}:{port}"
    with log.open("w") as out:
        # A process group of its own (the service, its worker and the worker's job process),
        # so that whatever is left once the service has stopped can be ended as one.
        proc = subprocess.Popen(
            [ipp_executable(), "serve"],
            env={
                **os.environ,
                **env,
                "IPP_HOST": host,
                "IPP_PORT": str(port),
                PARENT_PID_ENV: str(os.getpid()),
            },
            preexec_fn=_die_with_parent,  # no server outlives the demo or study
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: the worker goes down with it
        )
        try:
            wait_for_health(url, proc, log)
            yield url
        finally:
            stop_group(proc)


def stop_group(proc: subprocess.Popen[bytes], *, timeout_s: float = 60.0) -> None:
    """SIGTERM to the child's whole process group (the server and the worker it started:
    uvicorn re-raises SIGTERM after its shutdown, so ``ipp serve`` may not live to stop its
    worker), then SIGKILL to whatever is left after ``timeout_s``."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=timeout_s)
    while time.monotonic() < deadline:
        try:
            os.killpg(proc.pid, 0)  # anyone of the group still there?
        except ProcessLookupError:
            return
        time.sleep(0.2)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
