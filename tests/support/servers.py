"""Real servers on loopback for the tests, never mocks: the service in a thread of the test's
process (:func:`live_server`, uvicorn), or ``ipp serve`` as a child process
(:func:`spawn_serve`, :func:`start_serve`) for the tests that signal or kill it, run its
worker or read its memory. A free port comes from :func:`mission_sim.station.free_port`.

The app migrates a fresh SQLite file at startup, exactly as `ipp serve` does; the tests read
what the server stored through their own engine on that file.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import uvicorn
from sqlalchemy import Engine
from sqlalchemy.orm import Session
from starlette.types import ASGIApp

from mission_sim.station import free_port, wait_for_health
from service.app import Server, create_app
from service.core.auth import Role, create_token
from service.core import queue
from service.core.db import make_engine, make_sessionmaker, unit_of_work
from service.core.processes import stop_process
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


@contextmanager
def live_server(
    data_dir: Path,
    *,
    wrap: Callable[[ASGIApp], ASGIApp] | None = None,
    completions: bool = True,
    **settings: Any,
) -> Iterator[LiveServer]:
    """Serve a fresh 'tiny' service without its worker on 127.0.0.1; ``settings`` override
    any other setting (a database URL, a lease time), ``wrap`` puts ASGI middleware in front
    (to inject faults). ``completions``: run the missions' completion jobs beside it (there
    is no worker; training and other jobs stay queued). Stops everything when the block
    ends."""
    fields: dict[str, Any] = {"profile": "tiny", "embedded_worker": False, **settings}
    config = Settings(data_dir=data_dir, **fields)
    service = create_app(config)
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
    engine = make_engine(config.effective_database_url)
    stop = threading.Event()
    runner = threading.Thread(target=_run_completions, args=(config, stop), daemon=True,
                              name=f"completions-{port}")
    if completions:
        runner.start()
    try:
        yield LiveServer(base_url=f"http://127.0.0.1:{port}", settings=config, engine=engine)
    finally:
        stop.set()
        if completions:
            runner.join(timeout=60)
        server.should_exit = True
        thread.join(timeout=30)
        engine.dispose()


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


def spawn_serve(
    settings: Settings,
    port: int,
    *,
    log: Path | None = None,
    worker: bool = False,
    env: Mapping[str, str] | None = None,
    new_session: bool = False,
) -> subprocess.Popen[bytes]:
    """``ipp serve`` on 127.0.0.1:``port`` as a child process with these settings (and
    ``env`` beside them), without its worker unless ``worker``; its output goes to ``log``
    (default: nowhere), ``new_session`` gives it a process group of its own. Not waited for:
    :func:`start_serve` waits until it answers."""
    command = [sys.executable, "-m", "service.cli", "serve", "--port", str(port)]
    if not worker:
        command.append("--no-worker")
    child_env = {**os.environ, **settings.as_env(), **(env or {})}
    if log is None:
        return subprocess.Popen(command, env=child_env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=new_session)
    with log.open("ab") as out:
        return subprocess.Popen(command, env=child_env, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=new_session)


def start_serve(
    settings: Settings, port: int, log: Path, *, timeout_s: float = 120.0
) -> subprocess.Popen[bytes]:
    """:func:`spawn_serve` (no worker), returned once ``/health`` answers; a server that
    exits or stays silent is stopped and the error names ``log``. The caller stops it
    (:func:`service.core.processes.stop_process`) or kills it."""
    proc = spawn_serve(settings, port, log=log)
    try:
        wait_for_health(f"http://127.0.0.1:{port}", proc, log, timeout_s=timeout_s)
    except BaseException:
        stop_process(proc, timeout_s=30)
        raise
    return proc
