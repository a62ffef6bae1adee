"""``mission-sim world | dataset``: synthetic worlds, and labelled datasets cut from them."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import typer
from rich.table import Table

from mission_sim.cli.common import Style, app, console, reports_errors
from mission_sim.dataset import oblique_crops, world_crops, write_dataset
from mission_sim.world import CLASS_NAMES, generate_world, save_world
from mission_sim.world.oblique import street_class_table

View = Literal["nadir", "oblique"]


@app.command()
@reports_errors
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
@reports_errors
def dataset(
    out: Annotated[Path, typer.Option("--out", help="Directory to write the dataset to.")],
    style: Annotated[Style, typer.Option("--style", help="Look of the world.")] = "source",
    seed: Annotated[int, typer.Option("--seed", help="World seed.")] = 1007,
    size: Annotated[int, typer.Option("--size", help="World side in cells.")] = 1200,
    resolution: Annotated[float, typer.Option("--resolution", help="Metres per cell.")] = 0.3,
    crop_px: Annotated[int, typer.Option("--crop-px", help="Image side in pixels.")] = 160,
    train: Annotated[int, typer.Option("--train", min=1, help="Training images.")] = 256,
    val: Annotated[int, typer.Option("--val", min=1, help="Validation images.")] = 16,
    view: Annotated[
        View,
        typer.Option(
            "--view",
            help="nadir: crops in the area's classes; oblique: tilted views with a horizon, "
            "in a street taxonomy of their own (classes.yaml; the area's head is re-initialised).",
        ),
    ] = "nadir",
) -> None:
    """Write a labelled pretraining dataset of a synthetic world (train|val/images|labels/
    NAME.png, and classes.yaml for oblique views), for `ipp pretrain --dataset`."""
    if crop_px > size:
        raise typer.BadParameter(f"--crop-px {crop_px} is larger than the world (--size {size})")
    oblique = view == "oblique"
    with console.status(f"Cutting {train}+{val} {view} views of a {size}x{size} {style} world..."):
        crops = (oblique_crops if oblique else world_crops)(
            style=style,
            size=size,
            seed=seed,
            resolution_m=resolution,
            crop_px=crop_px,
            train=train,
            val=val,
        )
        written = write_dataset(crops, out, street_class_table() if oblique else None)
    console.print(f"{written} labelled images of {crop_px}x{crop_px} px written to {out}.")
