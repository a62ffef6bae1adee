"""The databases the tests run on: a migrated SQLite file always, and PostgreSQL when
``IPP_TEST_DATABASE_URL`` is set (``.ci/run`` sets it), one database per pytest-xdist worker.
``BACKENDS`` parametrizes a fixture or a test over both."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from service.core.db import make_engine


def _worker_database(url: str) -> str:
    """The PostgreSQL database of this pytest-xdist worker: ``<name>_<worker>`` on the same
    server, created on first use, so no worker drops the schema another one is using."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if not url or not worker:
        return url
    base = make_url(url)
    name = f"{base.database}_{worker}"
    admin = create_engine(base, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        found = conn.execute(text("SELECT 1 FROM pg_database WHERE datname = :n"), {"n": name})
        if found.first() is None:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    return base.set(database=name).render_as_string(hide_password=False)


POSTGRES_URL = _worker_database(os.environ.get("IPP_TEST_DATABASE_URL", ""))
if POSTGRES_URL:  # tests and the processes they start read the variable too
    os.environ["IPP_TEST_DATABASE_URL"] = POSTGRES_URL
# Without a server the PostgreSQL runs are reported as skipped, not silently left out.
BACKENDS = [
    "sqlite",
    pytest.param(
        "postgres",
        marks=pytest.mark.skipif(not POSTGRES_URL, reason="IPP_TEST_DATABASE_URL is unset"),
    ),
]


def reset_postgres(url: str) -> None:
    """Drop everything in the test database's public schema."""
    engine = make_engine(url)
    with engine.begin() as conn:
        conn.execute(text("DROP SCHEMA public CASCADE"))
        conn.execute(text("CREATE SCHEMA public"))
    engine.dispose()


def fresh_database_url(backend: str, directory: Path) -> str:
    if backend == "sqlite":
        return f"sqlite:///{directory / 'test.sqlite3'}"
    reset_postgres(POSTGRES_URL)
    return POSTGRES_URL
