"""The in-process SQLite writer queue hands the write lock over in arrival order."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from sqlalchemy import text

from service.core.db import WriterQueue, make_engine


def _wait_for(condition: object, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():  # type: ignore[operator]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.001)


def test_waiting_writers_get_the_lock_in_the_order_they_asked() -> None:
    queue = WriterQueue()
    assert queue.acquire(timeout=1)
    order: list[int] = []
    threads = []
    for i in range(6):

        def writer(i: int = i) -> None:
            assert queue.acquire(timeout=5)
            order.append(i)
            queue.release()

        thread = threading.Thread(target=writer)
        thread.start()
        threads.append(thread)
        _wait_for(lambda n=i + 1: len(queue._waiting) == n)  # each queued before the next
    # A newcomer while the lock is handed on must not overtake those waiting.
    queue.release()
    assert queue.acquire(timeout=5)
    order.append(99)
    queue.release()
    for thread in threads:
        thread.join(5)
    assert order == [0, 1, 2, 3, 4, 5, 99]
    assert not queue._held and not queue._waiting


def test_a_writer_that_times_out_leaves_the_queue() -> None:
    queue = WriterQueue()
    assert queue.acquire(timeout=1)
    start = time.monotonic()
    assert not queue.acquire(timeout=0.05)
    assert time.monotonic() - start >= 0.05
    assert not queue._waiting  # the one that gave up is not handed the lock later
    queue.release()
    assert queue.acquire(timeout=0)  # free again
    queue.release()


def test_sqlite_writers_through_the_engine_are_serialised_and_all_commit(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'w.sqlite3'}")
    with engine.begin() as connection:
        connection.execute(text("CREATE TABLE t (n INTEGER)"))
    inside = 0
    most = 0
    lock = threading.Lock()

    def writer() -> None:
        nonlocal inside, most
        for _ in range(20):
            with engine.begin() as connection:
                with lock:
                    inside += 1
                    most = max(most, inside)
                connection.execute(text("INSERT INTO t VALUES (1)"))
                time.sleep(0.0005)
                with lock:
                    inside -= 1

    threads = [threading.Thread(target=writer) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    with engine.connect() as connection:
        assert connection.execute(text("SELECT count(*) FROM t")).scalar() == 160
    assert most == 1
    engine.dispose()


def test_checking_a_token_takes_no_write_lock(tmp_path: Path) -> None:
    """The caller check reads in a session of its own that never queues on the writer: a
    request is authenticated while another holds the SQLite write lock (it used to wait)."""
    from service.api.deps import current_principal
    from service.core.auth import Role, create_token
    from service.core.db import make_sessionmaker
    from service.core.migrate import upgrade
    from service.core.settings import Settings
    from service.runtime import Runtime

    url = f"sqlite:///{tmp_path / 'auth.sqlite3'}"
    upgrade(url)
    engine = make_engine(url, busy_timeout_ms=2000)
    sessions = make_sessionmaker(engine)
    with sessions() as session:
        principal, token = create_token(session=session, role=Role.annotator, name="a")
        session.commit()
    settings = Settings(data_dir=tmp_path / "data", profile="tiny", embedded_worker=False)
    runtime = Runtime(settings=settings, profile=None, sessions=sessions)  # type: ignore[arg-type]
    with sessions() as writer:
        writer.execute(text("UPDATE principal SET name = 'b'"))  # holds the write lock
        start = time.monotonic()
        who = current_principal(runtime, f"Bearer {token}")
        assert time.monotonic() - start < 1.0
        assert who.id == principal.id and who.name == "a"  # the committed row
        writer.rollback()
    engine.dispose()
