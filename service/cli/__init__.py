"""The operator CLI: ``ipp serve | watch | worker | db upgrade | profile show | settings`` here,
``token create|list|revoke`` in :mod:`service.cli.tokens`, ``pretrain | history`` in
:mod:`service.cli.models`, plus the commands of installed plugins (``ipp.commands`` entry
points)."""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
from importlib.metadata import entry_points
from pathlib import Path
from typing import Annotated

import httpx
import typer

from service.cli.base import _settings, app, console, open_database
from service.cli.tokens import token_app
from service.core.lifecycle import JOB_KINDS
from service.core.settings import TrainingBudget

db_app = typer.Typer(help="Database schema (Alembic migrations).", no_args_is_help=True)
app.add_typer(db_app, name="db")
app.add_typer(token_app, name="token")
profile_app = typer.Typer(help="Run configurations (presets and overrides).", no_args_is_help=True)
app.add_typer(profile_app, name="profile")


@app.command()
def serve(
    host: Annotated[str | None, typer.Option(help="Bind address (IPP_HOST)")] = None,
    port: Annotated[int | None, typer.Option(help="Port (IPP_PORT)")] = None,
    worker: Annotated[bool, typer.Option(help="Start one job worker process beside it")] = True,
) -> None:
    """Run the service (migrating the database first) and, by default, one supervised worker
    (restarted when it dies). SIGTERM, SIGINT or the death of the process that started it
    shut the server down and stop the worker and its jobs."""
    import uvicorn

    from service.app import Server, create_app
    from service.core.processes import watch_parent
    from service.jobs.supervisor import WORKER_COMMAND, WorkerSupervisor

    settings = _settings()
    updates = {k: v for k, v in {"host": host, "port": port}.items() if v is not None}
    settings = settings.model_copy(update=updates)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    application = create_app(settings)
    server = Server(
        uvicorn.Config(application, host=settings.host, port=settings.port, log_level="info"),
        streams=application.state.event_streams,
    )

    def shut_down(*_args: object) -> None:
        server.should_exit = True

    # uvicorn captures SIGTERM/SIGINT while it runs, then restores these handlers and
    # re-raises the signal: with Python's default SIGTERM action the process would die there
    # and the worker below would be orphaned. These handlers let the `finally` run.
    signal.signal(signal.SIGTERM, shut_down)
    signal.signal(signal.SIGINT, shut_down)
    watch_parent(shut_down)
    supervisors: list[WorkerSupervisor] = []
    try:
        if worker and settings.embedded_worker:
            from service.core.migrate import upgrade

            settings.data_dir.mkdir(parents=True, exist_ok=True)
            upgrade(settings.effective_database_url)
            env = {**os.environ, **settings.as_env()}
            supervisors.append(WorkerSupervisor(env, restart=lambda: not server.should_exit))
            if settings.completion_worker:
                # Completions only: annotators wait on them, so one does not wait for a
                # training the other worker runs (hours on the paper profile).
                supervisors.append(
                    WorkerSupervisor(
                        env,
                        command=[*WORKER_COMMAND, "--kinds", "complete"],
                        restart=lambda: not server.should_exit,
                    )
                )
            for supervisor in supervisors:
                supervisor.start()
        server.run()
    finally:
        for supervisor in supervisors:
            supervisor.stop()


def _interrupt_then_exit(signum: int, frame: object) -> None:
    """Ctrl-C: unwind as a KeyboardInterrupt (status 130), and exit with 130 regardless if
    that has not ended the process in 2 s (CI once saw a watch still running 30 s after
    SIGINT; not pinned down, one candidate is an interrupt landing inside the progress bar's
    console lock, which its refresh thread then waits on forever).
    Set explicitly, so a parent that ignores SIGINT does not make Ctrl-C a no-op either."""

    def force() -> None:
        if sys.stdout.isatty():
            sys.stdout.write("\x1b[?25h\n")  # the progress bar hid the cursor
            sys.stdout.flush()
        os._exit(130)

    timer = threading.Timer(2.0, force)
    timer.daemon = True  # a normal unwind ends the process without waiting for it
    timer.start()
    raise KeyboardInterrupt


@app.command()
def watch(
    env: Annotated[int, typer.Argument(help="Environment (area) id")],
    url: Annotated[
        str | None, typer.Option(help="The service (default: http://IPP_HOST:IPP_PORT)")
    ] = None,
    token: Annotated[
        str | None, typer.Option(envvar="IPP_TOKEN", help="Bearer token (IPP_TOKEN)")
    ] = None,
    after: Annotated[int, typer.Option(help="Start after this event id (0: from the first)")] = 0,
    once: Annotated[bool, typer.Option(help="Print what is there and exit")] = False,
) -> None:
    """Follow an area's live events: one line each, progress bars for labelling and training;
    a dropped connection is resumed where it left off. Ctrl-C exits (status 130)."""
    from service.watch import Watcher, WatchError

    if not token:
        console.print("[red]a token is needed: --token or IPP_TOKEN[/red]")
        raise typer.Exit(2)
    settings = _settings()
    base = url or f"http://{settings.host}:{settings.port}"
    watcher = Watcher(url=base, token=token, environment_id=env, console=console, after=after)
    signal.signal(signal.SIGINT, _interrupt_then_exit)
    try:
        if once:
            watcher.once()
        else:
            watcher.follow()
    except KeyboardInterrupt:
        raise typer.Exit(130) from None
    except WatchError as exc:
        console.print(f"[red]{exc}[/red]", markup=True, highlight=False)
        raise typer.Exit(1) from None
    except httpx.HTTPError as exc:
        console.print(f"[red]{base}: {type(exc).__name__}: {exc}[/red]", highlight=False)
        raise typer.Exit(1) from None
    finally:
        watcher.close()


@app.command("worker")
def worker_command(
    max_jobs: Annotated[int | None, typer.Option(help="Exit after this many jobs")] = None,
    idle_exit: Annotated[
        float | None, typer.Option(help="Exit after this many idle seconds")
    ] = None,
    kinds: Annotated[
        str | None,
        typer.Option(help=f"Claim only these job kinds, comma-separated ({', '.join(JOB_KINDS)})"),
    ] = None,
) -> None:
    """Claim and run jobs (completions, training, map rebuilds, pretraining) from the shared
    database."""
    from service.jobs.worker import Worker

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    only = tuple(k.strip() for k in kinds.split(",") if k.strip()) if kinds is not None else None
    unknown = [k for k in only or () if k not in JOB_KINDS]
    if only is not None and (unknown or not only):
        what = f"{', '.join(unknown)} is not a job kind" if unknown else "names no job kind"
        console.print(
            f"[red]--kinds {kinds!r}: {what}; the kinds are {', '.join(JOB_KINDS)}[/red]",
            highlight=False,
        )
        raise typer.Exit(2)
    settings = _settings()
    open_database(settings).dispose()  # a wrong IPP_DATA_DIR: one line, not a traceback
    worker = Worker(settings, kinds=only)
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


# pretrain and history register themselves on `app`; imported here, after the commands
# above, so that `ipp --help` lists them in the order they always had.
from service.cli import models as _models  # noqa: E402, F401


@profile_app.command("show")
def profile_show(
    profile: Annotated[str, typer.Option(help="tiny | quick | paper")] = "quick",
    config: Annotated[Path | None, typer.Option(help="YAML/TOML file of profile fields")] = None,
    missions: Annotated[int | None, typer.Option(help="Override: missions to fly")] = None,
    budget: Annotated[
        TrainingBudget,
        typer.Option(help="Training budget: fast (the profile's fast_share) or full"),
    ] = TrainingBudget.fast,
) -> None:
    """Print a profile as JSON under a training budget: ``profile`` (the fields with the
    budget applied, loadable as IPP_PROFILE_FILE), ``training_budget`` and the figures
    derived from them (``altitude_m``, ``alpha``)."""
    from service.profiles import load_profile, with_budget

    try:
        chosen = with_budget(
            load_profile(profile, file=config, overrides={"missions": missions}), budget
        )
    except (ValueError, OSError) as exc:
        console.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from None
    derived = {"altitude_m": chosen.altitude_m, "alpha": chosen.alpha}
    shown = {"profile": chosen.model_dump(mode="json"), "training_budget": str(budget)}
    print(json.dumps({**shown, **derived}, indent=2))


@app.command("settings")
def settings_command() -> None:
    """Print every IPP_ setting as a Markdown table: its variable, default and what it sets
    (the README's table)."""
    from service.core.settings_doc import settings_table

    print(settings_table(), end="")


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
