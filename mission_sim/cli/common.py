"""What every ``mission-sim`` command shares: the app, the consoles, the options, error
reporting, and the flight options that become one :class:`MissionSpec`."""

from __future__ import annotations

import functools
import inspect
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal, ParamSpec, TypeVar

import httpx
import typer
from rich.console import Console

from mission_sim.client import ServiceError
from mission_sim.vehicle import HumanStrategy, MissionSpec, Planner, PseudoStrategy
from mission_sim.world import World, WorldError, load_world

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

Style = Literal["target", "source", "bench"]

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
    str,
    typer.Option(
        "--noise",
        help="Probability of a wrong answer, 0..1: one for every annotator, or one per "
        "annotator, comma-separated (--annotators 3 --noise 0,0,0.3).",
    ),
]
RepeatShare = Annotated[
    float | None,
    typer.Option(
        "--repeat-share",
        min=0.0,
        max=1.0,
        help="Share of pixel queries asked of two annotators, a third when they disagree "
        "(default: the service's IPP_REPEAT_SHARE, 0).",
    ),
]
Annotators = Annotated[int, typer.Option("--annotators", min=1, help="Concurrent annotators.")]


def _flight_options(
    planner: PlannerOpt = "frontier",
    budget_s: Budget = 1800.0,
    altitude_m: Altitude = 30.0,
    camera_px: CameraPx = 400,
    half_fov_deg: HalfFov = 45.0,
    v_max: VMax = 2.0,
    a_max: AMax = 2.0,
    capture_spacing_m: Spacing = 20.0,
    human_strategy: HumanStrategyOpt = "impurity_random",
    pseudo_strategy: PseudoStrategyOpt = "uncertainty_random",
    human_alpha: HumanAlpha = None,
    pseudo_alpha: PseudoAlpha = None,
    seed: Seed = 0,
    repeat_share: RepeatShare = None,
) -> None:
    """The options of one mission (never called: its signature is the template)."""


FLIGHT_OPTIONS = list(inspect.signature(_flight_options).parameters.values())
FLIGHT_HINTS = typing.get_type_hints(_flight_options, include_extras=True)


def _mission_spec(flight: dict[str, Any]) -> MissionSpec:
    # The template's parameters are named as MissionSpec's fields (the flags are not).
    return MissionSpec(**flight)


def with_mission_spec(command: Callable[..., R]) -> Callable[..., R]:
    """Give a command that takes ``spec: MissionSpec`` the flight options (``--planner``,
    ``--budget``, ...) in its place, written once here for ``fly`` and ``campaign``."""
    own = [p for p in inspect.signature(command).parameters.values() if p.name != "spec"]
    names = [p.name for p in FLIGHT_OPTIONS]

    @functools.wraps(command)
    def wrapper(**kwargs: Any) -> R:
        flight = {name: kwargs.pop(name) for name in names}
        return command(spec=_mission_spec(flight), **kwargs)

    hints = typing.get_type_hints(command, include_extras=True)
    params = [p.replace(annotation=hints[p.name]) for p in own]
    params += [p.replace(annotation=FLIGHT_HINTS[p.name]) for p in FLIGHT_OPTIONS]
    wrapper.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    wrapper.__annotations__ = {p.name: p.annotation for p in params}
    return wrapper


def parse_noise(text: str) -> list[float]:
    """``--noise``: one rate, or comma-separated rates (their range and count are checked by
    the oracle, against the number of annotators)."""
    try:
        return [float(part) for part in text.split(",")]
    except ValueError:
        raise ValueError(
            f"--noise {text!r} is not a number or a comma-separated list of numbers"
        ) from None


def load_world_verbose(world_dir: Path) -> World:
    world = load_world(world_dir)
    console.print(
        f"World {world_dir}: {world.height}x{world.width} cells at {world.resolution_m} m "
        f"({world.height_m:.0f} m x {world.width_m:.0f} m, style {world.style})."
    )
    return world


def reports_errors(command: Callable[P, R]) -> Callable[P, R]:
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
