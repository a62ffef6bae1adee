"""``mission-sim env | evalset | fly``: an area, its evaluation set, and missions flown over it."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from mission_sim.camera import Camera
from mission_sim.campaign import create_environment_for, fly_with_bar, progress_bars
from mission_sim.cli.common import (
    Altitude,
    CameraPx,
    EnvId,
    HalfFov,
    Token,
    Url,
    WorldDir,
    app,
    console,
    load_world_verbose,
    reports_errors,
    with_mission_spec,
)
from mission_sim.client import GroundStation
from mission_sim.evalset import EvaluationPose, upload_evaluation_set
from mission_sim.vehicle import MissionSpec


@app.command()
@reports_errors
def env(
    url: Url,
    token: Token,
    world_dir: WorldDir,
    name: Annotated[str, typer.Option("--name", help="Environment name (unique).")],
) -> None:
    """Create an environment with the world's extent and resolution (operator token)."""
    loaded = load_world_verbose(world_dir)
    with GroundStation(url, token) as client:
        created = create_environment_for(client, loaded, name)
    console.print(
        f"Environment [bold]{created['id']}[/] {created['name']!r}: "
        f"{created['rows']}x{created['cols']} cells at {created['resolution_m']} m."
    )


@app.command()
@reports_errors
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
    loaded = load_world_verbose(world_dir)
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
@reports_errors
@with_mission_spec
def fly(
    spec: MissionSpec,
    url: Url,
    token: Token,
    env_id: EnvId,
    world_dir: WorldDir,
    mission_id: Annotated[
        int | None,
        typer.Option(
            "--mission",
            help="Fly this mission (started in the console or over REST, not flown yet) "
            "instead of creating one; its own budget, altitude, camera and strategies apply.",
        ),
    ] = None,
) -> None:
    """Fly one mission (vehicle or operator token) and complete it."""
    loaded = load_world_verbose(world_dir)
    with GroundStation(url, token) as client, progress_bars(console) as bars:
        log = fly_with_bar(bars, client, env_id, loaded, spec, "flight", mission_id=mission_id)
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
        ("why it ended", log.mission.get("end_reason") or log.done_reason or "–"),
        ("retried requests", str(log.retries)),
    ):
        table.add_row(label, value)
    console.print(table)
