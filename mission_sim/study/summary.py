"""Means and spreads over world seeds and repeats, the plots, and the paper's Table I.

Every figure is a mean over the runs of one configuration (same axes, any world seed and
repeat) with one sample standard deviation (ddof = 1; 0 for a single run), as the paper's
"averaged over three runs, shaded one standard deviation".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mission_sim.study.results import Row

__all__ = [
    "Stat",
    "configurations",
    "duration",
    "label",
    "plot_miou",
    "stat",
    "summary_markdown",
    "table_one",
    "varying_axes",
]


@dataclass(frozen=True)
class Stat:
    mean: float
    std: float
    n: int

    def pct(self) -> str:
        return f"{100 * self.mean:.1f} ± {100 * self.std:.1f}"


def stat(values: Sequence[float | None]) -> Stat | None:
    present = np.array([v for v in values if v is not None and not math.isnan(v)], dtype=float)
    if present.size == 0:
        return None
    std = float(present.std(ddof=1)) if present.size > 1 else 0.0
    return Stat(float(present.mean()), std, int(present.size))


def duration(seconds: float) -> str:
    """h:mm:ss"""
    minutes, s = divmod(round(seconds), 60)
    hours, m = divmod(minutes, 60)
    return f"{hours}:{m:02d}:{s:02d}"


def machine_time(rows: Sequence[Row], axes: Sequence[str]) -> str:
    """Each configuration's campaign wall time (one run's ``run_wall_s``) as mean ± sample
    std, range and total over its runs, and the whole study's total."""
    shown = varying_axes(rows, axes)
    lines = [
        "| Method | campaign, mean ± sd | range | runs | total |",
        "|---|---:|---:|---:|---:|",
    ]
    everything: list[float] = []
    for config_id, by_mission in configurations(rows).items():
        runs = {str(r["run_id"]): r["run_wall_s"] for r in by_mission[max(by_mission)]}
        seconds = [float(v) for v in runs.values() if v is not None]
        if not seconds:
            continue
        everything += seconds
        name = label(next(iter(by_mission.values()))[0], shown) if shown else config_id
        spread = stat(seconds)
        assert spread is not None
        lines.append(
            f"| {name} | {duration(spread.mean)} ± {duration(spread.std)} | "
            f"{duration(min(seconds))} – {duration(max(seconds))} | {len(seconds)} | "
            f"{duration(sum(seconds))} |"
        )
    lines.append(f"| whole study | | | {len(everything)} | {duration(sum(everything))} |")
    return "\n".join(lines) + "\n"


def configurations(rows: Sequence[Row]) -> dict[str, dict[int, list[Row]]]:
    """config_id -> mission -> the rows of every run of it, in first-seen order."""
    grouped: dict[str, dict[int, list[Row]]] = {}
    for row in rows:
        grouped.setdefault(row["config_id"], {}).setdefault(int(row["mission"]), []).append(row)
    return {c: dict(sorted(m.items())) for c, m in grouped.items()}


def label(row: Row, axes: Sequence[str]) -> str:
    """A configuration's name from the axes that differ within the study."""
    parts = []
    for axis in axes:
        value = row[axis]
        if axis == "human_strategy":
            parts.append(str(value))
        elif axis == "pseudo_strategy":
            parts.append("human only" if value == "none" else f"+ pseudo {value}")
        elif axis == "alpha_per_400":
            parts.append(f"α {value}")
        else:
            parts.append(f"{value}" if axis == "planner" else f"{axis} {value}")
    return ", ".join(parts) or str(row["config_id"])


def varying_axes(rows: Sequence[Row], axes: Sequence[str]) -> list[str]:
    return [a for a in axes if len({str(r[a]) for r in rows}) > 1]


def plot_miou(rows: Sequence[Row], axes: Sequence[str], out: Path, *, title: str = "") -> None:
    """mIoU against the mission and against the human-labelled pixels, one line per
    configuration (mean) with one standard deviation shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = varying_axes(rows, axes)
    grouped = configurations(rows)
    fig, (by_mission, by_pixels) = plt.subplots(1, 2, figsize=(12, 4.8))
    colours = plt.get_cmap("tab10" if len(grouped) <= 10 else "tab20")
    for i, (config_id, missions) in enumerate(grouped.items()):
        colour = colours(i % colours.N)
        first = next(iter(missions.values()))[0]
        name = label(first, shown) if shown else config_id
        style = "--" if first.get("human_strategy") == "dense" else "-"
        xs = np.array(list(missions))
        stats = [stat([r["miou"] for r in group]) for group in missions.values()]
        mean = np.array([100 * s.mean if s else np.nan for s in stats])
        std = np.array([100 * s.std if s else np.nan for s in stats])
        n = max((s.n for s in stats if s), default=0)
        by_mission.plot(xs, mean, style, marker="o", color=colour, label=f"{name} (n={n})")
        by_mission.fill_between(xs, mean - std, mean + std, color=colour, alpha=0.2, lw=0)
        pixels = np.array(
            [np.mean([r["human_pixels"] for r in group]) for group in missions.values()]
        )
        keep = pixels > 0  # a log axis: the pretrained model (no labels) is left out
        by_pixels.plot(pixels[keep], mean[keep], style, marker="o", color=colour)
        by_pixels.fill_between(
            pixels[keep], (mean - std)[keep], (mean + std)[keep], color=colour, alpha=0.2, lw=0
        )
    by_mission.set_xlabel("mission (0 = pretrained)")
    by_mission.set_xticks(sorted({int(r["mission"]) for r in rows}))
    by_mission.set_ylabel("mIoU [%]")
    by_mission.grid(alpha=0.3)
    by_pixels.set_xscale("log")
    by_pixels.set_xlabel("human-labelled pixels used for training (mean over runs)")
    by_pixels.set_ylabel("mIoU [%]")
    by_pixels.grid(alpha=0.3, which="both")
    fig.legend(loc="lower center", ncol=2, fontsize="small", frameon=False)
    rows_of_legend = math.ceil(len(grouped) / 2)
    fig.suptitle(title or "mIoU: mean over world seeds and repeats, ±1 standard deviation")
    fig.tight_layout(rect=(0, min(0.45, 0.05 + 0.045 * rows_of_legend), 1, 1))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _class_names(rows: Sequence[Row]) -> list[str]:
    names: dict[str, None] = {}
    for row in rows:
        for key in row:
            if key.startswith("iou_"):
                names.setdefault(key, None)
    return list(names)


def table_one(rows: Sequence[Row], axes: Sequence[str], missions: Sequence[int]) -> str:
    """Per-class IoU at the given missions in the layout of the paper's Table I: a block per
    mission, one row per configuration (``dense`` last, as the upper bound), mean ± std over
    runs in %, the best sparse mean per column in bold."""
    shown = varying_axes(rows, axes)
    grouped = configurations(rows)
    classes = _class_names(rows)
    names = (c.removeprefix("iou_").replace("_", " ") for c in classes)
    header = ["Method", "Mission", *names, "mIoU", "runs"]
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|",
    ]
    for mission in missions:
        block: list[tuple[str, bool, list[Stat | None], int]] = []
        for config_id, by_mission in grouped.items():
            group = by_mission.get(mission)
            if not group:
                continue
            cells = [stat([r.get(c) for r in group]) for c in [*classes, "miou"]]
            dense = group[0].get("human_strategy") == "dense"
            name = label(group[0], shown) if shown else config_id
            block.append((name, dense, cells, len(group)))
        if not block:
            continue
        block.sort(key=lambda entry: entry[1])  # stable: sparse first, dense last
        best: list[float] = []
        for j in range(len(classes) + 1):
            sparse = [
                cell.mean for _n, dense, cells, _k in block if not dense and (cell := cells[j])
            ]
            best.append(max(sparse) if sparse else math.inf)
        for i, (name, dense, cells, count) in enumerate(block):
            shown_cells: list[str] = []
            for j, cell in enumerate(cells):
                if cell is None:
                    shown_cells.append("–")
                elif (
                    not dense and cell.mean == best[j] and sum(not d for _n, d, _c, _k in block) > 1
                ):
                    shown_cells.append(f"**{cell.pct()}**")
                else:
                    shown_cells.append(cell.pct())
            method = f"*{name}*" if dense else name
            lines.append(
                "| "
                + " | ".join([method, str(mission) if i == 0 else "", *shown_cells, str(count)])
                + " |"
            )
    return "\n".join(lines) + "\n"


def summary_markdown(
    rows: Sequence[Row],
    axes: Sequence[str],
    missions: Sequence[int],
    *,
    title: str,
    sections: Sequence[tuple[str, Sequence[Row], Path]] = (),
    claims: str = "",
) -> str:
    """table.md: the judged claims (``claims``, claims.claims_markdown) where the study
    names any, per grid (``sections``: name, its rows, its plot) the plot and Table I,
    then the final mIoU and labelled share of every configuration."""
    parts = [
        f"# {title}",
        "",
        "IoU and mIoU in % as mean ± sample standard deviation over world seeds and repeats "
        "(`runs` counts them). Dense labels (italic) are the upper bound; bold is the best "
        "sparse configuration per column. `labelled share`: human-labelled pixels / pixels "
        "of all waypoint images flown.",
        "",
    ]
    if claims:
        parts += [claims]
    for name, chosen, picture in sections:
        parts += [f"## {name}", "", f"![{name}]({picture.as_posix()})", ""]
        parts += [table_one(chosen, axes, missions), ""]
    shown = varying_axes(rows, axes)
    parts += [
        "## Final mission, every configuration",
        "",
        "| Method | mIoU | accuracy | human pixels | labelled share | pseudo pixels | runs |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for config_id, by_mission in configurations(rows).items():
        last = by_mission[max(by_mission)]
        name = label(last[0], shown) if shown else config_id
        miou, acc = stat([r["miou"] for r in last]), stat([r["accuracy"] for r in last])
        human = stat([r["human_pixels"] for r in last])
        share = stat([r["labelled_share"] for r in last])
        pseudo = stat([r["pseudo_pixels"] for r in last])
        assert miou and acc and human and share and pseudo
        parts.append(
            f"| {name} | {miou.pct()} | {acc.pct()} | {human.mean:,.0f} | "
            f"{100 * share.mean:.3g} % | {pseudo.mean:,.0f} | {miou.n} |"
        )
    parts += [
        "",
        "## Machine time",
        "",
        "Wall-clock time of each campaign (all its missions, from the world's generation to "
        "the last evaluation) on the machine and under the load it was flown with: compare "
        "only runs flown alike. A run that found no pretraining cache also pretrained.",
        "",
        machine_time(rows, axes),
    ]
    return "\n".join(parts) + "\n"
