"""Past one machine: the service and two `ipp worker` processes on one database (the real
PostgreSQL server that .ci/run starts, and a SQLite file): both claim jobs, none runs twice."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from sqlalchemy import select

from mission_sim.station import free_port, wait_for_health
from service.core import queue
from service.core.db import make_engine, make_sessionmaker, unit_of_work
from service.core.migrate import upgrade
from service.core.models import Job
from service.core.settings import Settings
from tests.support.databases import BACKENDS, fresh_database_url
from tests.support.seed import seed_labelled_area
from tests.support.servers import spawn_serve


@pytest.mark.slow
@pytest.mark.parametrize("backend", BACKENDS)
def test_two_workers_share_the_queue(backend: str, tmp_path: Path) -> None:
    url = fresh_database_url(backend, tmp_path)
    upgrade(url)
    settings = Settings(data_dir=tmp_path / "data", database_url=url, profile="tiny",
                        job_poll_s=0.2, job_heartbeat_s=0.5, cache_dir=tmp_path / "cache")
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    with unit_of_work(sessions) as session:
        seeded = seed_labelled_area(session, frames=2, queries=20)
        jobs = [queue.enqueue(session, kind="rebuild_maps", environment_id=seeded.env_id,
                              mission_id=seeded.mission_id).id for _ in range(4)]
    env = {**os.environ, **settings.as_env()}
    port = free_port()
    log = tmp_path / "service.log"
    service = spawn_serve(settings, port, log=log)
    workers = [subprocess.Popen([sys.executable, "-m", "service.cli", "worker",
                                 "--idle-exit", "4"], env=env) for _ in range(2)]
    try:
        for worker in workers:
            assert worker.wait(timeout=300) == 0
        # the service must answer: a server that never came up fails here, naming its log
        wait_for_health(f"http://127.0.0.1:{port}", service, log, timeout_s=30)
    finally:
        for proc in (*workers, service):
            proc.terminate()
            proc.wait(timeout=30)
    with sessions() as session:
        done = session.scalars(select(Job).where(Job.id.in_(jobs))).all()
    engine.dispose()
    assert [j.status for j in done] == ["succeeded"] * 4
    assert all(j.attempts == 1 for j in done)  # claimed once, run once
    assert len({j.worker for j in done}) == 2  # both workers took part
