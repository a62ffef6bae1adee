"""Waking idle workers when a job is queued, instead of leaving it to their next poll.

PostgreSQL: ``NOTIFY ipp_jobs`` in the transaction that inserts the job (the server delivers
it at commit, and drops it on rollback); each idle worker LISTENs on its own connection.
SQLite (one machine): a FIFO beside the database file (``ipp.sqlite3-wake``, as ``-wal`` and
``-shm``); after the commit a byte is written to it without blocking, and an idle worker
waiting on it reads it. A worker keeps polling every ``job_poll_s`` as well, so a lost wake
(no worker listening, a full FIFO, a dropped connection) only costs the poll it saves.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import select
import stat
from pathlib import Path

from sqlalchemy import event, text
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

log = logging.getLogger(__name__)

CHANNEL = "ipp_jobs"


def fifo_path(database: str | None) -> Path | None:
    """The wake FIFO of a SQLite database file; None for an in-memory database."""
    if not database or database == ":memory:" or database.startswith("file::memory:"):
        return None
    return Path(f"{database}-wake")


def on_commit(session: Session) -> None:
    """Wake the workers once ``session``'s transaction, which queues a job, commits."""
    bind = session.get_bind()
    if bind.dialect.name == "postgresql":
        session.execute(text(f"NOTIFY {CHANNEL}"))
        return
    engine = bind if isinstance(bind, Engine) else bind.engine
    path = fifo_path(engine.url.database)
    if path is not None and not session.info.get("wake_pending"):
        session.info["wake_pending"] = True

        def poke(committed: Session) -> None:
            committed.info.pop("wake_pending", None)
            poke_fifo(path)

        # Once per transaction; after a rollback it stays listening and the next commit
        # wakes the workers for nothing, which costs them one claim.
        event.listen(session, "after_commit", poke, once=True)


def poke_fifo(path: Path) -> bool:
    """Write one byte to the FIFO without blocking; False when no worker has it open (or it is
    full: the workers have been woken already)."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
    except OSError as exc:  # ENXIO: nobody reads it; ENOENT: no worker ever made it
        if exc.errno not in (errno.ENXIO, errno.ENOENT):
            log.warning("could not wake the workers through %s: %s", path, exc)
        return False
    try:
        os.write(fd, b"j")
        return True
    except BlockingIOError:
        return False
    finally:
        os.close(fd)


class Waker:
    """An idle worker's side: ``wait(timeout)`` returns True as soon as a job was queued
    (possibly spuriously), False after ``timeout``. Falls back to plain sleeping when its
    channel cannot be opened, and tries to open it again on the next wait."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self._fd: int | None = None
        self._pg: object | None = None  # a psycopg connection in autocommit, LISTENing
        self._broken_logged = False

    def _open(self) -> None:
        if self.engine.dialect.name == "postgresql":
            self._open_postgres()
        else:
            path = fifo_path(self.engine.url.database)
            if path is None:
                return
            try:
                os.mkfifo(path, 0o600)
            except FileExistsError:
                if not stat.S_ISFIFO(path.stat().st_mode):
                    raise OSError(f"{path} exists and is not a FIFO") from None
            # Read and write: the worker is a writer itself, so the FIFO never reports EOF
            # (which would make every select() return at once after a poker closes it).
            self._fd = os.open(path, os.O_RDWR | os.O_NONBLOCK)

    def _open_postgres(self) -> None:
        import psycopg

        url = self.engine.url.set(drivername="postgresql")
        conn = psycopg.connect(
            url.render_as_string(hide_password=False), autocommit=True, connect_timeout=5
        )
        conn.execute(f"LISTEN {CHANNEL}")
        self._pg = conn

    def wait(self, timeout: float) -> bool:
        if self._fd is None and self._pg is None:
            try:
                self._open()
            except Exception as exc:  # a worker without its wake still polls
                if not self._broken_logged:
                    log.warning("workers will only poll: no wake channel (%s)", exc)
                    self._broken_logged = True
                self.close()
        if self._fd is not None:
            ready, _, _ = select.select([self._fd], [], [], max(0.0, timeout))
            if ready:
                self._drain()
            return bool(ready)
        if self._pg is not None:
            return self._wait_postgres(timeout)
        select.select([], [], [], max(0.0, timeout))
        return False

    def _drain(self) -> None:
        assert self._fd is not None
        try:
            while os.read(self._fd, 4096):
                pass
        except BlockingIOError:
            pass

    def _wait_postgres(self, timeout: float) -> bool:
        import psycopg

        conn = self._pg
        assert isinstance(conn, psycopg.Connection)
        try:
            woken = False
            for _ in conn.notifies(timeout=max(0.0, timeout), stop_after=1):
                woken = True
            return woken
        except psycopg.Error as exc:  # the connection dropped: poll until it is back
            log.warning("the job wake connection dropped (%s); reconnecting", exc)
            self.close()
            return False

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if self._pg is not None:
            import psycopg

            assert isinstance(self._pg, psycopg.Connection)
            with contextlib.suppress(psycopg.Error):
                self._pg.close()
            self._pg = None
