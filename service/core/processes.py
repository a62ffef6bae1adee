"""Child processes that end with their parent: ``ipp serve`` → its worker → each job's process.

Two guards, because either alone has a gap. On Linux the child asks the kernel for a signal
when its parent dies (``prctl(PR_SET_PDEATHSIG)`` in ``preexec_fn``, before exec). Everywhere,
the parent passes its pid in ``IPP_PARENT_PID`` and the child watches ``os.getppid()``: an
orphan is re-parented (to init or a subreaper), so a changed parent pid means the parent is
gone — this also covers a parent that died before the child's ``prctl`` ran.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

PARENT_PID_ENV = "IPP_PARENT_PID"
_PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int = signal.SIGTERM) -> Callable[[], None] | None:
    """A ``preexec_fn`` that makes the child receive ``sig`` when its parent dies (Linux);
    None elsewhere (the parent-pid watchdog covers those)."""
    if not sys.platform.startswith("linux"):
        return None

    def preexec() -> None:  # pragma: no cover - runs in the child between fork and exec
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        except (OSError, AttributeError):
            pass

    return preexec


def child_env(env: dict[str, str]) -> dict[str, str]:
    """``env`` plus this process's pid as the child's expected parent."""
    return {**env, PARENT_PID_ENV: str(os.getpid())}


def watch_parent(on_orphan: Callable[[], None], *, interval_s: float = 0.5) -> bool:
    """When ``IPP_PARENT_PID`` names our parent, call ``on_orphan`` (once, from a daemon
    thread) as soon as that parent is gone. Returns whether a watch was started."""
    value = os.environ.get(PARENT_PID_ENV, "")
    if not value.isdigit():
        return False
    parent = int(value)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(interval_s)
        log.warning("parent process %s is gone; stopping", parent)
        on_orphan()

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()
    return True


def stop_process(proc: subprocess.Popen[bytes], *, timeout_s: float = 10.0) -> int:
    """SIGTERM, then SIGKILL after ``timeout_s``; returns the exit status."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3
_TRIM_THRESHOLD = 2**31 - 1  # mallopt takes an int: in effect, never
_MMAP_THRESHOLD = 32 * 2**20  # glibc's largest (HEAP_MAX_SIZE / 2 on 64-bit)


def keep_freed_memory() -> bool:
    """Ask glibc's malloc to keep the memory a process frees instead of handing it back to the
    kernel, for a job's process, which lives for one fit or evaluation. By default glibc trims
    the heap's free top above twice its (dynamic) mmap threshold, so each training step's
    activations, freed after the backward pass, came back as fresh zeroed pages at the next
    forward: millions of page faults and seconds of system time in a fit of under a minute,
    where this leaves almost none (benchmarks/lightning_overhead.py). The process keeps
    its high-water mark until it ends. True where glibc took both settings; False elsewhere."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # a C library without mallopt (musl's returns 0)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    trim = mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD)
    mmap = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)
    return bool(trim and mmap)
