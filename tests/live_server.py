"""A real uvicorn server on loopback for end-to-end tests of mission_sim (which talks HTTP only).

The app migrates a fresh SQLite file at startup, exactly as `ipp serve` does; the tests read
what the server stored through their own engine on that file.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import uvicorn
from sqlalchemy import Engine
from sqlalchemy.orm import Session
from starlette.types import ASGIApp

from service.app import Server, create_app
from service.core.auth import Role, create_token
from service.core import queue
from service.core.db import make_engine, make_sessionmaker, unit_of_work
from service.core.settings import Settings
from service.jobs.run import run_job


@dataclass
class LiveServer:
    base_url: str
    settings: Settings
    engine: Engine

    def token(self, role: str, name: str | None = None) -> str:
        with Session(self.engine) as session:
            principal_name = name or f"{role}-{time.monotonic_ns()}"
            _principal, token = create_token(session=session, role=Role(role), name=principal_name)
            session.commit()
        return token

    def session(self) -> Session:
        return Session(self.engine)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def _run_completions(settings: Settings, stop: threading.Event) -> None:
    """Claim and run the ``complete`` jobs as a worker's job process runs them (run_job, on
    its own engine), in this thread, until ``stop``; other kinds stay queued."""
    engine = make_engine(settings.effective_database_url)
    sessions = make_sessionmaker(engine)
    try:
        while not stop.wait(0.05):
            with unit_of_work(sessions) as session:
                job = queue.claim(session, worker="live-server", kinds=("complete",))
                job_id = None if job is None else job.id
            if job_id is not None:
                run_job(settings, job_id, "live-server")
    finally:
        engine.dispose()


@contextmanager
def live_server(
    data_dir: Path, *, wrap: Callable[[ASGIApp], ASGIApp] | None = None,
    completions: bool = True,
) -> Iterator[LiveServer]:
    """Serve a fresh 'tiny' service on 127.0.0.1; ``wrap`` puts ASGI middleware in front
    (to inject faults). ``completions``: run the missions' completion jobs beside it (there
    is no worker; training and other jobs stay queued). Stops everything when the block
    ends."""
    settings = Settings(data_dir=data_dir, profile="tiny", embedded_worker=False)
    service = create_app(settings)
    app: ASGIApp = service if wrap is None else wrap(service)
    port = free_port()
    # The service's Server ends open /events streams when it stops (uvicorn would wait).
    server = Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on"),
        streams=service.state.event_streams,
    )
    thread = threading.Thread(target=server.run, name=f"uvicorn-{port}", daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        if not thread.is_alive():
            raise RuntimeError("the test server stopped during startup (see the log above)")
        if time.monotonic() > deadline:
            server.should_exit = True
            raise RuntimeError("the test server did not start within 60 s")
        time.sleep(0.02)
    engine = make_engine(settings.effective_database_url)
    stop = threading.Event()
    runner = threading.Thread(target=_run_completions, args=(settings, stop), daemon=True,
                              name=f"completions-{port}")
    if completions:
        runner.start()
    try:
        yield LiveServer(base_url=f"http://127.0.0.1:{port}", settings=settings, engine=engine)
    finally:
        stop.set()
        if completions:
            runner.join(timeout=60)
        server.should_exit = True
        thread.join(timeout=30)
        engine.dispose()
