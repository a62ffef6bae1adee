"""Shared fixtures.

Databases: every test that asks for ``db_sessions`` runs on a migrated SQLite file, and
also on PostgreSQL when ``IPP_TEST_DATABASE_URL`` is set (``.ci/run`` sets it; the URLs come
from ``tests/support/databases.py``). Each test's work happens inside an outer transaction
that is rolled back afterwards; the code under test commits to a SAVEPOINT
(``join_transaction_mode="create_savepoint"``).

Workers: the suite runs under pytest-xdist (``-n auto``, at most four workers); each worker has
a PostgreSQL database of its own and its share of the cores for torch.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from fastapi.testclient import TestClient
from sqlalchemy import Connection, Engine
from sqlalchemy.orm import Session, sessionmaker

from service.app import create_app
from service.core import queue
from service.core.auth import Role, create_token
from service.core.db import make_engine, unit_of_work
from service.core.migrate import upgrade
from service.core.settings import Settings
from service.jobs.run import run_job
from tests.support.api import TINY_ENV
from tests.support.databases import BACKENDS, fresh_database_url


def _share_the_cores() -> None:
    """Under pytest-xdist, each worker (and every process it starts) gets its share of the
    cores for torch's threads: workers x threads = cores, not cores squared."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
    if workers > 1:
        threads = max(1, (os.cpu_count() or 1) // workers)
        os.environ["OMP_NUM_THREADS"] = str(threads)
        torch.set_num_threads(threads)


_share_the_cores()


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: one worker per core, at most four (each worker, with the servers and jobs
    it starts, holds about a GiB)."""
    return max(1, min(4, os.cpu_count() or 1))


@pytest.fixture(scope="session", params=BACKENDS)
def db_engine(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Engine]:
    url = fresh_database_url(request.param, tmp_path_factory.mktemp(f"db-{request.param}"))
    upgrade(url)
    engine = make_engine(url)
    yield engine
    engine.dispose()


@pytest.fixture
def db_connection(db_engine: Engine) -> Iterator[Connection]:
    connection = db_engine.connect()
    outer = connection.begin()
    yield connection
    outer.rollback()
    connection.close()


@pytest.fixture
def db_sessions(db_connection: Connection) -> sessionmaker[Session]:
    return sessionmaker(
        bind=db_connection, join_transaction_mode="create_savepoint", expire_on_commit=False
    )


@pytest.fixture
def db_session(db_sessions: sessionmaker[Session]) -> Iterator[Session]:
    with db_sessions() as session:
        yield session


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    # One shared connection per test can't serve the perception threads beside the requests:
    # these tests fuse inline; the pipeline's tests run on their own SQLite files.
    return Settings(
        data_dir=tmp_path / "data", profile="tiny", embedded_worker=False, perception="inline"
    )


@pytest.fixture
def client(settings: Settings, db_sessions: sessionmaker[Session]) -> Iterator[TestClient]:
    app = create_app(settings, sessions=db_sessions)
    with TestClient(app, raise_server_exceptions=False) as test_client:
        yield test_client


@pytest.fixture
def run_jobs(settings: Settings, db_sessions: sessionmaker[Session]) -> Callable[..., list[int]]:
    """Run the queued jobs of ``kinds`` (default: completions) here, one by one, as a worker's
    job process runs them (``service.jobs.run.run_job``) but on the test's sessions; returns
    the ids it ran. What a test with no worker beside its TestClient does after POST
    .../complete."""

    def run(kinds: tuple[str, ...] = ("complete",)) -> list[int]:
        ran: list[int] = []
        while True:
            with unit_of_work(db_sessions) as session:
                job = queue.claim(session, worker="test-worker", kinds=kinds)
                job_id = None if job is None else job.id
            if job_id is None:
                return ran
            run_job(settings, job_id, "test-worker", sessions=db_sessions)
            ran.append(job_id)

    return run


@pytest.fixture
def complete(client: TestClient, run_jobs: Callable[..., list[int]]) -> Callable[..., Any]:
    """``complete(mission_id, headers)``: POST the mission's completion (202), run its job,
    and return the mission after it."""

    def run(mission_id: int, headers: dict[str, str]) -> Any:
        response = client.post(f"/missions/{mission_id}/complete", headers=headers)
        assert response.status_code == 202, response.text
        run_jobs()
        mission = client.get(f"/missions/{mission_id}", headers=headers)
        assert mission.status_code == 200, mission.text
        return mission.json()

    return run


@pytest.fixture
def make_token(db_sessions: sessionmaker[Session]) -> Callable[[str], str]:
    counter = iter(range(1_000_000))

    def make(role: str) -> str:
        with db_sessions() as session:
            _principal, token = create_token(
                session=session, role=Role(role), name=f"{role}-{next(counter)}"
            )
            session.commit()
        return token

    return make


@pytest.fixture
def operator(make_token: Callable[[str], str]) -> dict[str, str]:
    return {"Authorization": f"Bearer {make_token('operator')}"}


@pytest.fixture
def vehicle(make_token: Callable[[str], str]) -> dict[str, str]:
    return {"Authorization": f"Bearer {make_token('vehicle')}"}


@pytest.fixture
def annotator(make_token: Callable[[str], str]) -> dict[str, str]:
    return {"Authorization": f"Bearer {make_token('annotator')}"}



@pytest.fixture
def env_id(client: TestClient, operator: dict[str, str]) -> int:
    """An area (``TINY_ENV``) made by the operator through the API."""
    response = client.post("/environments", json=TINY_ENV, headers=operator)
    assert response.status_code == 201, response.text
    return int(response.json()["id"])
