"""``mission-sim campaign``: N missions flown, annotated and re-trained in a row."""

from __future__ import annotations

from typing import Annotated

import typer

from mission_sim.campaign import run_campaign
from mission_sim.cli.common import (
    Annotators,
    Noise,
    Url,
    WorldDir,
    app,
    console,
    errors,
    load_world_verbose,
    parse_noise,
    reports_errors,
    with_mission_spec,
)
from mission_sim.vehicle import MissionSpec


@app.command()
@reports_errors
@with_mission_spec
def campaign(
    spec: MissionSpec,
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
    noise: Noise = "0",
    annotators: Annotators = 1,
    training_timeout: Annotated[
        float, typer.Option("--training-timeout", help="Seconds to wait for each training.")
    ] = 3600.0,
) -> None:
    """Fly N missions, annotate each with the oracle, wait for each re-training, and print
    the mIoU history."""
    rates = parse_noise(noise)
    loaded = load_world_verbose(world_dir)
    rows = run_campaign(
        base_url=url,
        operator_token=operator_token,
        vehicle_token=vehicle_token,
        annotator_tokens=annotator_token,
        world=loaded,
        mission_spec=spec,
        missions=missions,
        env_id=env_id,
        env_name=name or f"{world_dir.name}-{spec.seed}",
        n_test=n_test,
        n_val=n_val,
        noise_rate=rates,
        annotators=annotators,
        seed=spec.seed,
        training_timeout_s=training_timeout,
        console=console,
    )
    failed = [r for r in rows if r.status != "done"]
    if failed:
        errors.print(f"[yellow]{len(failed)} of {len(rows)} trainings failed.[/]")
        raise typer.Exit(1)
