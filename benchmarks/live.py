"""A real uvicorn server on loopback in a process of its own, for benchmarks (so the client's
work does not share the server's GIL): ``ipp serve --no-worker`` by default, or any other
command that takes ``--port`` (``UVICORN_FACTORY``), on a free port (the simulator's
:func:`mission_sim.station.free_port`), configured through the IPP_ environment like a
deployment. What every benchmark that talks HTTP to the service shares."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx

from mission_sim.station import free_port
from service.core.auth import Role, create_token
from service.core.db import engine_from_settings, make_sessionmaker, unit_of_work
from service.core.processes import stop_process
from service.core.settings import Settings

SERVE = ("-m", "service.cli", "serve", "--no-worker")
UVICORN_FACTORY = ("-m", "uvicorn", "service.app:create_app", "--factory", "--host", "127.0.0.1",
                   "--log-level", "warning")


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (Linux /proc; NaN elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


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


def tiny_env(database_url: str, data_dir: Path) -> dict[str, str]:
    """The IPP_* variables of a tiny service without its worker on this database (the
    environment's other IPP_* variables still apply)."""
    return {
        "IPP_DATABASE_URL": database_url,
        "IPP_DATA_DIR": str(data_dir),
        "IPP_PROFILE": "tiny",
        "IPP_EMBEDDED_WORKER": "false",
    }


@dataclass(frozen=True)
class Server:
    url: str
    pid: int

    def cpu_s(self) -> float:
        return cpu_seconds(self.pid)


@contextmanager
def live_server(
    settings: Settings | Mapping[str, str],
    *,
    command: Sequence[str] = SERVE,
    cwd: Path | None = None,
    stdout: int | None = subprocess.DEVNULL,
    stderr: int | None = subprocess.DEVNULL,
    timeout_s: float = 120,
) -> Iterator[Server]:
    """``python COMMAND --port P`` with these settings (or IPP_* variables) beside this
    process's environment, from ``cwd`` (another checkout, say); its output discarded
    unless ``stdout``/``stderr`` say otherwise (None: this process's). Yields once /health
    answers; SIGTERM (then SIGKILL after 30 s) when the block ends."""
    env = settings.as_env() if isinstance(settings, Settings) else dict(settings)
    port = free_port()
    process = subprocess.Popen([sys.executable, *command, "--port", str(port)],
                               env={**os.environ, **env}, cwd=cwd, stdout=stdout, stderr=stderr)
    try:
        url = f"http://127.0.0.1:{port}"
        wait_for_health(process, url, timeout_s)
        yield Server(url, process.pid)
    finally:
        stop_process(process, timeout_s=30)


def token(settings: Settings, role: str) -> str:
    engine = engine_from_settings(settings)
    with unit_of_work(make_sessionmaker(engine)) as session:
        _p, value = create_token(session=session, role=Role(role), name=f"bench-{role}")
    engine.dispose()
    return value
