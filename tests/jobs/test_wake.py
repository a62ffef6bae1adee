"""A queued job wakes an idle worker at once (LISTEN/NOTIFY on PostgreSQL, a FIFO beside a
SQLite file) instead of waiting for its next poll, and runs in the spare process the worker
started ahead with its imports made."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import select

from service.core import queue
from service.core.db import make_engine, make_sessionmaker, unit_of_work
from service.core.migrate import upgrade
from service.core.models import Job
from service.core.settings import Settings
from service.core.wake import Waker, fifo_path, poke_fifo
from tests.support.databases import BACKENDS, fresh_database_url
from tests.support.seed import seed_labelled_area


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_committed_job_wakes_a_waiting_worker_and_a_rolled_back_one_does_not(
    backend: str, tmp_path: Path
) -> None:
    url = fresh_database_url(backend, tmp_path)
    upgrade(url)
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    waker = Waker(engine)
    try:
        assert waker.wait(0.0) is False  # opens its channel; nothing queued yet
        with unit_of_work(sessions) as session:
            seeded = seed_labelled_area(session, frames=1, queries=5)
        with sessions() as session:  # queued, then rolled back: nobody is woken
            queue.enqueue(session, kind="rebuild_maps", environment_id=seeded.env_id)
            session.rollback()
        assert waker.wait(0.3) is False
        with unit_of_work(sessions) as session:
            queue.enqueue(session, kind="rebuild_maps", environment_id=seeded.env_id)
            queue.enqueue(session, kind="rebuild_maps", environment_id=seeded.env_id)
        started = time.monotonic()
        assert waker.wait(10.0) is True
        assert time.monotonic() - started < 2.0
        assert waker.wait(0.2) is False  # both jobs' wakes were taken at once
    finally:
        waker.close()
        engine.dispose()


def test_the_fifo_is_only_poked_while_a_worker_listens(tmp_path: Path) -> None:
    database = str(tmp_path / "ipp.db")
    path = fifo_path(database)
    assert path == tmp_path / "ipp.db-wake"
    assert fifo_path(":memory:") is None
    assert poke_fifo(path) is False  # no worker ever made it
    engine = make_engine(f"sqlite:///{database}")
    waker = Waker(engine)
    waker.wait(0.0)
    assert poke_fifo(path) is True
    assert waker.wait(1.0) is True
    waker.close()
    engine.dispose()
    assert poke_fifo(path) is False  # nobody reads it any more: the write does not block


def _children(pid: int) -> dict[int, str]:
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            found[int(entry.name)] = cmdline
    return found


def _spare_of(worker: subprocess.Popen[bytes], timeout_s: float, other_than: int = 0) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        spares = [p for p, cmd in _children(worker.pid).items()
                  if "--wait" in cmd and p != other_than]
        if spares:
            return spares[0]
        time.sleep(0.1)
    raise AssertionError(f"worker {worker.pid} started no spare job process")


@pytest.mark.slow
@pytest.mark.parametrize("backend", BACKENDS)
def test_an_idle_worker_starts_a_queued_job_at_once_in_its_spare_process(
    backend: str, tmp_path: Path
) -> None:
    url = fresh_database_url(backend, tmp_path)
    upgrade(url)
    # A poll every 60 s: the job can only start in time if its wake reaches the worker.
    settings = Settings(data_dir=tmp_path / "data", database_url=url, profile="tiny",
                        job_poll_s=60, job_heartbeat_s=0.5, cache_dir=tmp_path / "cache")
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    with unit_of_work(sessions) as session:
        seeded = seed_labelled_area(session, frames=2, queries=20)
    log = tmp_path / "worker.log"
    with log.open("wb") as out:
        worker = subprocess.Popen([sys.executable, "-m", "service.cli", "worker"],
                                  env={**os.environ, **settings.as_env()}, stderr=out)
    try:
        spare = _spare_of(worker, timeout_s=60)
        time.sleep(1.0)  # the worker is past its first claim and waiting
        with unit_of_work(sessions) as session:
            job_id = queue.enqueue(session, kind="rebuild_maps", environment_id=seeded.env_id,
                                   mission_id=seeded.mission_id).id
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            with sessions() as session:
                job = session.get(Job, job_id)
                assert job is not None
                if job.status in ("succeeded", "failed"):
                    break
            time.sleep(0.2)
        assert job.status == "succeeded", job.error
        assert job.started_at is not None and job.created_at is not None
        assert (job.started_at - job.created_at).total_seconds() < 3.0
        assert f"runs job {job_id} in its spare process {spare}" in log.read_text()
        # once the spare has exited, the idle worker starts the next one
        next_spare = _spare_of(worker, timeout_s=60, other_than=spare)
        with sessions() as session:
            assert session.scalars(select(Job.status)).all() == ["succeeded"]
    finally:
        worker.terminate()
        assert worker.wait(timeout=30) == 0
        engine.dispose()
    assert not Path(f"/proc/{next_spare}").exists()  # it ended with its worker
