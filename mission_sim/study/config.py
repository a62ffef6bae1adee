"""A study's YAML file: which profile, which grid of campaigns, where the results go.

```yaml
name: quick                 # results go to results/quick/ (from the working directory)
output_dir: elsewhere/      # ... or here instead
profile: quick              # tiny | quick | paper: the base preset of every run
overrides: {max_epochs: 20} # profile fields changed for every run
missions: 3                 # missions per campaign (the profile's own count when left out)
world_seeds: [7, 8]         # every grid point is flown on each of these worlds
repeats: 1                  # ... this many times (repeat r seeds the missions' draws with 1000 r)
grids:                      # the study is the union of these grids (duplicates run once)
  - name: human labels
    human_strategy: [dense, random, impurity_random]
    pseudo_strategy: [none]
  - name: alpha
    human_strategy: [random, impurity_random]
    pseudo_strategy: [none]
    alpha_per_400: [250]
    fields: {some_profile_field: [a, b]}   # any other profile field as an axis
table_missions: [1, 3]      # missions of table.md (default: a third, two thirds, the last)
keep_data: false            # keep each run's database, checkpoints and world (large)
claims:                     # judged in table.md by the rule of mission_sim/study/claims.py
  - name: targeted beats random
    better: {human_strategy: impurity_random, pseudo_strategy: none}
    than: {human_strategy: random, pseudo_strategy: none}
    min_gain: 2.0           # points of mIoU the claim asserts at least
    mission: 3              # default: the last
```

An axis a grid leaves out takes the profile's value (after ``overrides``). A repeat changes
the seeds of the missions' draws (pixel selection, random planner) and, through the
mission's seed, the re-training's seed (service/jobs/tasks.py: ``training_seed``): repeats
measure the spread from what is flown, labelled and trained, world seeds the spread from
the terrain.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, PositiveInt, ValidationError, model_validator

from mission_sim.vehicle import HumanStrategy, Planner, PseudoStrategy

__all__ = [
    "AXES",
    "RESERVED",
    "Claim",
    "GridBlock",
    "StudyConfig",
    "StudyConfigError",
    "load_study_config",
]

# The named axes of every grid, in the order run ids and tables list them.
AXES: tuple[str, ...] = ("human_strategy", "pseudo_strategy", "planner", "alpha_per_400")
# Profile fields a study may not set: the preset's name keys the pretraining cache, and the
# world seed is the study's own axis. (Every other name is checked against the service's
# profile when the runs are resolved, see grid.expand.)
RESERVED = frozenset({"name", "world_seed"})


class StudyConfigError(ValueError):
    """A study file that cannot be read or does not describe a valid study."""


def _check_not_reserved(names: list[str], where: str) -> None:
    reserved = sorted(set(names) & RESERVED)
    if reserved:
        raise ValueError(
            f"{where}: {reserved} cannot be set here (use `profile:` for the preset and "
            "`world_seeds:` for the world)"
        )


class GridBlock(BaseModel):
    """One cartesian product of axis values."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = ""
    human_strategy: list[HumanStrategy] | None = Field(default=None, min_length=1)
    pseudo_strategy: list[PseudoStrategy] | None = Field(default=None, min_length=1)
    planner: list[Planner] | None = Field(default=None, min_length=1)
    alpha_per_400: list[PositiveInt] | None = Field(default=None, min_length=1)
    # Any other profile field as an axis, e.g. a loss variant: {field: [value, ...]}.
    fields: dict[str, list[Any]] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _fields_are_profile_fields(self) -> GridBlock:
        _check_not_reserved(list(self.fields), f"grid {self.name!r} fields")
        named = sorted(set(self.fields) & set(AXES))
        if named:
            raise ValueError(f"grid {self.name!r}: give {named} as their own keys, not in fields")
        empty = sorted(k for k, v in self.fields.items() if not v)
        if empty:
            raise ValueError(f"grid {self.name!r} fields {empty} have no values")
        return self

    def axes(self) -> dict[str, list[Any]]:
        """The axes this grid sets, named ones first."""
        named = {a: getattr(self, a) for a in AXES if getattr(self, a) is not None}
        return {**named, **self.fields}


class Claim(BaseModel):
    """A claim the study judges: configuration ``better`` beats ``than`` by ``min_gain``
    points of test mIoU at ``mission`` (each side names axes; each must pick out one
    configuration of the grid, checked when the study is expanded)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1)
    better: dict[str, Any] = Field(min_length=1)
    than: dict[str, Any] = Field(min_length=1)
    min_gain: float = Field(gt=0)
    mission: PositiveInt | None = None  # None: the study's last

    @model_validator(mode="after")
    def _two_configurations(self) -> Claim:
        if self.better == self.than:
            raise ValueError(f"claim {self.name!r} compares a configuration with itself")
        return self


class StudyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", max_length=80)
    profile: Literal["tiny", "quick", "bench", "paper"]
    overrides: dict[str, Any] = Field(default_factory=dict)
    missions: PositiveInt | None = None
    world_seeds: list[int] = Field(min_length=1)
    repeats: PositiveInt = 1
    grids: list[GridBlock] = Field(min_length=1)
    output_dir: Path | None = None
    # Missions whose per-class IoU goes into table.md (default: a third, two thirds, the last).
    table_missions: list[PositiveInt] | None = None
    # Keep each run's database, checkpoints and world (large) after it finished.
    keep_data: bool = False
    # What the study judges, written down before it flies (claims.py has the rule).
    claims: list[Claim] = Field(default_factory=list)

    @model_validator(mode="after")
    def _consistent(self) -> StudyConfig:
        _check_not_reserved(list(self.overrides), "overrides")
        if "missions" in self.overrides and self.missions is not None:
            raise ValueError("give missions either as `missions:` or in overrides, not both")
        if len(set(self.world_seeds)) != len(self.world_seeds):
            raise ValueError(f"world_seeds {self.world_seeds} repeat a seed")
        axes = {*AXES, *(name for block in self.grids for name in block.fields)}
        for claim in self.claims:
            unknown = sorted((set(claim.better) | set(claim.than)) - axes)
            if unknown:
                raise ValueError(
                    f"claim {claim.name!r} names {unknown}, which are not axes of the study "
                    f"(choose from {sorted(axes)})"
                )
        names = [claim.name for claim in self.claims]
        if len(set(names)) != len(names):
            raise ValueError(f"claim names {names} repeat a name")
        return self

    def profile_values(self) -> dict[str, Any]:
        """The profile fields every run sets: the overrides and the mission count. Runs train
        the profile's full budgets (``service_profile``) unless the overrides set them."""
        values = dict(self.overrides)
        if self.missions is not None:
            values["missions"] = self.missions
        return values

    def results_dir(self, root: Path | None = None) -> Path:
        """``output_dir`` (relative to ``root``, default the working directory), else
        ``results/<name>``."""
        chosen = self.output_dir if self.output_dir is not None else Path("results") / self.name
        return chosen if chosen.is_absolute() else (root or Path.cwd()) / chosen

    def missions_for_table(self, missions: int) -> list[int]:
        """The missions of table.md: ``table_missions``, else a third, two thirds and the
        last of ``missions`` (the paper's 3, 6, 9 of 10)."""
        if self.table_missions is not None:
            return sorted({m for m in self.table_missions if m <= missions})
        return sorted({max(1, missions // 3), max(1, (2 * missions) // 3), missions})


def load_study_config(path: Path) -> StudyConfig:
    """Read and validate a study file; every problem is a StudyConfigError naming the file."""
    try:
        loaded = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise StudyConfigError(f"study file {path} cannot be read: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise StudyConfigError(f"study file {path} is not valid YAML: {exc}") from None
    if not isinstance(loaded, dict):
        raise StudyConfigError(
            f"study file {path} must hold a mapping, not {type(loaded).__name__}"
        )
    try:
        return StudyConfig.model_validate(loaded)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'study'}: {e['msg']}"
            + (
                f" (got {e['input']!r})"
                if e["type"] != "missing" and not isinstance(e["input"], dict)
                else ""
            )
            for e in exc.errors()
        )
        raise StudyConfigError(f"study file {path}: {problems}") from None
