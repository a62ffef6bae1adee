"""Did a change to training move the results, and how many campaigns an hour does it fly?
Reads the run folders of two flights of one study (``studies/training-quality.yaml``: dense
labels and the full method on worlds 7 and 8, 3 repeats), one by the code before the change
and one after, flown back to back on one machine, and prints per configuration and world
the final mission's test mIoU (mean ± sd over the repeats) before and after, the difference,
and each side's campaigns per hour (with and without its one pretraining).

    git worktree add /tmp/before REV
    (cd /tmp/before && PYTHONPATH=. IPP_CACHE_DIR=/tmp/cb python -m service.cli study \\
        studies/training-quality.yaml --out /tmp/q/before)
    IPP_CACHE_DIR=/tmp/ca .venv/bin/ipp study studies/training-quality.yaml --out /tmp/q/after
    PYTHONPATH=. .venv/bin/python -m benchmarks.training_quality \\
        --before /tmp/q/before --after /tmp/q/after

Several folders a side are merged (a study split by world, flown ABAB). The rule (issue 25):
the final mIoU's mean moves by at most 1 point, per configuration over both worlds.
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

from benchmarks.machine import describe

TOLERANCE_POINTS = 1.0


@dataclass(frozen=True)
class Run:
    config_id: str
    world_seed: int
    repeat: int
    final_miou: float
    seconds: float
    pretraining_s: float


def read_runs(folders: list[Path]) -> list[Run]:
    """Every finished run (``done.json``) under the folders' ``runs/``."""
    runs = []
    for folder in folders:
        for done_path in sorted((folder / "runs").glob("*/done.json")):
            done = json.loads(done_path.read_text())
            phases_path = done_path.parent / "phases.json"
            phases = json.loads(phases_path.read_text()) if phases_path.exists() else {}
            runs.append(
                Run(
                    config_id=done["config_id"],
                    world_seed=int(done["world_seed"]),
                    repeat=int(done["repeat"]),
                    final_miou=float(done["history"][-1]["miou"]),
                    seconds=float(done["seconds"]),
                    pretraining_s=float(phases.get("pretraining", 0.0)),
                )
            )
    return runs


def _mean_sd(values: list[float]) -> str:
    sd = statistics.stdev(values) if len(values) > 1 else float("nan")
    return f"{100 * statistics.mean(values):5.1f} ± {100 * sd:3.1f}"


def _per_hour(runs: list[Run], *, with_pretraining: bool) -> float:
    """Campaigns an hour; without the side's one pretraining (its first run's: the others
    read the cache, which stays part of their cost)."""
    seconds = sum(r.seconds for r in runs)
    if not with_pretraining:
        seconds -= max(r.pretraining_s for r in runs)
    return 3600.0 * len(runs) / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", type=Path, nargs="+", required=True)
    parser.add_argument("--after", type=Path, nargs="+", required=True)
    args = parser.parse_args()
    print(describe())
    sides = {"before": read_runs(args.before), "after": read_runs(args.after)}
    cells: dict[tuple[str, int], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for side, runs in sides.items():
        for run in runs:
            cells[(run.config_id, run.world_seed)][side].append(run.final_miou)
    print("\nfinal mission's test mIoU (%), mean ± sd over the repeats")
    print("| configuration | world | n | before | after | after − before |")
    print("|---|---|---|---|---|---|")
    pooled: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for (config, world), by_side in sorted(cells.items()):
        before, after = by_side["before"], by_side["after"]
        for side in ("before", "after"):
            pooled[config][side] += by_side[side]
        if not before or not after:
            print(f"| {config} | {world} | {len(before)}/{len(after)} | (one side missing) |||")
            continue
        diff = 100 * (statistics.mean(after) - statistics.mean(before))
        print(f"| {config} | {world} | {len(before)}/{len(after)} | {_mean_sd(before)} | "
              f"{_mean_sd(after)} | {diff:+.1f} |")  # fmt: skip
    print(
        "\nper configuration, both worlds pooled (the rule: |after − before| ≤ "
        f"{TOLERANCE_POINTS:g} point)"
    )
    for config, by_side in sorted(pooled.items()):
        before, after = by_side["before"], by_side["after"]
        if not before or not after:
            continue
        diff = 100 * (statistics.mean(after) - statistics.mean(before))
        verdict = "holds" if abs(diff) <= TOLERANCE_POINTS else "MOVED"
        print(f"  {config}: before {_mean_sd(before)}, after {_mean_sd(after)} "
              f"(n {len(before)}/{len(after)}), {diff:+.2f} points: {verdict}")  # fmt: skip
    print("\ncampaigns per hour")
    for side, runs in sides.items():
        if not runs:
            continue
        pretraining = max(r.pretraining_s for r in runs)
        print(f"  {side}: {len(runs)} runs in {sum(r.seconds for r in runs) / 60:.1f} min "
              f"(its pretraining {pretraining / 60:.1f} min): "
              f"{_per_hour(runs, with_pretraining=True):.2f} with it, "
              f"{_per_hour(runs, with_pretraining=False):.2f} without; median run "
              f"{statistics.median(r.seconds for r in runs):.0f} s")  # fmt: skip
    both = [sides["before"], sides["after"]]
    if all(both):
        ratio = _per_hour(both[1], with_pretraining=False) / _per_hour(
            both[0], with_pretraining=False
        )
        print(f"  after / before (without pretraining): {ratio:.2f}×")


if __name__ == "__main__":
    main()
