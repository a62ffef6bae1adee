"""``mission-sim annotate``: the oracle annotator answering labelling tasks."""

from __future__ import annotations

from typing import Annotated

import typer

from mission_sim.campaign import progress_bars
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
)
from mission_sim.oracle import OracleStats, run_oracle


@app.command()
@reports_errors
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
    noise: Noise = "0",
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
    rates = parse_noise(noise)
    if annotators > len(set(token)):
        errors.print(
            f"[yellow]{annotators} annotators share {len(set(token))} token(s); threads with "
            "the same token take turns. Pass --token once per annotator for parallel work.[/]"
        )
    loaded = load_world_verbose(world_dir)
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
            noise_rate=rates,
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
