"""A real uvicorn server on loopback in a process of its own, for benchmarks (so the client's
work does not share the server's GIL)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

import httpx

from service.core.auth import Role, create_token
from service.core.db import engine_from_settings, make_sessionmaker, unit_of_work
from service.core.settings import Settings


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for_health(process: subprocess.Popen[bytes], url: str, timeout_s: float = 120) -> None:
    """Until ``url``/health answers 200; a clear error if the server exits or stays silent."""
    deadline = time.monotonic() + timeout_s
    while True:
        if process.poll() is not None:
            raise RuntimeError(f"the server exited with {process.returncode} during startup")
        try:
            if httpx.get(f"{url}/health", timeout=1).status_code == 200:
                return
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            raise RuntimeError(f"the server did not answer /health within {timeout_s:.0f} s")
        time.sleep(0.1)


@contextmanager
def live_server(settings: Settings) -> Iterator[str]:
    port = free_port()
    env = {**os.environ, **settings.as_env()}
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--no-worker",
                             "--port", str(port)], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_for_health(proc, url)
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def token(settings: Settings, role: str) -> str:
    engine = engine_from_settings(settings)
    with unit_of_work(make_sessionmaker(engine)) as session:
        _p, value = create_token(session=session, role=Role(role), name=f"bench-{role}")
    engine.dispose()
    return value
