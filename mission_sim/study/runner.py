"""Fly a study's runs one after another, each a whole ``ipp demo`` campaign in its own
directory, and keep ``runs.csv``, the plots and ``table.md`` up to date after every run.

Resumable: a run with a ``done.json`` is never redone; any other run directory is wiped and
its run starts from scratch. Ctrl-C and SIGTERM stop the current run's service and worker
(the demo's station stops them on the way out) and leave the finished runs in place.
"""

from __future__ import annotations

import re
import shutil
import signal
import statistics
import threading
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import FrameType

import yaml
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    Task,
    TextColumn,
    TimeElapsedColumn,
)
from rich.text import Text

from mission_sim.demo import run_demo
from mission_sim.study.claims import claims_markdown, judge, start_key
from mission_sim.study.config import AXES, StudyConfig
from mission_sim.study.grid import (
    Resolver,
    RunSpec,
    expand,
    extra_axes,
    run_profile,
    service_profile,
    shard_of,
)
from mission_sim.study.provenance import code_version
from mission_sim.study.results import Row, write_runs_csv
from mission_sim.study.rundir import (
    RunRecord,
    fresh_run_dir,
    read_done,
    write_atomically,
    write_done,
)
from mission_sim.study.summary import duration, plot_miou, summary_markdown

__all__ = ["RunFailed", "StudyOutcome", "run_study", "study_state", "write_summary"]

# What a finished run keeps besides done.json unless the study says keep_data: the report,
# its maps and the logs. The database, checkpoints, world and pretraining set are rebuilt
# from the configuration in minutes, and are large.
_BULKY = ("data", "world", "pretraining-dataset")
# In git, a results folder holds the summary and each run's done.json, not the bulk.
_GITIGNORE = "runs/*/*\n!runs/*/done.json\n"


class RunFailed(RuntimeError):
    """A run ended without every mission done; its directory is redone next time."""


@dataclass
class StudyOutcome:
    out: Path
    runs: list[RunSpec]  # this invocation's: the shard's, or all of them
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # finished before this invocation
    failed: dict[str, str] = field(default_factory=dict)
    interrupted: bool = False
    rows: list[Row] = field(default_factory=list)


class RemainingColumn(ProgressColumn):
    """The time left: the median finished run's duration times the runs still to do, less
    what the current run has already taken (the median, so the one run that pretrains does
    not skew it)."""

    def render(self, task: Task) -> Text:
        left = (task.total or 0) - task.completed
        durations: list[float] = task.fields.get("durations", [])
        if left <= 0:
            return Text("")
        if not durations:
            return Text("time left: after the first run", style="dim")
        typical = statistics.median(durations)
        started: float | None = task.fields.get("run_started")
        current = time.monotonic() - started if started is not None else 0.0
        remaining = typical * left - min(current, typical)
        return Text(f"~{duration(remaining)} left ({duration(typical)} a run)", style="cyan")


class RunElapsedColumn(ProgressColumn):
    def render(self, task: Task) -> Text:
        started: float | None = task.fields.get("run_started")
        if started is None or task.finished:
            return Text("")
        return Text(f"this run {duration(time.monotonic() - started)}", style="dim")


def _raise_interrupt(_signum: int, _frame: FrameType | None) -> None:
    # Once: a second SIGTERM while the station shuts down must not cut its cleanup short.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise KeyboardInterrupt


@contextmanager
def _sigterm_interrupts() -> Iterator[None]:
    """SIGTERM unwinds like Ctrl-C, so every ``finally`` (the station's included) runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def study_state(
    config: StudyConfig, out: Path, resolve: Resolver = service_profile
) -> tuple[list[RunSpec], dict[str, RunRecord | None]]:
    """The study's runs and, per run id, its record where it finished. Raises
    StaleRunError for a run that finished under another configuration."""
    runs = expand(config, resolve)
    return runs, {r.run_id: read_done(out, r) for r in runs}


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-").lower() or "grid"


def _write_study_file(config: StudyConfig, out: Path) -> None:
    """study.yaml: the study file the results in ``out`` are of, as validated."""
    write_atomically(
        out / "study.yaml", yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
    )


def write_summary(
    config: StudyConfig, out: Path, runs: list[RunSpec], records: dict[str, RunRecord | None]
) -> list[Row]:
    """study.yaml, runs.csv, miou.png (every configuration), plots/<grid>.png (one per grid)
    and table.md, from the finished runs."""
    _write_study_file(config, out)
    finished = [rec for r in runs if (rec := records.get(r.run_id)) is not None]
    axes = [*AXES, *extra_axes(config)]
    rows = write_runs_csv(out / "runs.csv", finished, extra_axes(config))
    if not rows:
        return rows
    plot_miou(rows, axes, out / "miou.png", title=f"study {config.name}: every configuration")
    grids: dict[str, set[str]] = {}
    for run in runs:
        for grid in run.grids:
            grids.setdefault(grid, set()).add(run.config_id)
    sections = []
    last = max(int(r["mission"]) for r in rows)
    for grid, config_ids in grids.items():
        chosen = [r for r in rows if r["config_id"] in config_ids]
        if not chosen:
            continue
        picture = Path("plots") / f"{_slug(grid)}.png"
        plot_miou(chosen, axes, out / picture, title=f"{config.name}: {grid}")
        sections.append((grid, chosen, picture))
    judgements = [
        judge(
            claim.name,
            claim.better,
            claim.than,
            rows,
            mission=claim.mission or last,
            min_gain=claim.min_gain,
        )
        for claim in config.claims
    ]
    text = summary_markdown(
        rows,
        axes,
        config.missions_for_table(last),
        title=f"Study `{config.name}`",
        sections=sections,
        claims=claims_markdown(judgements) if judgements else "",
    )
    write_atomically(out / "table.md", text)
    return rows


def _run_one(config: StudyConfig, run: RunSpec, out: Path, resolve: Resolver) -> RunRecord:
    directory = fresh_run_dir(out, run)
    started = time.monotonic()
    code = code_version()  # before the flight: what it flies, whatever changes meanwhile
    profile = run_profile(config, run, resolve)
    if profile.fields != run.fields:
        raise RunFailed(
            f"the service reads run {run.run_id}'s profile otherwise than the study: "
            f"{ {k: v for k, v in profile.fields.items() if run.fields.get(k) != v} }"
        )
    with (directory / "console.log").open("w") as log:
        # The study's progress bar owns the terminal; the campaign's own display goes here.
        quiet = Console(file=log, width=120, force_terminal=False, color_system=None)
        result = run_demo(profile, directory, console=quiet, mission_seed=run.mission_seed)
    not_done = [r for r in result.rows if r.status != "done"]
    if not_done:
        raise RunFailed(
            f"mission(s) {[r.mission_index for r in not_done]} ended "
            f"{[r.status for r in not_done]}: {[r.error for r in not_done]}; see {directory}"
        )
    record = RunRecord(
        run_id=run.run_id,
        config_id=run.config_id,
        axes=dict(run.axes),
        world_seed=run.world_seed,
        repeat=run.repeat,
        mission_seed=run.mission_seed,
        profile=profile.fields,
        camera_px=profile.camera_px,
        alpha_px=profile.alpha,
        seconds=time.monotonic() - started,
        finished_at=datetime.now(UTC).isoformat(timespec="seconds"),
        class_names=result.class_names,
        history=result.history,
        campaign=[
            {
                "mission_index": r.mission_index,
                "status": r.status,
                "waypoint_frames": r.waypoint_frames,
                "in_between_frames": r.in_between_frames,
                "model_version": r.model_version,
            }
            for r in result.rows
        ],
        code=code,
    )
    if not config.keep_data:
        for name in _BULKY:
            shutil.rmtree(directory / name, ignore_errors=True)
    write_done(out, record)  # the last act: only now is the run finished
    return record


def run_study(
    config: StudyConfig,
    *,
    out: Path | None = None,
    console: Console | None = None,
    resolve: Resolver = service_profile,
    shard: tuple[int, int] | None = None,
) -> StudyOutcome:
    """Run every unfinished run of the study (of ``shard`` (K, N): every N-th from the K-th,
    so that N processes sharing ``out`` fly the grid once); returns what ran, what was kept,
    what failed. A KeyboardInterrupt (Ctrl-C, or SIGTERM) ends the current run and returns
    with ``interrupted`` set. The summary covers every run finished in ``out`` so far, the
    other shards' included (``--summary-only`` once they are all done writes the final one)."""
    console = console or Console()
    out = (out or config.results_dir()).resolve()
    out.mkdir(parents=True, exist_ok=True)
    (out / ".gitignore").write_text(_GITIGNORE)
    _write_study_file(config, out)
    runs, records = study_state(config, out, resolve)
    mine = shard_of(runs, shard)
    outcome = StudyOutcome(out=out, runs=mine)
    outcome.skipped = [r.run_id for r in mine if records[r.run_id] is not None]
    pending = [r for r in mine if records[r.run_id] is None]
    durations = [rec.seconds for rec in records.values() if rec is not None]
    part = "" if shard is None else f" (shard {shard[0]}/{shard[1]}: {len(mine)} of them)"
    console.print(
        f"study [bold]{config.name}[/bold]: {len(runs)} runs{part}, {len(outcome.skipped)} "
        f"finished before, {len(pending)} to run; results in {out}"
    )
    bars = Progress(
        SpinnerColumn(),
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        RunElapsedColumn(),
        RemainingColumn(),
        console=console,
    )
    with _sigterm_interrupts(), bars:
        task = bars.add_task(
            "runs", total=len(mine), completed=len(outcome.skipped), durations=durations
        )
        try:
            for run in pending:
                bars.update(task, description=run.run_id, run_started=time.monotonic())
                try:
                    record = _run_one(config, run, out, resolve)
                except Exception as exc:  # one failed run must not end a study of hours
                    outcome.failed[run.run_id] = str(exc)
                    bars.console.print(
                        f"[red]run {run.run_id} failed ({type(exc).__name__}): {exc}[/red]"
                    )
                    bars.update(task, advance=1, run_started=None)
                    continue
                records[run.run_id] = record
                durations.append(record.seconds)
                outcome.ran.append(run.run_id)
                bars.update(task, advance=1, run_started=None, durations=durations)
                bars.console.print(
                    f"finished {run.run_id} in {duration(record.seconds)}: final mIoU "
                    f"{100 * record.history[-1]['miou']:.1f} %"
                )
                if others := other_starts(record, records.values()):
                    bars.console.print(
                        f"[yellow]{run.run_id} started from another pretrained model than "
                        f"{len(others)} finished run(s) on world {record.world_seed} (mission "
                        f"0 differs; e.g. {others[0].run_id}): pairs with them are paired by "
                        "world, not by start. Keep the pretraining cache "
                        "(IPP_CACHE_DIR) while a study flies.[/yellow]"
                    )
                write_summary(config, out, runs, _with_others(out, runs, records))
        except KeyboardInterrupt:
            outcome.interrupted = True
            bars.console.print(
                "[yellow]interrupted: the current run's service is stopped; run the same "
                "command again to resume (finished runs are kept)[/yellow]"
            )
        bars.update(task, description="study", run_started=None)
    outcome.rows = write_summary(config, out, runs, _with_others(out, runs, records))
    return outcome


def other_starts(record: RunRecord, records: Iterable[RunRecord | None]) -> list[RunRecord]:
    """The finished runs on ``record``'s world that started from another pretrained model
    (their mission-0 results differ): pairs with them are paired by world, not by start."""
    mine = _start(record)
    if mine is None:
        return []
    return [
        other
        for other in records
        if other is not None
        and other.run_id != record.run_id
        and other.world_seed == record.world_seed
        and _start(other) not in (None, mine)
    ]


def _start(record: RunRecord) -> tuple[str, str] | None:
    first = record.history[0] if record.history else None
    if first is None or first.get("model_version") != 0:
        return None
    return start_key(first["miou"], first.get("accuracy"))


def _with_others(
    out: Path, runs: list[RunSpec], records: dict[str, RunRecord | None]
) -> dict[str, RunRecord | None]:
    """``records`` with the runs other shards have finished in ``out`` since they were read."""
    for run in runs:
        if records.get(run.run_id) is None:
            records[run.run_id] = read_done(out, run)
    return records
