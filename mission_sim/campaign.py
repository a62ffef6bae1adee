"""A campaign: N missions over one area, each flown, annotated by the oracle and trained on,
with the mIoU history collected after every re-training (the paper's experiment,
docs/design.md §2).

Roles stay separate as in a real deployment: the operator token creates the area and reads
the history, the vehicle token flies, the annotator tokens label.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import httpx
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
)
from rich.table import Table

from mission_sim.bars import Progress
from mission_sim.camera import Camera
from mission_sim.client import GroundStation, JSONObject
from mission_sim.evalset import upload_evaluation_set
from mission_sim.oracle import OracleStats, run_oracle
from mission_sim.vehicle import FlightEvent, FlightLog, MissionSpec, fly_mission
from mission_sim.world import World

__all__ = [
    "CampaignRow",
    "create_environment_for",
    "progress_bars",
    "render_annotators",
    "render_table",
    "run_campaign",
    "wait_for_training",
]

FINAL_STATUSES = ("done", "failed")


@dataclass(frozen=True)
class CampaignRow:
    mission_index: int
    mission_id: int
    status: str  # the mission's final status: done | failed
    waypoint_frames: int
    in_between_frames: int
    human_pixels: int | None  # None: no evaluation row (training failed)
    pseudo_pixels: int | None
    miou: float | None
    accuracy: float | None
    model_version: int | None
    error: str | None = None


def progress_bars(console: Console | None = None) -> Progress:
    """The progress display shared by the CLI commands (plain lines where it can't draw)."""
    return Progress(
        SpinnerColumn(),
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )


def create_environment_for(client: GroundStation, world: World, name: str) -> JSONObject:
    """An area with the world's extent and cell size, so map cells and world cells agree."""
    return client.create_environment(
        name=name,
        width_m=world.width_m,
        height_m=world.height_m,
        resolution_m=world.resolution_m,
    )


def wait_for_training(
    client: GroundStation,
    mission_id: int,
    *,
    timeout_s: float,
    poll_s: float = 2.0,
    on_poll: Callable[[JSONObject], None] | None = None,
) -> JSONObject:
    """Poll the mission until training ended (``done`` or ``failed``); the final record.
    ``on_poll`` sees every record polled. Raises TimeoutError naming the status it was
    stuck in."""
    deadline = time.monotonic() + timeout_s
    while True:
        mission = client.get_mission(mission_id)
        if mission.get("status") in FINAL_STATUSES:
            return mission
        if on_poll is not None:
            on_poll(mission)
        if time.monotonic() > deadline:
            raise TimeoutError(
                f"mission {mission_id} is still {mission.get('status')!r} after {timeout_s:.0f} s;"
                " is a worker running (`ipp worker`, or `ipp serve` with its embedded worker)?"
            )
        time.sleep(poll_s)


def _history_row(history: list[JSONObject], mission_id: int) -> JSONObject | None:
    # The latest evaluation of this mission wins (a run may be retried and re-evaluated).
    rows = [r for r in history if r.get("mission_id") == mission_id]
    return rows[-1] if rows else None


def run_campaign(
    *,
    base_url: str,
    operator_token: str,
    vehicle_token: str,
    annotator_tokens: str | Sequence[str],
    world: World,
    mission_spec: MissionSpec,
    missions: int,
    env_id: int | None = None,
    env_name: str | None = None,
    n_test: int = 0,
    n_val: int = 0,
    noise_rate: float | Sequence[float] = 0.0,
    annotators: int = 1,
    seed: int = 0,
    label_timeout_s: float = 3600.0,
    training_timeout_s: float = 3600.0,
    poll_s: float = 2.0,
    console: Console | None = None,
    transport: httpx.BaseTransport | None = None,
    on_mission_done: Callable[[list[CampaignRow]], str | None] | None = None,
) -> list[CampaignRow]:
    """Fly ``missions`` missions one after another and return one row per mission.

    Without ``env_id`` an area matching the world is created (named ``env_name``) and
    ``n_test``/``n_val`` dense evaluation images are uploaded to it first. Mission k gets
    seed ``mission_spec.seed + k`` so repeated missions do not replay the same draws.
    ``on_mission_done`` gets the rows so far after each mission; what it returns is shown
    beside the campaign bar (the demo's remaining-time estimate). ``noise_rate``: one rate
    for every annotator or one per annotator; with ``mission_spec.repeat_share`` > 0 the
    annotators' quality figures (``GET /labeling/annotators``) are printed at the end."""
    if missions < 1:
        raise ValueError(f"missions must be at least 1, got {missions}")
    console = console or Console()
    operator = GroundStation(base_url, operator_token, transport=transport)
    vehicle = GroundStation(base_url, vehicle_token, transport=transport)
    rows: list[CampaignRow] = []
    try:
        if env_id is None:
            env = create_environment_for(operator, world, env_name or f"campaign-{seed}")
            env_id = int(env["id"])
            console.print(
                f"Created environment {env_id} ({env['rows']}x{env['cols']} cells "
                f"at {env['resolution_m']} m)."
            )
            if n_test or n_val:
                camera = Camera(mission_spec.camera_px, mission_spec.half_fov_deg)
                uploaded = upload_evaluation_set(
                    operator, env_id, world, camera, mission_spec.altitude_m, n_test, n_val, seed
                )
                console.print(
                    f"Uploaded {len(uploaded)} evaluation images ({n_test} test, {n_val} val)."
                )
        with progress_bars(console) as bars:
            overall = bars.add_task("campaign", total=missions, info=f"environment {env_id}")
            for k in range(missions):
                spec = dataclasses.replace(mission_spec, seed=mission_spec.seed + k)
                row = _one_mission(
                    bars,
                    operator,
                    vehicle,
                    base_url,
                    annotator_tokens,
                    world,
                    env_id,
                    spec,
                    number=k + 1,
                    of=missions,
                    noise_rate=noise_rate,
                    annotators=annotators,
                    seed=seed + k,
                    label_timeout_s=label_timeout_s,
                    training_timeout_s=training_timeout_s,
                    poll_s=poll_s,
                    transport=transport,
                )
                rows.append(row)
                miou = "–" if row.miou is None else f"{100 * row.miou:.1f} %"
                extra = on_mission_done(rows) if on_mission_done is not None else None
                info = f"last mIoU {miou}" + (f"; {extra}" if extra else "")
                bars.update(overall, advance=1, info=info)
        quality = operator.annotators() if annotators > 1 else []
    finally:
        operator.close()
        vehicle.close()
    console.print(render_table(rows, title=f"Campaign on environment {env_id}"))
    if quality:
        console.print(render_annotators(quality))
    return rows


def fly_with_bar(
    bars: Progress,
    vehicle: GroundStation,
    env_id: int,
    world: World,
    spec: MissionSpec,
    label: str,
    mission_id: int | None = None,
) -> FlightLog:
    """Fly one mission (``mission_id``: that one, else a new one of ``spec``); the bar counts
    budget seconds spent, as the service accounts them."""
    flight = bars.add_task(label, total=spec.budget_s, info="")

    def on_frame(event: FlightEvent) -> None:
        bars.update(
            flight,
            total=event.budget_s,
            completed=event.budget_s - event.budget_left_s,
            info=f"mission {event.mission_id} seq {event.seq} {event.kind}",
        )

    log = fly_mission(vehicle, env_id, world, spec, progress=on_frame, mission_id=mission_id)
    bars.update(
        flight,
        completed=log.budget_s,
        info=f"{log.waypoint_frames} waypoint + {log.in_between_frames} in-between frames",
    )
    return log


def _one_mission(
    bars: Progress,
    operator: GroundStation,
    vehicle: GroundStation,
    base_url: str,
    annotator_tokens: str | Sequence[str],
    world: World,
    env_id: int,
    spec: MissionSpec,
    *,
    number: int,
    of: int,
    noise_rate: float | Sequence[float],
    annotators: int,
    seed: int,
    label_timeout_s: float,
    training_timeout_s: float,
    poll_s: float,
    transport: httpx.BaseTransport | None,
) -> CampaignRow:
    # 1. Fly: the bar counts budget seconds spent, as the service accounts them.
    log = fly_with_bar(bars, vehicle, env_id, world, spec, f"{number}/{of} flight")

    # 2. Label: the oracle answers every task of this mission.
    tasks = int(log.mission.get("tasks", 0))
    labelling = bars.add_task(f"{number}/{of} labels", total=max(tasks, 1), info="")

    def on_task(delta: OracleStats) -> None:
        bars.update(labelling, advance=delta.tasks, info=f"{delta.answers} answers")

    if log.mission.get("status") == "labelling":
        stats = run_oracle(
            base_url,
            annotator_tokens,
            world,
            noise_rate=noise_rate,
            annotators=annotators,
            rng_seed=seed,
            stop_when_idle=False,
            mission_id=log.mission_id,
            idle_poll_s=min(poll_s, 1.0),
            timeout_s=label_timeout_s,
            progress=on_task,
            transport=transport,
        )
        info = f"{stats.answers} answers, {stats.unsure} unsure, {stats.masks} masks"
    else:
        info = "no tasks"
    bars.update(labelling, completed=max(tasks, 1), info=info)

    # 3. Train: the service's worker re-trains and evaluates; we only watch.
    mission = _watch_training(
        bars,
        operator,
        env_id,
        log.mission_id,
        f"{number}/{of} training",
        timeout_s=training_timeout_s,
        poll_s=poll_s,
    )
    # 4. Collect the evaluation of the model trained after this mission.
    history = _history_row(operator.history(env_id), log.mission_id)
    return CampaignRow(
        mission_index=int(mission.get("index", number)),
        mission_id=log.mission_id,
        status=str(mission["status"]),
        waypoint_frames=log.waypoint_frames,
        in_between_frames=log.in_between_frames,
        human_pixels=None if history is None else int(history["human_pixels"]),
        pseudo_pixels=None if history is None else int(history["pseudo_pixels"]),
        miou=None if history is None else float(history["miou"]),
        accuracy=None if history is None else float(history["accuracy"]),
        model_version=None if history is None else int(history["model_version"]),
        error=mission.get("error"),
    )


def _watch_training(
    bars: Progress,
    operator: GroundStation,
    env_id: int,
    mission_id: int,
    label: str,
    *,
    timeout_s: float,
    poll_s: float,
) -> JSONObject:
    """Follow the mission's training run on a progress bar until the mission is through."""
    training = bars.add_task(label, total=None, info="")

    def on_poll(mission: JSONObject) -> None:
        runs = [r for r in operator.list_training_runs(env_id) if r.get("mission_id") == mission_id]
        if runs:
            run = runs[-1]
            shown = ", ".join(
                f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                for k, v in run.get("progress", {}).items()
            )
            bars.update(training, info=f"run {run['id']} {run['status']} {shown}".strip())
        else:
            bars.update(training, info=str(mission.get("status")))

    mission = wait_for_training(
        operator, mission_id, timeout_s=timeout_s, poll_s=poll_s, on_poll=on_poll
    )
    bars.update(training, total=1, completed=1, info=str(mission["status"]))
    return mission


def render_table(rows: Sequence[CampaignRow], *, title: str = "Campaign") -> Table:
    table = Table(title=title)
    for name in (
        "mission",
        "waypoint frames",
        "human pixels",
        "pseudo pixels",
        "mIoU",
        "accuracy",
        "model",
        "status",
    ):
        table.add_column(name, justify="left" if name == "status" else "right")

    def pct(value: float | None) -> str:
        return "–" if value is None else f"{100 * value:.1f} %"

    def count(value: int | None) -> str:
        return "–" if value is None else f"{value:,}"

    for r in rows:
        status = r.status if r.error is None else f"{r.status}: {r.error[:60]}"
        table.add_row(
            str(r.mission_index),
            str(r.waypoint_frames),
            count(r.human_pixels),
            count(r.pseudo_pixels),
            pct(r.miou),
            pct(r.accuracy),
            "–" if r.model_version is None else f"v{r.model_version}",
            status,
        )
    return table


def render_annotators(quality: Sequence[JSONObject]) -> Table:
    """``GET /labeling/annotators`` as a table: who answered how much, how fast, how often
    unsure, and how often with the majority where a query was asked of several."""
    table = Table(title="Annotators")
    for name in ("annotator", "answers", "per min", "unsure", "repeated", "agreement"):
        table.add_column(name, justify="left" if name == "annotator" else "right")
    for q in quality:
        rate, agreement = q.get("answers_per_minute"), q.get("agreement")
        table.add_row(
            f"{q['name']} ({q['principal_id']})",
            f"{q['answers']:,}",
            "–" if rate is None else f"{rate:,.0f}",
            f"{100 * q['unsure_share']:.1f} %",
            f"{q['repeated_queries']:,}",
            "–" if agreement is None else f"{100 * agreement:.1f} %",
        )
    return table
