"""The operator CLI: ``ipp serve | watch | worker | db upgrade | token create|list|revoke |
pretrain | history | profile show | settings``, plus the commands of installed plugins
(``ipp.commands`` entry points)."""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import httpx
import typer
from rich.console import Console
from rich.table import Table
from sqlalchemy.orm import Session

from service.core.errors import AppError
from service.core.settings import Settings, TrainingBudget

if TYPE_CHECKING:
    from service.core.schemas import HistoryRow, ModelActivationOut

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
    """Run the service (migrating the database first) and, by default, one supervised worker
    (restarted when it dies). SIGTERM, SIGINT or the death of the process that started it
    shut the server down and stop the worker and its jobs."""
    import uvicorn

    from service.app import Server, create_app
    from service.core.processes import watch_parent
    from service.jobs.supervisor import WorkerSupervisor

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
    supervisor = None
    try:
        if worker and settings.embedded_worker:
            from service.core.migrate import upgrade

            settings.data_dir.mkdir(parents=True, exist_ok=True)
            upgrade(settings.effective_database_url)
            supervisor = WorkerSupervisor(
                {**os.environ, **settings.as_env()}, restart=lambda: not server.should_exit
            )
            supervisor.start()
        server.run()
    finally:
        if supervisor is not None:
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
    expires_in: Annotated[
        str | None,
        typer.Option(help="Expiry: a duration (7d, 12h, 30m, 2w) or an ISO date/datetime"),
    ] = None,
) -> None:
    """Create a bearer token and print it once (only its hash is stored)."""
    from service.core.auth import Role, create_token, parse_expiry

    try:
        parsed = Role(role)
    except ValueError:
        console.print(f"[red]role {role!r} is not one of {[r.value for r in Role]}[/red]")
        raise typer.Exit(2) from None
    try:
        expires_at = parse_expiry(expires_in) if expires_in is not None else None
    except ValueError as exc:
        console.print(f"[red]--expires-in: {exc}[/red]")
        raise typer.Exit(2) from None
    with _token_session() as session:
        _principal, token = create_token(
            session=session, role=parsed, name=name, expires_at=expires_at
        )
    print(token)


@token_app.command("list")
def token_list(
    all_: Annotated[bool, typer.Option("--all", help="Also revoked and expired tokens")] = False,
) -> None:
    """The tokens (never the secrets): id, name, role, created, expiry, state."""
    from service.core.auth import list_tokens, token_state

    table = Table(title="Tokens")
    for column in ("id", "name", "role", "created", "expires", "state"):
        table.add_column(column)
    with _token_session() as session:
        for p in list_tokens(session=session, include_inactive=all_):
            table.add_row(
                str(p.id),
                p.name,
                p.role,
                p.created_at.strftime("%Y-%m-%d %H:%M"),
                p.expires_at.strftime("%Y-%m-%d %H:%M") if p.expires_at else "-",
                token_state(p),
            )
    console.print(table)


@token_app.command("revoke")
def token_revoke(
    who: Annotated[str, typer.Argument(help="Token id, or a name (all its tokens)")],
) -> None:
    """Revoke tokens at once; their principals stay, so their answers keep their author."""
    from service.core.auth import revoke_token

    try:
        with _token_session() as session:
            revoked = revoke_token(session=session, who=who)
            described = [f"{p.id} ({p.name}, {p.role})" for p in revoked]
    except AppError as exc:
        console.print(f"[red]{exc.detail}[/red]")
        raise typer.Exit(2) from None
    console.print(f"revoked {len(described)} token(s): {', '.join(described)}")


@contextmanager
def _token_session() -> Iterator[Session]:
    from service.core.db import engine_from_settings, make_sessionmaker, unit_of_work
    from service.core.migrate import upgrade

    settings = _settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade(settings.effective_database_url)
    engine = engine_from_settings(settings)
    try:
        with unit_of_work(make_sessionmaker(engine)) as session:
            yield session
    finally:
        engine.dispose()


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
    from service.core import queue
    from service.core.db import engine_from_settings, make_sessionmaker, unit_of_work
    from service.jobs.pretraining import INITS, uploaded_dataset_dir
    from service.jobs.worker import Worker
    from service.learning.datasets import DatasetError, dataset_files, read_class_table

    if init not in INITS:
        console.print(f"[red]--init {init!r} is not one of {list(INITS)}[/red]")
        raise typer.Exit(2)
    settings = _settings()
    payload: dict[str, str] = {"init": init}
    if init == "dataset":
        folder = dataset.resolve() if dataset else uploaded_dataset_dir(settings, env)
        try:
            dataset_files(folder)
            read_class_table(folder)  # its own taxonomy, if it has one: checked before queueing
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


_WAIT_STEPS = ("queued_s", "started_s", "first_epoch_s", "promoted_s")


def _median_s(values: list[float | None]) -> str:
    known = sorted(v for v in values if v is not None)
    return f"{known[len(known) // 2]:.1f}" if known else "-"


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
        classes = (job.result or {}).get("classes")
        if classes:  # a dataset with its own taxonomy: what the area's head took from it
            mapped = ", ".join(f"{a} <- {d}" for a, d in classes["mapped"].items()) or "none"
            fresh = ", ".join(classes["reinitialised"]) or "none"
            console.print(
                f"classifier head for the area's classes: from the dataset {mapped}; "
                f"re-initialised {fresh}; dataset classes unused: "
                f"{', '.join(classes['unused']) or 'none'}"
            )
    engine.dispose()


@app.command()
def history(
    env: Annotated[int, typer.Argument(help="Environment id")],
    plot: Annotated[Path | None, typer.Option(help="Write an mIoU plot (PNG) here")] = None,
) -> None:
    """The per-mission mIoU history of an area as a table (and a plot)."""
    from service.core.db import engine_from_settings, make_sessionmaker
    from service.core.lookup import get_environment
    from service.learning.history import activation_rows, rows

    settings = _settings()
    engine = engine_from_settings(settings)
    try:
        with make_sessionmaker(engine)() as session:
            history_rows = rows(session, get_environment(session, env))
            # Promotions are the rows themselves; rollbacks and activations go between them.
            changes = [a for a in activation_rows(session, env) if a.reason != "promoted"]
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
        "mIoU [95 % CI]",
        "accuracy",
    ):
        table.add_column(column, justify="right")
    for r, change in _between(history_rows, changes):
        if change is not None:
            before = "-" if change.previous_version is None else f"v{change.previous_version}"
            table.add_row(
                f"[yellow]{change.reason}[/yellow]",
                f"[yellow]{before}→v{change.version}[/yellow]",
                f"by {change.principal}",
                f"{change.created_at:%Y-%m-%d}",  # a separator row: the date and time
                f"{change.created_at:%H:%M} UTC",
                "",
                "",
            )
            continue
        assert r is not None
        table.add_row(
            str(r.mission_index or "-"),
            f"v{r.model_version}",
            str(r.waypoint_frames),
            str(r.human_pixels),
            str(r.pseudo_pixels),
            f"{r.miou:.3f}"
            + (
                f" [{r.miou_ci_low:.3f}, {r.miou_ci_high:.3f}]" if r.miou_ci_low is not None else ""
            ),
            f"{r.accuracy:.3f}",
        )
    console.print(table)
    # From each mission's last answer to its model: the wait before the next mission plans
    # (a line of its own, so that the table keeps to 80 columns).
    waited = [r for r in history_rows if r.wait and r.wait.promoted_s is not None]
    if waited:
        each = ", ".join(f"m{r.mission_index} {r.wait.promoted_s:.1f}" for r in waited if r.wait)
        medians = " / ".join(
            _median_s([getattr(r.wait, k) for r in waited if r.wait]) for k in _WAIT_STEPS
        )
        console.print(
            f"seconds from a mission's last answer to its model: {each}; median queued / "
            f"started / first epoch / promoted: {medians}"
        )
    if plot is not None:
        from service.learning.plots import plot_history

        plot_history(history_rows, plot)
        console.print(f"plot written to {plot}")


def _between(
    history_rows: list[HistoryRow], changes: list[ModelActivationOut]
) -> list[tuple[HistoryRow | None, ModelActivationOut | None]]:
    """History rows and model changes in the order they happened (by time)."""
    merged: list[tuple[dt.datetime, int, HistoryRow | None, ModelActivationOut | None]] = [
        (r.evaluated_at, 0, r, None) for r in history_rows
    ] + [(c.created_at, 1, None, c) for c in changes]
    merged.sort(key=lambda item: (item[0], item[1]))
    return [(r, c) for _, _, r, c in merged]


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
