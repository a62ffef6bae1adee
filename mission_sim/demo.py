"""``ipp demo``: the whole loop on the embedded default, from nothing to a report.

Driven from the vehicle side, as an operator and a vehicle would drive a real ground
station: ``ipp`` commands (profile, migrations, tokens, the history plot) and ``ipp serve``
as a child process, everything else over REST. Target world → a source-style pretraining
dataset uploaded and pretrained on (cached by its content) → evaluation set → N missions
flown with the frontier planner → oracle annotation → re-training after each mission → the
per-mission table and a report folder with the mIoU plot and the maps of every mission.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, cast

import typer
from rich.console import Console
from rich.progress import BarColumn, TextColumn, TimeElapsedColumn

from mission_sim.bars import Progress
from mission_sim.camera import Camera
from mission_sim.campaign import CampaignRow, run_campaign
from mission_sim.client import GroundStation, JSONObject
from mission_sim.dataset import oblique_crops, upload_dataset, world_crops, write_dataset
from mission_sim.eta import MissionClock, estimate_remaining_s, format_duration
from mission_sim.evalset import upload_evaluation_set
from mission_sim.oracle import noise_rates
from mission_sim.report import budget_line, write_report
from mission_sim.station import StationError, ipp, running_service
from mission_sim.vehicle import MissionSpec, Planner
from mission_sim.world import StyleName, World, generate_world, save_world
from mission_sim.world.oblique import street_class_table

ROLES = ("operator", "vehicle", "annotator")


class Budget(StrEnum):
    """The service's training budgets (``ipp profile show --budget``)."""

    fast = "fast"
    full = "full"


@dataclass(frozen=True)
class DemoProfile:
    """The profile fields the vehicle side needs, as ``ipp profile show`` prints them."""

    name: str
    world_size_px: int
    resolution_m: float
    world_seed: int
    source_seed: int
    world_style: str
    pretraining_view: str
    camera_px: int
    half_fov_deg: float
    v_max: float
    a_max: float
    budget_s: float
    capture_spacing_m: float
    planner: Planner
    step_px: int
    c_u: float
    missions: int
    model_width: str
    mc_samples: int
    human_strategy: str
    pseudo_strategy: str
    beta: float
    eval_test_images: int
    eval_val_images: int
    altitude_m: float
    alpha: int
    training_budget: str  # fast | full: ``fields`` hold the budgets it resolved to
    fields: dict[str, Any]

    @classmethod
    def from_show(cls, shown: dict[str, Any]) -> DemoProfile:
        fields = shown["profile"]
        values = {
            **fields,
            "altitude_m": shown["altitude_m"],
            "alpha": shown["alpha"],
            "training_budget": shown["training_budget"],
        }
        names = {f.name for f in dataclasses.fields(cls)} - {"fields"}
        return cls(**{k: values[k] for k in names}, fields=fields)

    def mission_spec(self) -> MissionSpec:
        return MissionSpec(
            planner=self.planner,
            budget_s=self.budget_s,
            altitude_m=self.altitude_m,
            camera_px=self.camera_px,
            half_fov_deg=self.half_fov_deg,
            v_max=self.v_max,
            a_max=self.a_max,
            capture_spacing_m=self.capture_spacing_m,
            human_strategy=self.human_strategy,  # type: ignore[arg-type]
            pseudo_strategy=self.pseudo_strategy,  # type: ignore[arg-type]
            human_alpha=self.alpha,
            human_beta=self.beta,
            pseudo_alpha=self.alpha,
            pseudo_beta=self.beta,
            step_px=self.step_px,
            c_u=self.c_u,
        )


@dataclass(frozen=True)
class DemoResult:
    rows: list[CampaignRow]
    report: Path
    seconds: float
    history: list[JSONObject]  # the area's evaluations (GET .../history), pretrained first
    class_names: dict[str, str]  # real class id (as in per_class_iou) -> name, void left out


def resolve_profile(
    name: str,
    *,
    config: Path | None = None,
    missions: int | None = None,
    budget: Budget | str = Budget.fast,
) -> DemoProfile:
    """The service's own reading of a preset and its overrides under a training budget
    (``ipp profile show``)."""
    args = ["profile", "show", "--profile", name, "--budget", str(Budget(budget))]
    if config is not None:
        args += ["--config", str(config)]
    if missions is not None:
        args += ["--missions", str(missions)]
    return DemoProfile.from_show(json.loads(ipp(args, {})))


def _pretrain(
    client: GroundStation, env_id: int, dataset: Path, console: Console, profile: DemoProfile
) -> int | None:
    """Upload the pretraining dataset, queue version 0 and follow it, with the time left;
    the service's worker runs it, from its cache when this dataset was pretrained on before.
    Returns the pretraining step cap it ran to (None when it came from the cache)."""
    with console.status("uploading the pretraining dataset"):
        upload_dataset(client, env_id, dataset)
    run_id = int(client.queue_pretraining(env_id)["id"])
    retrain_epochs = int(profile.fields.get("max_epochs") or 0)
    step_cap: int | None = None
    with Progress(
        TextColumn("[bold]pretraining[/bold] {task.description}"),
        BarColumn(),
        TimeElapsedColumn(),
        console=console,
        line_prefix="pretraining",
    ) as bars:
        bar = bars.add_task("queued", total=None)
        while True:
            run = client.get_pretraining_run(run_id)
            status, info = run["status"], run["progress"]
            if status in ("succeeded", "failed", "cancelled"):
                break
            text = status
            step, max_steps = info.get("step"), info.get("max_steps")
            if step is not None and max_steps:
                step_cap = int(max_steps)
                miou = info.get("val_miou")
                left = estimate_remaining_s(
                    missions_left=profile.missions,
                    steps_done=int(step),
                    max_steps=int(max_steps),
                    elapsed_s=float(info.get("elapsed_s") or 0.0),
                    retrain_epochs=retrain_epochs,
                )
                text = (
                    f"step {step}/{max_steps}"
                    + (f", val mIoU {100 * miou:.1f} %" if miou is not None else "")
                    + f"; demo done in {format_duration(left)} (at most)"
                )
                bars.update(bar, total=int(max_steps), completed=int(step))
            elif info.get("stage"):
                text = f"{status}: {info['stage']}"
            bars.update(bar, description=text)
            time.sleep(0.5)
    if status != "succeeded":
        raise StationError(f"pretraining {status}: {run['error']}")
    return step_cap


def _prepare(profile: DemoProfile, out: Path, console: Console) -> tuple[World, Path]:
    """The world the missions fly over and the source-style pretraining dataset: nadir crops
    in the area's classes, or oblique views in a taxonomy of their own."""
    with console.status(f"generating the {profile.world_style} world and the pretraining dataset"):
        world = generate_world(
            size=profile.world_size_px,
            seed=profile.world_seed,
            style=cast(StyleName, profile.world_style),
            resolution_m=profile.resolution_m,
        )
        save_world(world, out / "world")
        dataset = out / "pretraining-dataset"
        shutil.rmtree(dataset, ignore_errors=True)
        oblique = profile.pretraining_view == "oblique"
        crops = (oblique_crops if oblique else world_crops)(
            style="source",
            size=profile.world_size_px,
            seed=profile.source_seed,
            resolution_m=profile.resolution_m,
            crop_px=profile.camera_px,
        )
        write_dataset(crops, dataset, street_class_table() if oblique else None)
    return world, dataset


def _station_env(profile: DemoProfile, out: Path, keep_data: bool) -> dict[str, str]:
    """A fresh SQLite data dir, and the service running exactly this profile."""
    data_dir = out / "data"
    if data_dir.exists() and not keep_data:
        shutil.rmtree(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    (out / "profile.json").write_text(json.dumps(profile.fields, indent=2))
    return {
        "IPP_DATA_DIR": str(data_dir),
        "IPP_PROFILE": profile.name,
        "IPP_PROFILE_FILE": str(out / "profile.json"),
        "IPP_TRAINING_BUDGET": profile.training_budget,
        "IPP_EMBEDDED_WORKER": "true",
    }


def _token(station_env: dict[str, str], role: str, name: str) -> str:
    made = ipp(["token", "create", "--role", role, "--name", name], station_env)
    return made.strip().splitlines()[-1]


def _tokens(station_env: dict[str, str], annotators: int = 1) -> dict[str, list[str]]:
    """One operator and one vehicle token, and one token per annotator."""
    ipp(["db", "upgrade"], station_env)
    tokens = {role: [_token(station_env, role, f"demo-{role}")] for role in ROLES}
    tokens["annotator"] += [
        _token(station_env, "annotator", f"demo-annotator-{i + 1}") for i in range(1, annotators)
    ]
    return tokens


def run_demo(
    profile: DemoProfile | str,
    out: Path,
    *,
    console: Console | None = None,
    keep_data: bool = False,
    mission_seed: int = 0,
    annotators: int = 1,
    noise: float | Sequence[float] = 0.0,
    repeat_share: float | None = None,
) -> DemoResult:
    """The demo; ``annotators`` oracle annotators (one token each) with ``noise`` (one rate,
    or one per annotator), on missions with ``repeat_share`` (None: the profile's). With
    several annotators their quality figures are written to ``annotators.json``."""
    console = console or Console()
    started = time.monotonic()
    profile = resolve_profile(profile) if isinstance(profile, str) else profile
    out = out.resolve()
    station_env = _station_env(profile, out, keep_data)
    world, dataset = _prepare(profile, out, console)
    all_tokens = _tokens(station_env, annotators)
    tokens = {role: made[0] for role, made in all_tokens.items()}
    console.print(
        f"service data in {station_env['IPP_DATA_DIR']}; operator token {tokens['operator']}",
        soft_wrap=True,  # a token split over two lines can't be copied
    )
    with running_service(station_env, out / "service.log") as url:
        console.print(f"service running at {url} (docs at {url}/docs)")
        with GroundStation(url, tokens["operator"]) as operator:
            env = operator.create_environment(
                name="demo",
                width_m=world.width_m,
                height_m=world.height_m,
                resolution_m=world.resolution_m,
            )
            env_id = int(env["id"])
            with console.status("uploading the evaluation set"):
                upload_evaluation_set(
                    operator,
                    env_id,
                    world,
                    Camera(profile.camera_px, profile.half_fov_deg),
                    profile.altitude_m,
                    profile.eval_test_images,
                    profile.eval_val_images,
                    seed=profile.world_seed,
                )
            phase = time.monotonic()
            budgets = budget_line(profile, _pretrain(operator, env_id, dataset, console, profile))
            phases = {"setup": phase - started, "pretraining": time.monotonic() - phase}
            console.print(f"pretraining took {phases['pretraining']:.0f} s. {budgets}")
            phase = time.monotonic()
            clock = MissionClock(profile.missions, console)
            rows = run_campaign(
                base_url=url,
                operator_token=tokens["operator"],
                vehicle_token=tokens["vehicle"],
                annotator_tokens=all_tokens["annotator"],
                world=world,
                mission_spec=dataclasses.replace(
                    profile.mission_spec(), seed=mission_seed, repeat_share=repeat_share
                ),
                missions=profile.missions,
                env_id=env_id,
                noise_rate=noise,
                annotators=annotators,
                console=console,
                training_timeout_s=3600.0,
                poll_s=1.0,
                on_mission_done=clock,
            )
            phases["missions"] = time.monotonic() - phase
            phases.update({f"mission {i + 1}": s for i, s in enumerate(clock.seconds)})
            seconds = time.monotonic() - started
            report = write_report(
                out, operator, env_id, rows, station_env, profile, seconds, budgets, world
            )
            history = operator.history(env_id)
            if annotators > 1:
                quality = operator.annotators()
                (out / "annotators.json").write_text(json.dumps(quality, indent=2))
            class_names = {
                str(c["id"]): str(c["name"]) for c in env["classes"] if c["id"] != env["void_id"]
            }
    (out / "phases.json").write_text(json.dumps({**phases, "total": seconds}, indent=2))
    console.print(
        f"report: {report}  ({seconds / 60:.1f} min: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in phases.items())
        + ")"
    )
    return DemoResult(rows, report, seconds, history, class_names)


def demo_command(
    profile: Annotated[str, typer.Option(help="tiny | quick | paper")] = "quick",
    missions: Annotated[int | None, typer.Option(help="Missions to fly")] = None,
    out: Annotated[Path, typer.Option(help="Report folder")] = Path("demo-out"),
    config: Annotated[Path | None, typer.Option(help="YAML/TOML file of profile fields")] = None,
    budget: Annotated[
        Budget,
        typer.Option(
            help="Training budget: fast (quick: 3/8 of the pretraining steps, epochs and "
            "patience; within 10 minutes on a slow 2-core machine) or full"
        ),
    ] = Budget.fast,
    annotators: Annotated[
        int, typer.Option(min=1, help="Simulated annotators (one token each)")
    ] = 1,
    noise: Annotated[
        str,
        typer.Option(
            help="Their probability of a wrong answer: one for all, or one per annotator, "
            "comma-separated (--annotators 3 --noise 0,0,0.3)"
        ),
    ] = "0",
    repeat_share: Annotated[
        float | None,
        typer.Option(
            min=0.0,
            max=1.0,
            help="Share of pixel queries asked of two annotators, a third when they "
            "disagree (default: the service's IPP_REPEAT_SHARE, 0)",
        ),
    ] = None,
) -> None:
    """The whole loop on the embedded default (SQLite, synthetic world, simulated annotator):
    pretrain, fly, label, re-train; prints the per-mission table and writes a report."""
    console = Console()
    logging.basicConfig(level=logging.WARNING)
    try:
        chosen = resolve_profile(profile, config=config, missions=missions, budget=budget)
    except StationError as exc:
        console.print(f"[red]{exc}[/red]")
        raise typer.Exit(2) from None
    try:
        rates = noise_rates([float(v) for v in noise.split(",")], annotators)
    except ValueError as exc:
        console.print(f"[red]--noise {noise!r}: {exc}[/red]")
        raise typer.Exit(2) from None
    result = run_demo(
        chosen,
        out,
        console=console,
        annotators=annotators,
        noise=rates,
        repeat_share=repeat_share,
    )
    failed = [r for r in result.rows if r.status != "done"]
    if failed:
        console.print(
            f"[red]{len(failed)} mission(s) did not finish: {[r.error for r in failed]}[/red]"
        )
        raise typer.Exit(1)
