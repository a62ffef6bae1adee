"""Engine and session factory. SQLite gets WAL, foreign keys, a busy timeout and real
transactions (``BEGIN IMMEDIATE``, so two writers queue on the busy timeout instead of
failing on a lock upgrade); PostgreSQL is used as it comes.

On SQLite every ``BEGIN IMMEDIATE`` transaction holds the one write lock until it ends, reads
included; :func:`read_only` gives a session for long reads that takes none (a deferred
transaction: a WAL snapshot, which never blocks the writer)."""

from __future__ import annotations

import logging
import random
import sqlite3
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import Engine, create_engine, event, exc
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from service.core.settings import Settings

log = logging.getLogger(__name__)
T = TypeVar("T")
READ_ONLY = "ipp_read_only"


def is_sqlite(url: str) -> bool:
    return make_url(url).get_backend_name() == "sqlite"


_HOLDS_WRITER = "ipp_holds_writer"

# Pages (4 KiB) the WAL may grow by before the connection that commits checkpoints it, inside
# its own transaction's time: SQLite's default of 1000 is every dozen 325-KiB frames, the upload
# p99 (46 ms against 20 ms without it, benchmarks/HISTORY.md). The service checkpoints in the
# background (WalCheckpointer) long before this; it stays as the net for processes without one
# (jobs, the CLI) and for a checkpointer that falls behind.
WAL_AUTOCHECKPOINT_PAGES = 10_000


class WriterQueue:
    """A lock that hands itself to the writers in the order they asked (FIFO). A plain
    ``threading.Lock`` lets a thread that releases it and asks again (or one just arriving)
    take it before those already waiting, so under load some writers wait many turns: the
    tail of the request latency."""

    def __init__(self) -> None:
        self._mutex = threading.Lock()
        self._waiting: deque[threading.Lock] = deque()
        self._held = False

    def acquire(self, timeout: float) -> bool:
        with self._mutex:
            if not self._held:
                self._held = True
                return True
            turn = threading.Lock()
            turn.acquire()
            self._waiting.append(turn)
        if turn.acquire(timeout=timeout):
            return True  # release() handed the lock over
        with self._mutex:
            try:
                self._waiting.remove(turn)
            except ValueError:
                return True  # handed over just as the wait timed out: it is ours
            return False

    def release(self) -> None:
        with self._mutex:
            if self._waiting:
                self._waiting.popleft().release()  # still held: now by the oldest waiter
            else:
                self._held = False


def make_engine(url: str, *, busy_timeout_ms: int = 30_000) -> Engine:
    """An engine for ``url``; for a SQLite file, its folder is created."""
    if not is_sqlite(url):
        return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=20)
    database = make_url(url).database
    if database and database != ":memory:":
        Path(database).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(
        url,
        connect_args={"check_same_thread": False, "timeout": busy_timeout_ms / 1000},
        pool_size=20,
        max_overflow=20,
    )

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        # Take transaction control away from pysqlite so SAVEPOINTs and BEGIN work as written.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.execute(f"PRAGMA wal_autocheckpoint={WAL_AUTOCHECKPOINT_PAGES}")
        cursor.close()

    # One writer at a time inside this process, queued in arrival order rather than on SQLite's
    # busy handler: that one polls with growing sleeps (up to 100 ms), so with a dozen writers
    # some wait seconds while others go through (the labelling API's p99). Other processes
    # (the worker) still meet the busy timeout.
    writer = WriterQueue()
    wait_s = busy_timeout_ms / 1000

    @event.listens_for(engine, "begin")
    def _on_begin(connection: Any) -> None:
        # Readers (read_sessions) begin deferred: in WAL mode they never take the write lock,
        # so a long read (the perception pipeline's frames) doesn't queue the writers.
        if connection.get_execution_options().get(READ_ONLY, False):
            connection.exec_driver_sql("BEGIN")
            return
        if not writer.acquire(timeout=wait_s):
            # What SQLite itself says after its busy timeout, as SQLAlchemy wraps it.
            raise exc.OperationalError(
                "BEGIN IMMEDIATE", None, sqlite3.OperationalError("database is locked")
            )
        connection.info[_HOLDS_WRITER] = True
        try:
            connection.exec_driver_sql("BEGIN IMMEDIATE")
        except BaseException:
            _release(connection)
            raise

    def _release(connection: Any) -> None:
        if connection.info.pop(_HOLDS_WRITER, False):
            writer.release()

    event.listen(engine, "commit", _release)
    event.listen(engine, "rollback", _release)

    return engine


class WalCheckpointer:
    """Copies a SQLite WAL back into its database file on a thread of its own, every
    ``interval_s`` (``PRAGMA wal_checkpoint(PASSIVE)``: as far as the open readers allow,
    waiting for nobody), so no request's commit pays for it. Writers go on meanwhile: in WAL
    mode a checkpoint takes no write lock. Started and stopped with the service; its thread
    is a daemon, so a process that dies without stopping it is not held up by it."""

    def __init__(self, database: str, *, interval_s: float) -> None:
        self.database = database
        self.interval_s = interval_s
        self.passes = 0  # checkpoints run, for tests and logs
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @classmethod
    def for_url(cls, url: str, *, interval_s: float) -> WalCheckpointer | None:
        """One for the SQLite file of ``url``; None for PostgreSQL, an in-memory database or
        ``interval_s`` 0 (then commits checkpoint as SQLite does, every
        ``WAL_AUTOCHECKPOINT_PAGES``)."""
        if not is_sqlite(url) or interval_s <= 0:
            return None
        database = make_url(url).database
        if not database or database == ":memory:":
            return None
        return cls(database, interval_s=interval_s)

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sqlite-wal-checkpoint", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Ends the thread (after the pass under way, if any) and waits for it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def checkpoint(self, connection: sqlite3.Connection) -> tuple[int, int, int]:
        """One passive checkpoint: (busy, frames in the WAL, frames now in the database)."""
        row = connection.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchone()
        self.passes += 1
        return int(row[0]), int(row[1]), int(row[2])

    def _run(self) -> None:
        connection: sqlite3.Connection | None = None
        failure: str | None = None
        try:
            while not self._stop.wait(self.interval_s):
                try:
                    if connection is None:
                        # mode=rw: a database that went away is an error, not a new empty file.
                        uri = f"{Path(self.database).resolve().as_uri()}?mode=rw"
                        connection = sqlite3.connect(uri, uri=True, isolation_level=None)
                    self.checkpoint(connection)
                    failure = None
                except sqlite3.Error as exc:  # the commits' auto-checkpoint is still there
                    if str(exc) != failure:  # once per kind of failure, not every pass
                        log.warning("background WAL checkpoint of %s: %s", self.database, exc)
                    failure = str(exc)
        finally:
            if connection is not None:
                connection.close()


def engine_from_settings(settings: Settings) -> Engine:
    return make_engine(
        settings.effective_database_url, busy_timeout_ms=settings.sqlite_busy_timeout_ms
    )


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(bind=engine, expire_on_commit=False)


def read_sessions(factory: sessionmaker[Session]) -> sessionmaker[Session]:
    """Sessions of ``factory`` for reading only: on SQLite their transactions begin deferred
    (a snapshot, no write lock); a write in them may fail with "database is locked". A factory
    bound to a connection (tests) is returned as is."""
    bind = factory.kw.get("bind")
    if not isinstance(bind, Engine):
        return factory
    return sessionmaker(bind=bind.execution_options(**{READ_ONLY: True}), expire_on_commit=False)


@contextmanager
def unit_of_work(factory: sessionmaker[Session]) -> Iterator[Session]:
    """One transaction: commit on success, roll back on any error."""
    session = factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


@contextmanager
def read_only(factory: sessionmaker[Session]) -> Iterator[Session]:
    """One session of :func:`read_sessions`: a long read (training data, a flight's frames)
    never holds the write lock. It must not write; it is rolled back when the block ends."""
    with read_sessions(factory)() as session:
        yield session


# PostgreSQL's serialization_failure and deadlock_detected: the transaction was rolled back
# whole, and running it again is what the server asks for.
CONFLICT_SQLSTATES = frozenset({"40001", "40P01"})


def is_conflict(exc: BaseException) -> bool:
    """True for a transaction that lost a serialisation conflict or a deadlock."""
    return isinstance(exc, OperationalError) and (
        getattr(exc.orig, "sqlstate", None) in CONFLICT_SQLSTATES
    )


def retry_conflicts(
    factory: sessionmaker[Session], work: Callable[[Session], T], *, attempts: int = 4
) -> T:
    """Run ``work`` in one unit of work, again (a few times, after a short jittered pause)
    when PostgreSQL rolled it back for a deadlock or a serialisation failure: what a request
    does instead of answering 500. ``work`` must be safe to repeat (a failed attempt stored
    nothing). Other errors, and the last conflict, go to the caller."""
    for attempt in range(1, attempts + 1):
        try:
            with unit_of_work(factory) as session:
                return work(session)
        except OperationalError as exc:
            if not is_conflict(exc) or attempt == attempts:
                raise
            log.warning("transaction lost a conflict (%s); retry %d", exc.orig, attempt)
            time.sleep(0.02 * 2**attempt * (1.0 + random.random()))
    raise AssertionError("unreachable")  # pragma: no cover


def retry_transaction(
    factory: sessionmaker[Session],
    work: Callable[[Session], T],
    *,
    what: str,
    attempts: int = 6,
    first_delay_s: float = 0.5,
    max_delay_s: float = 8.0,
) -> T:
    """Run ``work`` in one unit of work; when the database is busy or unreachable
    (``OperationalError``: SQLite's "database is locked" after its busy timeout, a dropped
    PostgreSQL connection) roll back and try again with exponential backoff and jitter.
    ``work`` must be safe to repeat: a failed attempt stored nothing."""
    delay = first_delay_s
    for attempt in range(1, attempts + 1):
        try:
            with unit_of_work(factory) as session:
                return work(session)
        except OperationalError as exc:
            if attempt == attempts:
                raise
            log.warning(
                "%s met a busy database (%s); retry %d of %d in %.1f s",
                what,
                exc.orig,
                attempt,
                attempts - 1,
                delay,
            )
            time.sleep(delay * (1.0 + 0.25 * random.random()))
            delay = min(2 * delay, max_delay_s)
    raise AssertionError("unreachable")  # pragma: no cover
