"""A study's claims, judged by the rule written into its file before the runs.

A claim says configuration ``better`` beats configuration ``than`` by at least ``min_gain``
points of test mIoU at a mission. Worlds differ by more than configurations do, so the
comparison is paired by world: on each world seed flown by both, d_w = mean over repeats of
``better`` minus that of ``than``. Over the n worlds, the mean of d with its 95 % Student-t
interval (n - 1 degrees of freedom), and:

- **holds**: d_w > 0 on every world and the interval's lower end is above 0;
- **does not hold**: the interval's upper end is below ``min_gain`` (the data exclude a gain
  of the size claimed, a reversal included);
- **not shown**: anything else, and any claim flown on fewer than two worlds.

Pairing by world assumes both sides started from the same pretrained model. Where their
mission-0 results (the pretrained model's, on the world's test images) differ, a rebuilt
pretraining cache or another machine gave one side another start: the verdict stays the
rule's, and the judgement names those worlds.

Pure: rows (as ``runs.csv`` holds them) in, judgements out.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # results imports the run bookkeeping, which imports the grid, which us
    from mission_sim.study.results import Row

__all__ = ["Judgement", "claims_markdown", "judge", "matches", "start_key", "t_quantile_975"]

# t_{0.975, df} for df = 1..30.
_T975 = (
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
    2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
    2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
)  # fmt: skip
_Z975 = 1.959964


def t_quantile_975(df: int) -> float:
    """The 97.5 % quantile of Student's t with ``df`` degrees of freedom: the table up to 30,
    then the Cornish-Fisher expansion in 1/df (within 1e-3 there)."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, not {df}")
    if df <= len(_T975):
        return _T975[df - 1]
    z = _Z975
    return (
        z
        + (z**3 + z) / (4 * df)
        + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)
        + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * df**3)
    )


def _same(wanted: Any, value: Any) -> bool:
    return bool(wanted == value or str(wanted) == str(value))


def matches(side: Mapping[str, Any], row: Row) -> bool:
    """Whether a run's row is of the configuration a claim's side names (by its axes)."""
    return all(_same(v, row.get(k)) for k, v in side.items())


@dataclass(frozen=True)
class Judgement:
    name: str
    mission: int
    min_gain: float  # points
    worlds: tuple[tuple[int, float, float], ...]  # (world seed, better %, than %), paired
    verdict: str  # "holds" | "does not hold" | "not shown"
    why: str
    mixed_starts: tuple[int, ...] = ()  # paired worlds whose sides' pretrained models differ

    @property
    def differences(self) -> list[float]:
        return [a - b for _w, a, b in self.worlds]

    @property
    def mean(self) -> float | None:
        d = self.differences
        return statistics.fmean(d) if d else None

    @property
    def interval(self) -> tuple[float, float] | None:
        return _t_interval(self.differences)


def _t_interval(d: Sequence[float]) -> tuple[float, float] | None:
    """The 95 % Student-t interval of the mean of ``d`` (None for fewer than two values)."""
    if len(d) < 2:
        return None
    half = t_quantile_975(len(d) - 1) * statistics.stdev(d) / math.sqrt(len(d))
    mean = statistics.fmean(d)
    return mean - half, mean + half


def _per_world(rows: Sequence[Row], side: Mapping[str, Any], mission: int) -> dict[int, float]:
    """World seed -> mean test mIoU in % over that world's repeats of the side's runs."""
    by_world: dict[int, list[float]] = {}
    for row in rows:
        if int(row["mission"]) == mission and matches(side, row):
            by_world.setdefault(int(row["world_seed"]), []).append(100 * float(row["miou"]))
    return {w: statistics.fmean(v) for w, v in sorted(by_world.items())}


def start_key(miou: Any, accuracy: Any) -> tuple[str, str]:
    """What tells two runs' pretrained models apart on a world: their mission-0 test mIoU and
    accuracy (400 test images agree to 9 digits only where the model is the same)."""
    return f"{float(miou):.9f}", f"{float(accuracy or 0):.9f}"


def _starts(rows: Sequence[Row], *sides: Mapping[str, Any]) -> dict[int, set[tuple[str, str]]]:
    """World seed -> the mission-0 results of the sides' runs there: one value per
    pretrained model they started from."""
    by_world: dict[int, set[tuple[str, str]]] = {}
    for row in rows:
        if int(row["mission"]) == 0 and any(matches(side, row) for side in sides):
            start = start_key(row["miou"], row.get("accuracy"))
            by_world.setdefault(int(row["world_seed"]), set()).add(start)
    return by_world


def judge(
    name: str,
    better: Mapping[str, Any],
    than: Mapping[str, Any],
    rows: Sequence[Row],
    *,
    mission: int,
    min_gain: float,
) -> Judgement:
    """The claim "``better`` beats ``than`` by at least ``min_gain`` points at ``mission``"
    judged on the finished runs in ``rows`` by the module's rule."""
    a, b = _per_world(rows, better, mission), _per_world(rows, than, mission)
    worlds = tuple((w, a[w], b[w]) for w in sorted(set(a) & set(b)))
    d = [x - y for _w, x, y in worlds]
    starts = _starts(rows, better, than)
    mixed = tuple(w for w, _a, _b in worlds if len(starts.get(w, ())) > 1)
    interval = _t_interval(d)
    if interval is None:
        why = (
            f"flown on {len(worlds)} world by both; the rule needs two or more"
            if worlds
            else "not flown yet: no world has finished runs of both sides"
        )
        return Judgement(name, mission, min_gain, worlds, "not shown", why + _mixed(mixed), mixed)
    low, high = interval
    if min(d) > 0 and low > 0:
        verdict, why = "holds", "better on every world, and the interval is above 0"
    elif high < min_gain:
        verdict, why = "does not hold", f"the interval is below the claimed {min_gain:g} points"
    else:
        signs = sum(x > 0 for x in d)
        why = (
            f"better on {signs} of {len(d)} worlds; the data neither show a gain nor exclude "
            f"one of {min_gain:g} points"
        )
        verdict = "not shown"
    return Judgement(name, mission, min_gain, worlds, verdict, why + _mixed(mixed), mixed)


def _mixed(worlds: Sequence[int]) -> str:
    if not worlds:
        return ""
    named = ", ".join(f"w{w}" for w in worlds)
    return (
        f"; the runs compared started from different pretrained models on {named} (their "
        "mission-0 results differ): paired by world there, not by start"
    )


def claims_markdown(judgements: Sequence[Judgement]) -> str:
    """table.md's section of the claims: per claim the paired differences by world, their
    mean and 95 % interval, and the verdict."""
    lines = [
        "## Claims, judged by the study's pre-registered rule",
        "",
        "d = better − than in test mIoU points, paired by world seed (mean over repeats); the "
        "mean of d with its 95 % Student-t interval over worlds. **Holds**: d > 0 on every "
        "world and the interval above 0; **does not hold**: the interval below the claimed "
        "gain; **not shown**: otherwise, or fewer than two worlds.",
        "",
        "| claim | mission | d by world (better / than, %) | mean d [95 % interval] | "
        "claimed gain | verdict |",
        "|---|---:|---|---|---:|---|",
    ]
    for j in judgements:
        by_world = "; ".join(f"w{w}: {a - b:+.1f} ({a:.1f} / {b:.1f})" for w, a, b in j.worlds)
        interval, mean = j.interval, j.mean
        summary = "–" if mean is None else f"{mean:+.1f}"
        if interval is not None:
            summary += f" [{interval[0]:+.1f}, {interval[1]:+.1f}]"
        lines.append(
            f"| {j.name} | {j.mission} | {by_world or 'not flown yet'} | {summary} | "
            f"{j.min_gain:g} | **{j.verdict}** ({j.why}) |"
        )
    return "\n".join(lines) + "\n"
