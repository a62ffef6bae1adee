"""The migrations are the only way the schema is made: test them like code."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text

from service.core.db import make_engine
from service.core.migrate import downgrade, upgrade
from service.core.models import Base
from tests.support.databases import BACKENDS, POSTGRES_URL, fresh_database_url


@pytest.fixture(params=BACKENDS)
def empty_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    return fresh_database_url(request.param, tmp_path)


def test_upgrade_head_makes_exactly_the_models_schema(empty_url: str) -> None:
    upgrade(empty_url)
    engine = make_engine(empty_url)
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    engine.dispose()
    assert diff == []


def test_downgrade_to_base_and_up_again(empty_url: str) -> None:
    upgrade(empty_url)
    downgrade(empty_url, "base")
    engine = make_engine(empty_url)
    tables = set(inspect(engine).get_table_names()) - {"alembic_version"}
    engine.dispose()
    assert tables == set()
    upgrade(empty_url)
    engine = make_engine(empty_url)
    assert {t.name for t in Base.metadata.sorted_tables} <= set(inspect(engine).get_table_names())
    engine.dispose()


def test_sqlite_runs_in_wal_with_foreign_keys(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'x.sqlite3'}", busy_timeout_ms=1234)
    with engine.connect() as conn:
        assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert conn.execute(text("PRAGMA foreign_keys")).scalar() == 1
        assert conn.execute(text("PRAGMA busy_timeout")).scalar() == 1234
    engine.dispose()


@pytest.mark.skipif(not POSTGRES_URL, reason="IPP_TEST_DATABASE_URL is unset")
def test_postgres_is_really_used() -> None:
    """The server behind IPP_TEST_DATABASE_URL answers as PostgreSQL, and the migrated
    schema there is the models' (asked of the server, not of the variable)."""
    url = fresh_database_url("postgres", Path("unused"))
    upgrade(url)
    engine = make_engine(url)
    with engine.connect() as conn:
        version = conn.execute(text("SELECT version()")).scalar_one()
        tables = set(inspect(conn).get_table_names())
    engine.dispose()
    assert str(version).startswith("PostgreSQL")
    assert {t.name for t in Base.metadata.sorted_tables} <= tables


def test_postgres_runs_are_counted_when_skipped() -> None:
    postgres = [p for p in BACKENDS if getattr(p, "values", None) == ("postgres",)]
    assert len(postgres) == 1
    skips = [m for m in postgres[0].marks if m.name == "skipif"]  # type: ignore[union-attr]
    assert skips and skips[0].args == (not POSTGRES_URL,)
