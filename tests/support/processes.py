"""Processes seen through Linux's /proc: a process's parent, and the job process one worker
runs. Tests kill only processes they started: another test (an xdist worker beside this
one) or a study on the same machine runs job processes with the same job ids."""

from __future__ import annotations

from pathlib import Path


def _stat(pid: int) -> list[str]:
    """The fields of ``/proc/PID/stat`` after the command's name (state first)."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def parent_of(pid: int) -> int:
    return int(_stat(pid)[1])


def job_process(job_id: int, worker_pid: int) -> int:
    """The pid of the process in which the worker ``worker_pid`` runs job ``job_id``: its
    child ``python -m service.jobs.run JOB_ID ...``, or, where the job went to the spare
    process (``service.jobs.run --wait``, told its id on stdin), the worker's oldest spare:
    the next one starts after the job does."""
    runs: list[tuple[bool, int, int]] = []  # (not named by id, start time, pid)
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            args = (entry / "cmdline").read_bytes().split(b"\0")
            fields = _stat(int(entry.name))
        except OSError:  # gone, or not ours to read
            continue
        if b"service.jobs.run" in args and int(fields[1]) == worker_pid and fields[0] != "Z":
            runs.append((str(job_id).encode() not in args, int(fields[19]), int(entry.name)))
    if not runs:
        raise AssertionError(f"worker {worker_pid} runs no process for job {job_id}")
    return min(runs)[2]
