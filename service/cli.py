"""The operator CLI: ``ipp serve | worker | db upgrade | token create | pretrain | history |
profile show``, plus the commands of installed plugins (``ipp.commands`` entry points)."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from service.core.errors import AppError
from service.core.settings import Settings

app = typer.Typer(
    help="IPP ground station: semi-supervised active learning for UAV missions.",
    no_args_is_help=True,
)
db_app = typer.Typer(help="Database schema (Alembic migrations).", no_args_is_help=True)
token_app = typer.Typer(help="Bearer tokens.", no_args_is_help=True)
app.add_typer(db_app, name="db")
profile_app = typer.Typer(help="Run configurations (presets and overrides).", no_args_is_help=True)
app.add_typer(token_app, name="token")
app.add_typer(profile_app, name="profile")
console = Console()


def _settings() -> Settings:
    return Settings()


@app.command()
def serve(
    host: Annotated[str | None, typer.Option(help="Bind address (IPP_HOST)")] = None,
    port: Annotated[int | None, typer.Option(help="Port (IPP_PORT)")] = None,
    worker: Annotated[bool, typer.Option(help="Start one job worker process beside it")] = True,
) -> None:
    """Run the service (migrating the database first) and, by default, one worker."""
    import uvicorn

    from service.app import create_app

    settings = _settings()
    updates = {k: v for k, v in {"host": host, "port": port}.items() if v is not None}
    settings = settings.model_copy(update=updates)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    child = None
    if worker and settings.embedded_worker:
        from service.core.migrate import upgrade

        settings.data_dir.mkdir(parents=True, exist_ok=True)
        upgrade(settings.effective_database_url)
        env = {**os.environ, "IPP_DATA_DIR": str(settings.data_dir)}
        child = subprocess.Popen([sys.executable, "-m", "service.cli", "worker"], env=env)
    try:
        uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="info")
    finally:
        if child is not None:
            child.send_signal(signal.SIGTERM)
            try:
                child.wait(timeout=30)
            except subprocess.TimeoutExpired:
                child.kill()


@app.command("worker")
def worker_command(
    max_jobs: Annotated[int | None, typer.Option(help="Exit after this many jobs")] = None,
    idle_exit: Annotated[
        float | None, typer.Option(help="Exit after this many idle seconds")
    ] = None,
) -> None:
    """Claim and run jobs (training, map rebuilds, pretraining) from the shared database."""
    from service.jobs.worker import Worker

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    worker = Worker(_settings())
    signal.signal(signal.SIGTERM, worker.stop)
    signal.signal(signal.SIGINT, worker.stop)
    ran = worker.run(max_jobs=max_jobs, idle_exit_s=idle_exit)
    console.print(f"worker {worker.name} ran {ran} job(s)")


@db_app.command("upgrade")
def db_upgrade(revision: Annotated[str, typer.Argument()] = "head") -> None:
    """Apply the migrations up to REVISION (default: head)."""
    from service.core.migrate import upgrade

    settings = _settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade(settings.effective_database_url, revision)
    console.print(f"database at {settings.effective_database_url} is at {revision}")


@token_app.command("create")
def token_create(
    role: Annotated[str, typer.Option(help="operator | vehicle | annotator")],
    name: Annotated[str, typer.Option(help="Who holds it")],
) -> None:
    """Create a bearer token and print it once (only its hash is stored)."""
    from service.core.auth import Role, create_token
    from service.core.db import engine_from_settings, make_sessionmaker, unit_of_work
    from service.core.migrate import upgrade

    try:
        parsed = Role(role)
    except ValueError:
        console.print(f"[red]role {role!r} is not one of {[r.value for r in Role]}[/red]")
        raise typer.Exit(2) from None
    settings = _settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade(settings.effective_database_url)
    engine = engine_from_settings(settings)
    with unit_of_work(make_sessionmaker(engine)) as session:
        _principal, token = create_token(session=session, role=parsed, name=name)
    engine.dispose()
    print(token)


@app.command()
def pretrain(
    env: Annotated[int, typer.Option(help="Environment id")],
    dataset: Annotated[
        Path | None,
        typer.Option(
            help="Folder of images/ and labels/ PNGs (see the README); default: "
            "the dataset uploaded over REST"
        ),
    ] = None,
    init: Annotated[str, typer.Option(help="dataset | random")] = "dataset",
) -> None:
    """Store model version 0 of an area: pretrained on a labelled dataset, or random init."""
    from service.core.db import engine_from_settings, make_sessionmaker, unit_of_work
    from service.jobs import queue
    from service.jobs.pretraining import INITS, uploaded_dataset_dir
    from service.jobs.worker import Worker
    from service.learning.datasets import DatasetError, dataset_files

    if init not in INITS:
        console.print(f"[red]--init {init!r} is not one of {list(INITS)}[/red]")
        raise typer.Exit(2)
    settings = _settings()
    payload: dict[str, str] = {"init": init}
    if init == "dataset":
        folder = dataset.resolve() if dataset else uploaded_dataset_dir(settings, env)
        try:
            dataset_files(folder)
        except DatasetError as exc:
            console.print(f"[red]{exc}[/red]")
            raise typer.Exit(2) from None
        payload["dataset"] = str(folder)
    engine = engine_from_settings(settings)
    with unit_of_work(make_sessionmaker(engine)) as session:
        job = queue.enqueue(session, kind="pretrain", environment_id=env, payload=payload)
        job_id = job.id
    engine.dispose()
    worker = Worker(settings)
    with unit_of_work(worker.sessions) as session:
        claimed = queue.claim(session, worker=worker.name, kinds=("pretrain",))
    if claimed is None or claimed.id != job_id:
        console.print(f"pretraining job {job_id} queued; a worker will run it")
        return
    worker.run_claimed(job_id)
    _print_job(settings, job_id)


def _print_job(settings: Settings, job_id: int) -> None:
    from service.core.db import engine_from_settings, make_sessionmaker
    from service.core.models import Job

    engine = engine_from_settings(settings)
    with make_sessionmaker(engine)() as session:
        job = session.get(Job, job_id)
        assert job is not None
        console.print(
            f"job {job.id} ({job.kind}): {job.status} {job.result or ''} {job.error or ''}"
        )
    engine.dispose()


@app.command()
def history(
    env: Annotated[int, typer.Argument(help="Environment id")],
    plot: Annotated[Path | None, typer.Option(help="Write an mIoU plot (PNG) here")] = None,
) -> None:
    """The per-mission mIoU history of an area as a table (and a plot)."""
    from service.core.db import engine_from_settings, make_sessionmaker
    from service.learning.history import rows
    from service.missions.flights import get_environment

    settings = _settings()
    engine = engine_from_settings(settings)
    try:
        with make_sessionmaker(engine)() as session:
            history_rows = rows(session, get_environment(session, env))
    except AppError as exc:
        console.print(f"[red]{exc.detail}[/red]")
        raise typer.Exit(2) from None
    finally:
        engine.dispose()
    table = Table(title=f"Environment {env}: mIoU per mission")
    for column in (
        "mission",
        "model",
        "waypoint frames",
        "human px",
        "pseudo px",
        "mIoU",
        "accuracy",
    ):
        table.add_column(column, justify="right")
    for r in history_rows:
        table.add_row(
            str(r.mission_index or "-"),
            f"v{r.model_version}",
            str(r.waypoint_frames),
            str(r.human_pixels),
            str(r.pseudo_pixels),
            f"{r.miou:.3f}",
            f"{r.accuracy:.3f}",
        )
    console.print(table)
    if plot is not None:
        from service.learning.plots import plot_history

        plot_history(history_rows, plot)
        console.print(f"plot written to {plot}")


@profile_app.command("show")
def profile_show(
    profile: Annotated[str, typer.Option(help="tiny | quick | paper")] = "quick",
    config: Annotated[Path | None, typer.Option(help="YAML/TOML file of profile fields")] = None,
    missions: Annotated[int | None, typer.Option(help="Override: missions to fly")] = None,
) -> None:
    """Print a profile as JSON: ``profile`` (the fields, loadable as IPP_PROFILE_FILE) and
    the figures derived from them (``altitude_m``, ``alpha``)."""
    from service.profiles import load_profile

    try:
        chosen = load_profile(profile, file=config, overrides={"missions": missions})
    except (ValueError, OSError) as exc:
        console.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from None
    derived = {"altitude_m": chosen.altitude_m, "alpha": chosen.alpha}
    print(json.dumps({"profile": chosen.model_dump(mode="json"), **derived}, indent=2))


def _add_plugin_commands() -> None:
    """Commands other packages contribute through the ``ipp.commands`` entry-point group
    (the simulator's ``ipp demo``): the service names none of them. A plugin that is
    installed but fails to import is an error, not a missing command."""
    for entry in entry_points(group="ipp.commands"):
        app.command(entry.name)(entry.load())


def main() -> None:
    _add_plugin_commands()
    app()


if __name__ == "__main__":
    main()
