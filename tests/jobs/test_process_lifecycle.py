"""Processes end with their parent and the embedded worker is supervised, on real processes:
``ipp serve`` → its worker → a job's training process. SIGTERM, SIGINT or ``kill -9`` of the
server leave nothing running within seconds (the job goes back to the queue); a killed
worker is restarted; a worker whose database is locked for a while survives; ``ipp demo``
leaves no process behind.

Processes are found by a marker in their environment (inherited by every descendant), so an
orphan re-parented to init is found too. /proc only (Linux); psutil is not needed.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from sqlalchemy import delete, update
from sqlalchemy.orm import Session, sessionmaker

from mission_sim.station import free_port
from service.core import queue
from service.core.db import engine_from_settings, make_sessionmaker, unit_of_work
from service.core.migrate import upgrade
from service.core.models import Job, LabelTask, Mission
from service.core.settings import Settings
from service.missions import lifecycle as mission_lifecycle
from tests.support.processes import parent_of
from tests.support.seed import seed_labelled_area
from tests.support.servers import spawn_serve

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="needs Linux /proc"),
]

MARK = "IPP_TEST_PROCESS_MARK"


def marked(mark: str) -> list[int]:
    """Live (not zombie) processes whose environment carries ``MARK=mark``."""
    needle = f"{MARK}={mark}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if needle not in (entry / "environ").read_bytes().split(b"\0"):
                continue
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:  # gone, or not ours to read
            continue
        if state != "Z":
            found.append(int(entry.name))
    return sorted(found)


def describe(pids: list[int]) -> str:
    out = []
    for pid in pids:
        try:
            args = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            out.append(f"{pid} (parent {parent_of(pid)}): {args[:150]}")
        except OSError:
            out.append(f"{pid} (gone)")
    return "; ".join(out)


def wait_for(condition: Callable[[], bool], timeout: float, what: str | Callable[[], str]) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.1)
    message = what() if callable(what) else what
    raise AssertionError(f"{message} (after {timeout} s)")


@pytest.fixture
def mark() -> Iterator[str]:
    value = uuid.uuid4().hex
    yield value
    for pid in marked(value):  # never leave a process behind, even when a test failed
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.fixture
def long_settings(tmp_path: Path) -> Settings:
    """Tiny, but training runs until stopped (so a job process is there to be orphaned)."""
    profile = tmp_path / "long.json"
    profile.write_text(json.dumps({"max_epochs": 100_000, "min_epochs": 100_000,
                                   "patience": 100_000}))
    settings = Settings(data_dir=tmp_path / "data", profile="tiny", profile_file=profile,
                        job_heartbeat_s=0.5, job_poll_s=0.2, job_stale_after_s=60.0,
                        cache_dir=tmp_path / "cache")
    settings.data_dir.mkdir(parents=True)
    upgrade(settings.effective_database_url)
    return settings


@pytest.fixture
def sessions(long_settings: Settings) -> Iterator[sessionmaker[Session]]:
    engine = engine_from_settings(long_settings)
    yield make_sessionmaker(engine)
    engine.dispose()


def queue_training(sessions: sessionmaker[Session]) -> int:
    with unit_of_work(sessions) as session:
        seeded = seed_labelled_area(session, frames=2, queries=50)
        return queue.enqueue_training(session, environment_id=seeded.env_id,
                                      mission_id=seeded.mission_id).id


def job_of(sessions: sessionmaker[Session], job_id: int) -> Job:
    with sessions() as session:
        job = session.get(Job, job_id)
        assert job is not None
        return job


def fitting(sessions: sessionmaker[Session], job_id: int) -> bool:
    job = job_of(sessions, job_id)
    return job.status == "running" and job.progress.get("stage") == "fitting"


def start_serve(settings: Settings, mark: str, port: int,
                group: bool = False) -> subprocess.Popen[bytes]:
    return spawn_serve(settings, port, worker=True, env={MARK: mark}, new_session=group)


@pytest.mark.parametrize("how", ["SIGTERM", "SIGINT", "SIGKILL", "Ctrl-C"])
def test_serve_worker_and_job_end_with_the_server(
    how: str, long_settings: Settings, sessions: sessionmaker[Session], mark: str
) -> None:
    job_id = queue_training(sessions)
    serve = start_serve(long_settings, mark, free_port(), group=how == "Ctrl-C")
    try:
        wait_for(lambda: fitting(sessions, job_id), 120, "the job never started fitting")
        wait_for(lambda: len(marked(mark)) >= 3, 10, "no server, worker and job process")
        if how == "Ctrl-C":  # a terminal's SIGINT reaches the whole process group
            os.killpg(serve.pid, signal.SIGINT)
        else:
            os.kill(serve.pid, getattr(signal, how))
        serve.wait(timeout=30)
        wait_for(lambda: not marked(mark), 10, lambda: f"left after {how}: {describe(marked(mark))}")
    finally:
        if serve.poll() is None:
            serve.kill()
            serve.wait()
    job = job_of(sessions, job_id)  # given back by the stopping worker, to be run again
    assert job.status == "queued" and job.worker is None, (job.status, job.error)
    assert job.attempts == 1


def test_a_killed_worker_is_restarted_by_serve_and_completions_run_beside_its_training(
    long_settings: Settings, sessions: sessionmaker[Session], mark: str
) -> None:
    port = free_port()
    serve = start_serve(long_settings, mark, port)
    try:
        def children() -> dict[int, str]:
            return {p: describe([p]) for p in marked(mark)
                    if p != serve.pid and parent_of(p) == serve.pid}

        def workers() -> list[int]:  # the worker of every kind (the other runs completions)
            return [p for p, args in children().items() if "--kinds" not in args]

        wait_for(lambda: any("--kinds complete" in a for a in children().values()), 60,
                 "serve started no completion worker")

        seen: list[int] = []

        def one_worker() -> bool:
            seen[:] = workers()  # the pid checked is the pid killed: one look, not two
            return len(seen) == 1

        wait_for(one_worker, 60, "serve started no worker")
        (first,) = seen
        os.kill(first, signal.SIGKILL)
        wait_for(lambda: workers() not in ([], [first]), 30, "the worker was not restarted")
        # The new worker really works: it takes a job.
        job_id = queue_training(sessions)
        wait_for(lambda: fitting(sessions, job_id), 120, "the restarted worker ran nothing")
        # While it trains (for ever), another area's mission is completed: the completion
        # worker makes its tasks at once instead of queueing them behind the training.
        with unit_of_work(sessions) as session:
            flown = seed_labelled_area(session, frames=2, queries=0, status="flying",
                                       name="flown meanwhile")
            session.execute(delete(LabelTask).where(LabelTask.mission_id == flown.mission_id))
            mission = session.get_one(Mission, flown.mission_id, with_for_update=True)
            completion = mission_lifecycle.start_completion(session, mission).id
        wait_for(lambda: job_of(sessions, completion).status == "succeeded", 120,
                 lambda: f"the completion waited: {job_of(sessions, completion).status}")
        assert fitting(sessions, job_id)
        with sessions() as session:
            # past completing (with no queries its tasks are done at once: 'training')
            assert session.get_one(Mission, flown.mission_id).status in ("labelling", "training")
        wait_for(lambda: httpx.get(f"http://127.0.0.1:{port}/health").status_code == 200, 30,
                 "the server stopped answering")
        serve.terminate()
        serve.wait(timeout=30)
        wait_for(lambda: not marked(mark), 10, lambda: f"left: {describe(marked(mark))}")
    finally:
        if serve.poll() is None:
            serve.kill()
            serve.wait()


def test_a_worker_survives_a_locked_database(
    long_settings: Settings, sessions: sessionmaker[Session], mark: str
) -> None:
    """Busy timeout 0.2 s, the write lock held for 3 s before the worker's first claim and
    again for 3 s while its job fits: the worker rides both out (its heartbeat, its claim
    and the job's progress retry) and then still obeys a cancellation."""
    job_id = queue_training(sessions)
    settings = long_settings.model_copy(update={"sqlite_busy_timeout_ms": 200})
    database = str(settings.data_dir / "ipp.sqlite3")

    def hold_write_lock(seconds: float) -> None:
        connection = sqlite3.connect(database, isolation_level=None)
        connection.execute("BEGIN IMMEDIATE")
        time.sleep(seconds)
        connection.execute("ROLLBACK")
        connection.close()

    command = [sys.executable, "-m", "service.cli", "worker", "--max-jobs", "1"]
    lock = sqlite3.connect(database, isolation_level=None)
    lock.execute("BEGIN IMMEDIATE")
    worker = subprocess.Popen(command, env={**os.environ, **settings.as_env(), MARK: mark})
    try:
        time.sleep(3.0)  # the worker starts and meets the lock on its first claim
        assert worker.poll() is None, "the worker died of a locked database"
        lock.execute("ROLLBACK")
        lock.close()
        wait_for(lambda: fitting(sessions, job_id), 120, "the job never started fitting")
        hold_write_lock(3.0)  # heartbeats and epoch progress meet the lock
        assert worker.poll() is None, "the worker died of a locked database"
        assert fitting(sessions, job_id), job_of(sessions, job_id).error
        epoch = job_of(sessions, job_id).progress.get("epoch")
        wait_for(lambda: job_of(sessions, job_id).progress.get("epoch") != epoch, 60,
                 "progress stopped after the lock")
        with unit_of_work(sessions) as session:
            session.execute(update(Job).where(Job.id == job_id).values(cancel_requested=True))
        assert worker.wait(timeout=60) == 0
    finally:
        if worker.poll() is None:
            worker.kill()
            worker.wait()
    job = job_of(sessions, job_id)
    assert (job.status, job.attempts) == ("cancelled", 1), job.error


def test_demo_leaves_no_process_behind(tmp_path: Path, mark: str) -> None:
    demo = subprocess.run(
        [sys.executable, "-m", "service.cli", "demo", "--profile", "tiny", "--missions", "1",
         "--out", str(tmp_path / "demo")],
        env={**os.environ, MARK: mark, "IPP_CACHE_DIR": str(tmp_path / "cache")},
        capture_output=True,
        timeout=900,
        check=False,
    )
    assert demo.returncode == 0, demo.stdout[-3000:] + demo.stderr[-3000:]
    wait_for(lambda: not marked(mark), 10, lambda: f"left after the demo: {describe(marked(mark))}")


def test_killing_the_demo_ends_its_server_and_worker(tmp_path: Path, mark: str) -> None:
    demo = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "demo", "--profile", "tiny", "--missions", "1",
         "--out", str(tmp_path / "demo")],
        env={**os.environ, MARK: mark, "IPP_CACHE_DIR": str(tmp_path / "cache")},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        # Wait until the demo's server and its worker are up (demo, serve, worker at least).
        wait_for(lambda: len(marked(mark)) >= 3, 180, "the demo never started its service")
        os.kill(demo.pid, signal.SIGKILL)
        demo.wait(timeout=10)
        wait_for(lambda: not marked(mark), 15, lambda: f"left: {describe(marked(mark))}")
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
