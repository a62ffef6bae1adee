"""``ipp pretrain | history``: an area's model version 0, and its mIoU per mission."""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from service.cli.base import _settings, app, console, open_database
from service.core.errors import AppError
from service.core.settings import Settings

if TYPE_CHECKING:
    from service.core.schemas import HistoryRow, ModelActivationOut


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
    from service.core.db import make_sessionmaker, unit_of_work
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
    engine = open_database(settings)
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
        result = job.result or {}
        said = [f"job {job.id} ({job.kind}): {job.status}"]
        if result.get("model_version") is not None:
            said.append(f"model v{result['model_version']}")
        if result.get("test_miou") is not None:  # in percent, as everywhere else
            said.append(f"test mIoU {100 * result['test_miou']:.1f} %")
        if result.get("checkpoint"):
            said.append(f"checkpoint {result['checkpoint']}")
        if job.error:
            said.append(job.error)
        console.print(", ".join(said), markup=False, highlight=False)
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
    from service.core.db import make_sessionmaker
    from service.core.lookup import get_environment
    from service.learning.history import activation_rows, rows

    settings = _settings()
    engine = open_database(settings)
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
    table = Table(title=f"Environment {env}: mIoU per mission (pixel counts cumulative)")
    # Two-line headers and percent with the interval's half-width: 80 columns hold a
    # rollback row (its date and time) beside the widest scores.
    for column in (
        "mission",
        "model",
        "waypoint\nframes",
        "human\npx",
        "pseudo\npx",
        "mIoU %\n± 95 % CI",
        "acc.\n%",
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
            f"{100 * r.miou:.1f}"
            + (
                f" ± {50 * (r.miou_ci_high - r.miou_ci_low):.1f}"
                if r.miou_ci_low is not None and r.miou_ci_high is not None
                else ""
            ),
            f"{100 * r.accuracy:.1f}",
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
