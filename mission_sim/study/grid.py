"""The runs of a study: every grid point × world seed × repeat, each a named campaign.

Profiles are the service's (``ipp profile show``, as the demo reads them): the study's
overrides and every value of an extra ``fields`` axis are checked by it when the study is
expanded, so a bad field or value fails at the start, not hours into the study; the named
axes are checked by the config's own types. A run's full profile (with the figures derived
from it, such as α in pixels) is resolved when it starts.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import re
import tempfile
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from mission_sim.demo import DemoProfile, resolve_profile
from mission_sim.station import StationError
from mission_sim.study.claims import matches
from mission_sim.study.config import AXES, StudyConfig, StudyConfigError

__all__ = [
    "MISSION_SEED_STRIDE",
    "Resolver",
    "RunSpec",
    "expand",
    "extra_axes",
    "parse_shard",
    "run_profile",
    "service_profile",
    "shard_of",
]

# Repeat r flies its missions with seeds 1000 r + k: other label and path draws, same world.
MISSION_SEED_STRIDE = 1000

Resolver = Callable[[str, dict[str, Any]], DemoProfile]


@dataclass(frozen=True)
class RunSpec:
    """One campaign of a study."""

    run_id: str  # also the name of its directory under runs/
    config_id: str  # the run id without world seed and repeat: one line in the plots
    axes: tuple[tuple[str, Any], ...]  # every study axis with this run's value, in order
    world_seed: int
    repeat: int
    values: dict[str, Any]  # the profile fields this run sets (the IPP profile file)
    fields: dict[str, Any]  # the preset's fields with ``values`` applied
    grids: tuple[str, ...] = ()  # the names of the grids this run belongs to

    @property
    def mission_seed(self) -> int:
        return MISSION_SEED_STRIDE * self.repeat

    def axis(self, name: str) -> Any:
        return dict(self.axes)[name]


_resolved: dict[str, DemoProfile] = {}


def service_profile(name: str, values: dict[str, Any]) -> DemoProfile:
    """The preset ``name`` with ``values`` applied, as the service validates and reads it,
    under the full training budget: a study compares configurations, each trained to the
    profile's budgets (memoised: one ``ipp profile show`` per distinct configuration and
    process)."""
    key = json.dumps([name, values], sort_keys=True, default=str)
    if key not in _resolved:
        with tempfile.TemporaryDirectory(prefix="ipp-study-") as tmp:
            path = Path(tmp) / "profile.yaml"
            path.write_text(yaml.safe_dump(values))
            _resolved[key] = resolve_profile(name, config=path, budget="full")
    return _resolved[key]


def parse_shard(text: str) -> tuple[int, int]:
    """``K/N`` (1 <= K <= N): the K-th of N shards. ValueError naming the value otherwise."""
    try:
        k, n = (int(part) for part in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard {text!r} is not K/N (e.g. 1/4)") from None
    if not 1 <= k <= n:
        raise ValueError(f"--shard {text!r}: K must be 1..N (got K={k}, N={n})")
    return k, n


def shard_of(runs: list[RunSpec], shard: tuple[int, int] | None) -> list[RunSpec]:
    """Every N-th run from the K-th, in the study's stable order (all runs for None): N
    shards together fly each run exactly once."""
    if shard is None:
        return runs
    k, n = shard
    return runs[k - 1 :: n]


def _slug(value: Any) -> str:
    return re.sub(r"[^A-Za-z0-9.]+", "-", str(value)).strip("-") or "x"


def extra_axes(config: StudyConfig) -> list[str]:
    """Profile fields beyond the named axes that some grid varies, in first-seen order."""
    seen: dict[str, None] = {}
    for block in config.grids:
        for name in block.fields:
            seen.setdefault(name, None)
    return list(seen)


def _config_id(axes: dict[str, Any], extra: list[str]) -> str:
    h, p, planner, alpha = (axes[a] for a in AXES)
    parts = [f"{h}+{p}", str(planner), f"a{alpha}"]
    parts += [f"{_slug(name)}-{_slug(axes[name])}" for name in extra]
    return "--".join(parts)


def _resolve(
    resolve: Resolver, config: StudyConfig, values: dict[str, Any], where: str
) -> DemoProfile:
    try:
        return resolve(config.profile, values)
    except StationError as exc:
        raise StudyConfigError(f"study {config.name!r}, {where}: {exc}") from None


def run_profile(
    config: StudyConfig, run: RunSpec, resolve: Resolver = service_profile
) -> DemoProfile:
    """The run's profile as the service reads it."""
    return _resolve(resolve, config, run.values, f"run {run.run_id}")


def expand(config: StudyConfig, resolve: Resolver = service_profile) -> list[RunSpec]:
    """All runs in a stable order: grid by grid, point by point, then seed, then repeat.
    A point that two grids share is one run. An axis a grid leaves out takes the profile's
    value (after the study's overrides)."""
    extra = extra_axes(config)
    common = config.profile_values()
    base = _resolve(resolve, config, common, "overrides")
    unknown = sorted(set(extra) - set(base.fields))
    if unknown:
        raise StudyConfigError(
            f"study {config.name!r}: grid fields {unknown} are not profile fields; "
            f"choose from {sorted(base.fields)}"
        )
    checks = {
        json.dumps([name, value], default=str): (block.name, name, value)
        for block in config.grids
        for name, values in block.fields.items()
        for value in values
    }
    with ThreadPoolExecutor(max_workers=8) as pool:
        list(
            pool.map(
                lambda c: _resolve(resolve, config, {**common, c[1]: c[2]}, f"grid {c[0]!r}"),
                checks.values(),
            )
        )
    runs: dict[str, RunSpec] = {}
    for number, block in enumerate(config.grids, start=1):
        axes = block.axes()
        names = list(axes)
        grid = block.name or f"grid {number}"
        for chosen_values in itertools.product(*(axes[n] for n in names)):
            chosen = dict(zip(names, chosen_values, strict=True))
            full = {a: chosen.get(a, base.fields[a]) for a in (*AXES, *extra)}
            config_id = _config_id(full, extra)
            for seed, repeat in itertools.product(config.world_seeds, range(config.repeats)):
                run_id = f"{config_id}--w{seed}--r{repeat}"
                if run_id in runs:
                    known = runs[run_id]
                    if grid not in known.grids:
                        runs[run_id] = dataclasses.replace(known, grids=(*known.grids, grid))
                    continue
                values = {**common, **full, "world_seed": seed}
                runs[run_id] = RunSpec(
                    run_id=run_id,
                    config_id=config_id,
                    axes=tuple(full.items()),
                    world_seed=seed,
                    repeat=repeat,
                    values=values,
                    fields={**base.fields, **values},
                    grids=(grid,),
                )
    _check_claims(config, list(runs.values()))
    return list(runs.values())


def _check_claims(config: StudyConfig, runs: list[RunSpec]) -> None:
    """Each side of each claim picks out exactly one configuration of the study."""
    configurations = {run.config_id: dict(run.axes) for run in runs}
    for claim in config.claims:
        for side_name, side in (("better", claim.better), ("than", claim.than)):
            found = sorted(c for c, axes in configurations.items() if matches(side, axes))
            if len(found) != 1:
                raise StudyConfigError(
                    f"study {config.name!r}: claim {claim.name!r} {side_name} {side} matches "
                    + (f"{len(found)} configurations {found}" if found else "no configuration")
                    + "; it must pick out one configuration of the grid"
                )
