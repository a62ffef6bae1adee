"""``ipp study CONFIG``: registered in the ``ipp.commands`` entry-point group, so the
service's CLI offers it without importing the simulator."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from mission_sim.station import StationError
from mission_sim.study.config import StudyConfigError, load_study_config
from mission_sim.study.grid import parse_shard, shard_of
from mission_sim.study.rundir import StaleRunError
from mission_sim.study.runner import run_study, study_state, write_summary

__all__ = ["study_command"]


def study_command(
    config: Annotated[
        Path, typer.Argument(help="Study file (YAML), e.g. studies/quick.yaml", show_default=False)
    ],
    out: Annotated[
        Path | None, typer.Option(help="Results folder (default: the file's output_dir)")
    ] = None,
    list_runs: Annotated[
        bool, typer.Option("--list", help="List the runs and which have finished; run nothing")
    ] = False,
    summary_only: Annotated[
        bool,
        typer.Option(
            help="Rewrite runs.csv, the plots and table.md from every finished run (the "
            "shards' too); run nothing"
        ),
    ] = False,
    shard: Annotated[
        str | None,
        typer.Option(
            help="K/N: fly every N-th run from the K-th (1 <= K <= N), so that N processes or "
            "machines sharing the results folder fly the grid once between them; then "
            "--summary-only merges what they wrote"
        ),
    ] = None,
) -> None:
    """A grid of whole campaigns (human × pseudo strategy × planner × α × world seed ×
    repeat), each through a real service and worker as `ipp demo` runs it. Resumable: run it
    again after an interruption and only unfinished runs are flown. Writes runs.csv,
    miou.png, plots/ and table.md to results/<study>/. Exit status: 0 every run finished,
    1 some failed, 2 a bad study file, 130 interrupted."""
    console = Console()
    logging.basicConfig(level=logging.WARNING)
    try:
        part = parse_shard(shard) if shard is not None else None
    except ValueError as exc:
        console.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from None
    try:
        study = load_study_config(config)
        target = (out or study.results_dir()).resolve()
        if list_runs or summary_only:
            runs, records = study_state(study, target)
            if summary_only:
                write_summary(study, target, runs, records)
                console.print(
                    f"summary of {sum(r is not None for r in records.values())} runs in {target}"
                )
                return
            runs = shard_of(runs, part)
            finished = sum(records[r.run_id] is not None for r in runs)
            console.print(
                f"study {study.name}: {finished} of {len(runs)} runs finished in {target}"
                + ("" if part is None else f" (shard {part[0]}/{part[1]})")
            )
            for run in runs:
                record = records[run.run_id]
                state = f"done {record.seconds / 60:5.1f} min" if record else "to run        "
                console.print(f"{state}  {run.run_id}", soft_wrap=True, highlight=False)
            return
        outcome = run_study(study, out=target, console=console, shard=part)
    except (StudyConfigError, StaleRunError, StationError) as exc:
        console.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from None
    console.print(
        f"{len(outcome.ran)} run(s) flown, {len(outcome.skipped)} kept from before, "
        f"{len(outcome.failed)} failed; {outcome.out / 'runs.csv'}, {outcome.out / 'table.md'}"
    )
    if outcome.interrupted:
        raise typer.Exit(130)
    if outcome.failed:
        raise typer.Exit(1)
