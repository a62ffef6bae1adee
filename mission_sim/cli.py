"""``mission-sim``: make worlds, fly missions, annotate as an oracle, run whole campaigns.

Every command that talks to the service takes ``--url`` and bearer token(s); tokens can also
come from the environment (``MISSION_SIM_TOKEN`` and friends) to keep them out of shell
history. Exit status: 0 done, 1 the service refused or could not be reached, 2 bad input.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Literal, ParamSpec, TypeVar

import httpx
import typer
from rich.console import Console
from rich.table import Table

from mission_sim.camera import Camera
from mission_sim.campaign import create_environment_for, progress_bars, run_campaign
from mission_sim.client import GroundStation, ServiceError
from mission_sim.dataset import world_crops, write_dataset
from mission_sim.evalset import EvaluationPose, upload_evaluation_set
from mission_sim.oracle import OracleStats, run_oracle
from mission_sim.vehicle import (
    FlightEvent,
    HumanStrategy,
    MissionSpec,
    Planner,
    PseudoStrategy,
    fly_mission,
)
from mission_sim.world import CLASS_NAMES, World, WorldError, generate_world, load_world, save_world

__all__ = ["app", "main"]

app = typer.Typer(
    name="mission-sim",
    help="A simulated UAV, an oracle annotator and campaigns against the ground station.",
    no_args_is_help=True,
    add_completion=False,
)
console = Console()
errors = Console(stderr=True)

P = ParamSpec("P")
R = TypeVar("R")

Style = Literal["target", "source"]

# ---------------------------------------------------------------- shared options
Url = Annotated[
    str, typer.Option("--url", envvar="MISSION_SIM_URL", help="Base URL of the ground station.")
]
Token = Annotated[
    str,
    typer.Option("--token", envvar="MISSION_SIM_TOKEN", help="Bearer token.", show_default=False),
]
WorldDir = Annotated[
    Path,
    typer.Option(
        "--world",
        help="A world directory written by `mission-sim world`.",
        exists=True,
        file_okay=False,
    ),
]
EnvId = Annotated[int, typer.Option("--env", help="Environment (area) id.")]
PlannerOpt = Annotated[Planner, typer.Option("--planner", help="Where to fly next.")]
Budget = Annotated[float, typer.Option("--budget", help="Flight-time budget in seconds.")]
Altitude = Annotated[float, typer.Option("--altitude", help="Altitude in metres.")]
CameraPx = Annotated[int, typer.Option("--camera-px", help="Image side in pixels.")]
HalfFov = Annotated[float, typer.Option("--half-fov", help="Half field of view in degrees.")]
VMax = Annotated[float, typer.Option("--v-max", help="Maximum speed, m/s.")]
AMax = Annotated[float, typer.Option("--a-max", help="Maximum acceleration, m/s².")]
Spacing = Annotated[
    float, typer.Option("--spacing", help="Metres between in-between images along a segment.")
]
HumanStrategyOpt = Annotated[
    HumanStrategy, typer.Option("--human-strategy", help="Human pixel selection.")
]
PseudoStrategyOpt = Annotated[
    PseudoStrategy, typer.Option("--pseudo-strategy", help="Pseudo label selection.")
]
HumanAlpha = Annotated[
    int | None, typer.Option("--human-alpha", help="Human pixels per image (service default).")
]
PseudoAlpha = Annotated[
    int | None, typer.Option("--pseudo-alpha", help="Pseudo pixels per image (service default).")
]
Seed = Annotated[int, typer.Option("--seed", help="Seed of the mission's random draws.")]
Noise = Annotated[
    float, typer.Option("--noise", min=0.0, max=1.0, help="Probability of a wrong answer.")
]
Annotators = Annotated[int, typer.Option("--annotators", min=1, help="Concurrent annotators.")]


def _mission_spec(
    planner: Planner,
    budget: float,
    altitude: float,
    camera_px: int,
    half_fov: float,
    v_max: float,
    a_max: float,
    spacing: float,
    human_strategy: HumanStrategy,
    pseudo_strategy: PseudoStrategy,
    human_alpha: int | None,
    pseudo_alpha: int | None,
    seed: int,
) -> MissionSpec:
    return MissionSpec(
        planner=planner,
        budget_s=budget,
        altitude_m=altitude,
        camera_px=camera_px,
        half_fov_deg=half_fov,
        v_max=v_max,
        a_max=a_max,
        capture_spacing_m=spacing,
        human_strategy=human_strategy,
        pseudo_strategy=pseudo_strategy,
        human_alpha=human_alpha,
        pseudo_alpha=pseudo_alpha,
        seed=seed,
    )


def _load(world_dir: Path) -> World:
    world = load_world(world_dir)
    console.print(
        f"World {world_dir}: {world.height}x{world.width} cells at {world.resolution_m} m "
        f"({world.height_m:.0f} m x {world.width_m:.0f} m, style {world.style})."
    )
    return world


def _reports_errors(command: Callable[P, R]) -> Callable[P, R]:
    """Turn the expected failures into one clear line and an exit status, not a traceback."""

    @functools.wraps(command)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return command(*args, **kwargs)
        except ServiceError as exc:
            errors.print(f"[bold red]The service refused:[/] {exc}")
            for note in getattr(exc, "__notes__", []):
                errors.print(f"  {note}")
            raise typer.Exit(1) from exc
        except httpx.HTTPError as exc:
            errors.print(f"[bold red]Cannot talk to the service:[/] {type(exc).__name__}: {exc}")
            raise typer.Exit(1) from exc
        except (WorldError, ValueError) as exc:
            errors.print(f"[bold red]Bad input:[/] {exc}")
            raise typer.Exit(2) from exc
        except TimeoutError as exc:
            errors.print(f"[bold red]Gave up waiting:[/] {exc}")
            raise typer.Exit(1) from exc

    return wrapper


# ---------------------------------------------------------------- commands
@app.command()
@_reports_errors
def world(
    out: Annotated[Path, typer.Option("--out", help="Directory to write the world to.")],
    seed: Annotated[int, typer.Option("--seed", help="World seed.")] = 0,
    style: Annotated[Style, typer.Option("--style", help="Look of the world.")] = "target",
    size: Annotated[int, typer.Option("--size", help="Side in cells.")] = 2000,
    resolution: Annotated[float, typer.Option("--resolution", help="Metres per cell.")] = 0.15,
) -> None:
    """Generate a synthetic world (RGB orthomosaic + exact labels) and save it."""
    with console.status(f"Generating a {size}x{size} {style} world (seed {seed})..."):
        made = generate_world(size=size, seed=seed, style=style, resolution_m=resolution)
        meta = save_world(made, out)
    table = Table(title=f"World {out}")
    table.add_column("class")
    table.add_column("share", justify="right")
    for class_id, share in sorted(made.class_mix().items()):
        table.add_row(CLASS_NAMES[class_id], f"{100 * share:.1f} %")
    console.print(table)
    console.print(
        f"{meta['height']}x{meta['width']} cells at {meta['resolution_m']} m = "
        f"{made.height_m:.0f} m x {made.width_m:.0f} m."
    )


@app.command()
@_reports_errors
def dataset(
    out: Annotated[Path, typer.Option("--out", help="Directory to write the dataset to.")],
    style: Annotated[Style, typer.Option("--style", help="Look of the world.")] = "source",
    seed: Annotated[int, typer.Option("--seed", help="World seed.")] = 1007,
    size: Annotated[int, typer.Option("--size", help="World side in cells.")] = 1200,
    resolution: Annotated[float, typer.Option("--resolution", help="Metres per cell.")] = 0.3,
    crop_px: Annotated[int, typer.Option("--crop-px", help="Image side in pixels.")] = 160,
    train: Annotated[int, typer.Option("--train", min=1, help="Training images.")] = 256,
    val: Annotated[int, typer.Option("--val", min=1, help="Validation images.")] = 16,
) -> None:
    """Write a labelled pretraining dataset of random crops of a synthetic world
    (train|val/images|labels/NAME.png), for `ipp pretrain --dataset`."""
    if crop_px > size:
        raise typer.BadParameter(f"--crop-px {crop_px} is larger than the world (--size {size})")
    with console.status(f"Cutting {train}+{val} crops of a {size}x{size} {style} world..."):
        crops = world_crops(
            style=style,
            size=size,
            seed=seed,
            resolution_m=resolution,
            crop_px=crop_px,
            train=train,
            val=val,
        )
        written = write_dataset(crops, out)
    console.print(f"{written} labelled images of {crop_px}x{crop_px} px written to {out}.")


@app.command()
@_reports_errors
def env(
    url: Url,
    token: Token,
    world_dir: WorldDir,
    name: Annotated[str, typer.Option("--name", help="Environment name (unique).")],
) -> None:
    """Create an environment with the world's extent and resolution (operator token)."""
    loaded = _load(world_dir)
    with GroundStation(url, token) as client:
        created = create_environment_for(client, loaded, name)
    console.print(
        f"Environment [bold]{created['id']}[/] {created['name']!r}: "
        f"{created['rows']}x{created['cols']} cells at {created['resolution_m']} m."
    )


@app.command()
@_reports_errors
def fly(
    url: Url,
    token: Token,
    env_id: EnvId,
    world_dir: WorldDir,
    planner: PlannerOpt = "frontier",
    budget: Budget = 1800.0,
    altitude: Altitude = 30.0,
    camera_px: CameraPx = 400,
    half_fov: HalfFov = 45.0,
    v_max: VMax = 2.0,
    a_max: AMax = 2.0,
    spacing: Spacing = 20.0,
    human_strategy: HumanStrategyOpt = "impurity_random",
    pseudo_strategy: PseudoStrategyOpt = "uncertainty_random",
    human_alpha: HumanAlpha = None,
    pseudo_alpha: PseudoAlpha = None,
    seed: Seed = 0,
) -> None:
    """Fly one mission (vehicle or operator token) and complete it."""
    spec = _mission_spec(
        planner,
        budget,
        altitude,
        camera_px,
        half_fov,
        v_max,
        a_max,
        spacing,
        human_strategy,
        pseudo_strategy,
        human_alpha,
        pseudo_alpha,
        seed,
    )
    loaded = _load(world_dir)
    with GroundStation(url, token) as client, progress_bars(console) as bars:
        task = bars.add_task("flight", total=budget, info="")

        def on_frame(event: FlightEvent) -> None:
            bars.update(
                task,
                completed=event.budget_s - event.budget_left_s,
                info=f"mission {event.mission_id} seq {event.seq} {event.kind}",
            )

        log = fly_mission(client, env_id, loaded, spec, progress=on_frame)
        bars.update(task, completed=budget)
    table = Table(title=f"Mission {log.mission_id}", show_header=False)
    table.add_column("")
    table.add_column("", justify="right")
    for label, value in (
        ("status", str(log.mission.get("status"))),
        ("waypoints", str(len(log.waypoints))),
        ("waypoint frames", str(log.waypoint_frames)),
        ("in-between frames", str(log.in_between_frames)),
        ("budget used", f"{log.budget_used_s:.1f} s of {log.budget_s:.0f} s"),
        ("labelling tasks", str(log.mission.get("tasks", "–"))),
        ("why it ended", log.done_reason or "–"),
        ("retried requests", str(log.retries)),
    ):
        table.add_row(label, value)
    console.print(table)


@app.command()
@_reports_errors
def annotate(
    url: Url,
    world_dir: WorldDir,
    token: Annotated[
        list[str],
        typer.Option(
            "--token",
            envvar="MISSION_SIM_ANNOTATOR_TOKEN",
            help="Annotator token; repeat for one per annotator.",
        ),
    ],
    oracle: Annotated[
        bool, typer.Option("--oracle", help="Answer from the world's ground truth.")
    ] = False,
    noise: Noise = 0.0,
    annotators: Annotators = 1,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the label noise.")] = 0,
    mission: Annotated[
        int | None,
        typer.Option("--mission", help="Keep answering until this mission's tasks are done."),
    ] = None,
    wait: Annotated[
        bool, typer.Option("--wait", help="Keep polling when idle (stop with Ctrl-C).")
    ] = False,
    timeout: Annotated[
        float | None, typer.Option("--timeout", help="Stop after this many seconds.")
    ] = None,
) -> None:
    """Lease labelling tasks and answer them (annotator tokens)."""
    if not oracle:
        raise typer.BadParameter("only the ground-truth oracle exists; pass --oracle")
    if annotators > len(set(token)):
        errors.print(
            f"[yellow]{annotators} annotators share {len(set(token))} token(s); threads with "
            "the same token take turns. Pass --token once per annotator for parallel work.[/]"
        )
    loaded = _load(world_dir)
    with progress_bars(console) as bars:
        task = bars.add_task("tasks", total=None, info="")
        answers = 0

        def on_task(delta: OracleStats) -> None:
            nonlocal answers
            answers += delta.answers
            bars.update(task, advance=delta.tasks, info=f"{answers} answers")

        stats = run_oracle(
            url,
            token,
            loaded,
            noise_rate=noise,
            annotators=annotators,
            rng_seed=seed,
            stop_when_idle=not wait and mission is None,
            mission_id=mission,
            timeout_s=timeout,
            progress=on_task,
        )
    console.print(
        f"Answered {stats.tasks} task(s): {stats.answers} pixel answers ({stats.unsure} unsure, "
        f"{stats.noisy} deliberately wrong), {stats.masks} dense mask(s); "
        f"{stats.lost_leases} lease(s) lost to others."
    )


@app.command()
@_reports_errors
def evalset(
    url: Url,
    token: Token,
    env_id: EnvId,
    world_dir: WorldDir,
    altitude: Altitude = 30.0,
    camera_px: CameraPx = 400,
    half_fov: HalfFov = 45.0,
    n_test: Annotated[int, typer.Option("--test", min=0, help="Test images.")] = 20,
    n_val: Annotated[int, typer.Option("--val", min=0, help="Validation images.")] = 10,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the poses.")] = 0,
) -> None:
    """Upload dense evaluation images (test and val) at random poses (operator token)."""
    loaded = _load(world_dir)
    camera = Camera(camera_px, half_fov)
    with GroundStation(url, token) as client, progress_bars(console) as bars:
        task = bars.add_task("evaluation images", total=n_test + n_val, info="")

        def on_image(item: EvaluationPose) -> None:
            bars.update(task, advance=1, info=item.split)

        uploaded = upload_evaluation_set(
            client, env_id, loaded, camera, altitude, n_test, n_val, seed, progress=on_image
        )
    console.print(
        f"Uploaded {len(uploaded)} images to environment {env_id} ({n_test} test, {n_val} val)."
    )


@app.command()
@_reports_errors
def campaign(
    url: Url,
    world_dir: WorldDir,
    operator_token: Annotated[
        str, typer.Option("--operator-token", envvar="MISSION_SIM_OPERATOR_TOKEN")
    ],
    vehicle_token: Annotated[
        str, typer.Option("--vehicle-token", envvar="MISSION_SIM_VEHICLE_TOKEN")
    ],
    annotator_token: Annotated[
        list[str],
        typer.Option(
            "--annotator-token",
            envvar="MISSION_SIM_ANNOTATOR_TOKEN",
            help="Repeat for one per annotator.",
        ),
    ],
    missions: Annotated[int, typer.Option("--missions", min=1, help="Missions to fly.")] = 10,
    env_id: Annotated[
        int | None, typer.Option("--env", help="Use this environment instead of creating one.")
    ] = None,
    name: Annotated[
        str | None, typer.Option("--name", help="Name of the environment to create.")
    ] = None,
    n_test: Annotated[
        int, typer.Option("--test", min=0, help="Test images (new environment only).")
    ] = 20,
    n_val: Annotated[
        int, typer.Option("--val", min=0, help="Validation images (new environment only).")
    ] = 10,
    noise: Noise = 0.0,
    annotators: Annotators = 1,
    training_timeout: Annotated[
        float, typer.Option("--training-timeout", help="Seconds to wait for each training.")
    ] = 3600.0,
    planner: PlannerOpt = "frontier",
    budget: Budget = 1800.0,
    altitude: Altitude = 30.0,
    camera_px: CameraPx = 400,
    half_fov: HalfFov = 45.0,
    v_max: VMax = 2.0,
    a_max: AMax = 2.0,
    spacing: Spacing = 20.0,
    human_strategy: HumanStrategyOpt = "impurity_random",
    pseudo_strategy: PseudoStrategyOpt = "uncertainty_random",
    human_alpha: HumanAlpha = None,
    pseudo_alpha: PseudoAlpha = None,
    seed: Seed = 0,
) -> None:
    """Fly N missions, annotate each with the oracle, wait for each re-training, and print
    the mIoU history."""
    spec = _mission_spec(
        planner,
        budget,
        altitude,
        camera_px,
        half_fov,
        v_max,
        a_max,
        spacing,
        human_strategy,
        pseudo_strategy,
        human_alpha,
        pseudo_alpha,
        seed,
    )
    loaded = _load(world_dir)
    rows = run_campaign(
        base_url=url,
        operator_token=operator_token,
        vehicle_token=vehicle_token,
        annotator_tokens=annotator_token,
        world=loaded,
        mission_spec=spec,
        missions=missions,
        env_id=env_id,
        env_name=name or f"{world_dir.name}-{seed}",
        n_test=n_test,
        n_val=n_val,
        noise_rate=noise,
        annotators=annotators,
        seed=seed,
        training_timeout_s=training_timeout,
        console=console,
    )
    failed = [r for r in rows if r.status != "done"]
    if failed:
        errors.print(f"[yellow]{len(failed)} of {len(rows)} trainings failed.[/]")
        raise typer.Exit(1)


def main() -> None:
    """Console-script entry point (``mission-sim``)."""
    app()
