"""SQLite's WAL goes back into the database file on the service's own thread, not in the
commit of whichever request crosses SQLite's default of 1000 pages (the upload p99)."""

from __future__ import annotations

import logging
import shutil
import sqlite3
import threading
import time
from contextlib import closing
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import text

from service.app import create_app
from service.core.db import WAL_AUTOCHECKPOINT_PAGES, WalCheckpointer, make_engine
from service.core.settings import Settings

ROW_BYTES = 8192


def _rows_in_database_file(database: Path, tmp_path: Path) -> int:
    """Rows of ``blobs`` in the database file alone: a copy without its -wal beside it
    (-1 for a copy taken while a checkpoint was writing the file: look again)."""
    copy = tmp_path / f"copy-{time.monotonic_ns()}.sqlite3"
    shutil.copyfile(database, copy)
    try:
        with closing(sqlite3.connect(copy)) as connection:
            return int(connection.execute("SELECT count(*) FROM blobs").fetchone()[0])
    except sqlite3.DatabaseError:
        return -1
    finally:
        copy.unlink()


def _checkpoint_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "sqlite-wal-checkpoint"]


def test_the_commits_leave_the_wal_to_the_background_checkpoint(tmp_path: Path) -> None:
    database = tmp_path / "ipp.sqlite3"
    engine = make_engine(f"sqlite:///{database}")
    with engine.begin() as conn:
        conn.execute(text("CREATE TABLE blobs (id INTEGER PRIMARY KEY, data BLOB)"))
    raw = engine.raw_connection()  # outside a transaction: a checkpoint can't run inside one
    try:
        pages = raw.execute("PRAGMA wal_autocheckpoint").fetchone()[0]
        raw.execute("PRAGMA wal_checkpoint(TRUNCATE)")  # the table is in the file
    finally:
        raw.close()
    assert pages == WAL_AUTOCHECKPOINT_PAGES
    # 40 commits of 8 KiB rows: about 1300 pages, past SQLite's default auto-checkpoint.
    for batch in range(40):
        with engine.begin() as conn:
            conn.execute(
                text("INSERT INTO blobs (data) VALUES (:data)"),
                [{"data": bytes([batch]) * ROW_BYTES} for _ in range(16)],
            )
    assert _rows_in_database_file(database, tmp_path) == 0  # no commit checkpointed

    checkpointer = WalCheckpointer.for_url(f"sqlite:///{database}", interval_s=0.02)
    assert checkpointer is not None
    checkpointer.start()
    try:
        deadline = time.monotonic() + 30
        while _rows_in_database_file(database, tmp_path) < 640:
            assert time.monotonic() < deadline, "the WAL never reached the database file"
            time.sleep(0.05)
        # Writers go on beside it, and their rows follow.
        with engine.begin() as conn:
            conn.execute(text("INSERT INTO blobs (data) VALUES (x'00')"))
        while _rows_in_database_file(database, tmp_path) < 641:
            assert time.monotonic() < deadline, "a later commit never reached the file"
            time.sleep(0.05)
    finally:
        checkpointer.stop()
    assert checkpointer.passes >= 2
    assert not _checkpoint_threads()
    engine.dispose()


def test_a_checkpoint_failure_is_logged_once_and_retried_not_fatal(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    missing = tmp_path / "ipp.sqlite3"  # mode=rw: never created as an empty file
    checkpointer = WalCheckpointer(str(missing), interval_s=0.01)
    with caplog.at_level(logging.WARNING, logger="service.core.db"):
        checkpointer.start()
        time.sleep(0.2)
        assert _checkpoint_threads()  # still there, trying
        # The file appears (a restore): the next pass connects and checkpoints.
        sqlite3.connect(missing).close()
        deadline = time.monotonic() + 10
        while checkpointer.passes == 0:
            assert time.monotonic() < deadline, "no checkpoint after the file appeared"
            time.sleep(0.01)
        checkpointer.stop()
    warnings = [r for r in caplog.records if "background WAL checkpoint" in r.getMessage()]
    assert len(warnings) == 1, [r.getMessage() for r in warnings]
    assert not _checkpoint_threads()


def test_only_a_sqlite_file_gets_one() -> None:
    assert WalCheckpointer.for_url("sqlite:////tmp/x.sqlite3", interval_s=0) is None
    assert WalCheckpointer.for_url("sqlite://", interval_s=1) is None
    assert WalCheckpointer.for_url("postgresql+psycopg://u@h/db", interval_s=1) is None
    made = WalCheckpointer.for_url("sqlite:////tmp/x.sqlite3", interval_s=1)
    assert made is not None and made.database == "/tmp/x.sqlite3"


def test_the_service_starts_its_checkpoint_and_ends_it_with_itself(tmp_path: Path) -> None:
    settings = Settings(
        data_dir=tmp_path / "data",
        profile="tiny",
        embedded_worker=False,
        perception="off",
        sqlite_checkpoint_interval_s=0.02,
    )
    with TestClient(create_app(settings)) as client:
        assert client.get("/health").status_code == 200
        assert len(_checkpoint_threads()) == 1
    assert not _checkpoint_threads()


def test_a_start_up_that_fails_after_it_leaves_no_checkpoint_thread(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from service.runtime import Runtime

    def refuse(_runtime: Runtime) -> None:
        raise RuntimeError("the perception pipeline could not start")

    monkeypatch.setattr(Runtime, "start_pipeline", refuse)
    settings = Settings(data_dir=tmp_path / "data", profile="tiny", embedded_worker=False)
    with pytest.raises(RuntimeError, match="could not start"), TestClient(create_app(settings)):
        pass
    assert not _checkpoint_threads()
