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
from service.core.db import make_engine
from service.core.settings import Settings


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


@contextmanager
def live_server(
    data_dir: Path, *, wrap: Callable[[ASGIApp], ASGIApp] | None = None
) -> Iterator[LiveServer]:
    """Serve a fresh 'tiny' service on 127.0.0.1; ``wrap`` puts ASGI middleware in front
    (to inject faults). Stops the server when the block ends."""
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
    try:
        yield LiveServer(base_url=f"http://127.0.0.1:{port}", settings=settings, engine=engine)
    finally:
        server.should_exit = True
        thread.join(timeout=30)
        engine.dispose()
