"""The demo's report: the training budget it ran under, the per-mission table (pretrained
first) and each mission's maps, written as ``report.md``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import numpy.typing as npt

from mission_sim.campaign import CampaignRow
from mission_sim.client import GroundStation, JSONObject, ServiceError
from mission_sim.station import ipp

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from mission_sim.demo import DemoProfile
    from mission_sim.world import World

LAYERS = ("semantics", "uncertainty", "coverage")
# The service's fixed scales of its map pictures (service/maps/render.py; the simulator
# talks REST only, so they are restated here and a test holds the two equal): uncertainty
# 0 to ln K nats for K classes on a square-root scale (UNCERTAINTY_GAMMA), coverage 1 to
# COVERAGE_MAX_HITS views on a log scale.
COVERAGE_MAX_HITS = 32
UNCERTAINTY_GAMMA = 0.5
CAPTIONS = {
    "ground truth": "ground truth: the world's labels, what the semantic map should become",
    "semantics": "semantics: the most likely class of each cell, fused from every frame so "
    "far; black: not seen yet",
    "uncertainty": "uncertainty: mutual information of the MC-dropout samples, in nats "
    "(fixed square-root scale 0 to ln K); grey: not seen yet",
    "coverage": f"coverage: how many frames saw each cell (log scale, 1 to {COVERAGE_MAX_HITS}"
    " views); grey: not seen yet",
}


def budget_line(profile: DemoProfile, step_cap: int | None) -> str:
    """The training budget the service ran under and the caps it resolved to."""
    fields = profile.fields
    pretraining = (
        f"pretraining at most {step_cap} steps"
        if step_cap is not None
        else "pretraining from the cache"
    )
    name = f"`{profile.training_budget}`"
    if profile.training_budget == "fast":
        name += " (`--budget full` trains the profile's whole budgets)"
    return (
        f"Training budget {name}: {pretraining}, re-training at most "
        f"{fields.get('max_epochs')} epochs per mission (patience {fields.get('patience')})."
    )


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f} %"


def _report_table(history: list[JSONObject], rows: list[CampaignRow]) -> list[str]:
    lines = [
        "| mission | waypoint frames | in-between frames | human pixels | pseudo pixels | "
        "mIoU | accuracy | model |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for h in history:
        if h["mission_id"] is None:
            lines.append(
                f"| pretrained | - | - | 0 | 0 | {_pct(h['miou'])} | "
                f"{_pct(h['accuracy'])} | v{h['model_version']} |"
            )
    for r in rows:
        lines.append(
            f"| {r.mission_index} | {r.waypoint_frames} | {r.in_between_frames} | "
            f"{r.human_pixels if r.human_pixels is not None else '-'} | "
            f"{r.pseudo_pixels if r.pseudo_pixels is not None else '-'} | "
            f"{_pct(r.miou)} | {_pct(r.accuracy)} | "
            f"{'-' if r.model_version is None else f'v{r.model_version}'} |"
        )
    return lines


def _wait_table(history: list[JSONObject]) -> list[str]:
    """Per mission, the wait from its last answer to the model that plans the next one."""
    waited = [h for h in history if h.get("mission_id") is not None and h.get("wait")]
    if not waited:
        return []
    lines = [
        "Seconds from each mission's last answer to its training job queued, started, past "
        "its first epoch, its model promoted, and the maps re-fused with that model (the "
        "wait before the next mission plans):",
        "",
        "| mission | queued | started | first epoch | promoted | maps rebuilt |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for h in waited:
        w = h["wait"]
        cells = [
            "-" if w.get(k) is None else f"{float(w[k]):.1f}"
            for k in ("queued_s", "started_s", "first_epoch_s", "promoted_s", "maps_rebuilt_s")
        ]
        lines.append(f"| {h['mission_index']} | " + " | ".join(cells) + " |")
    return lines


def map_pictures(
    client: GroundStation, env_id: int, mission_id: int | None, keep: Path | None = None
) -> dict[str, npt.NDArray[np.uint8] | str]:
    """Each layer's picture (RGB) as it stood after ``mission_id`` (the live maps if None),
    or the service's reason there is none; with ``keep``, the service's PNG of each layer is
    written to ``keep`` + ``-{layer}.png`` too."""
    pictures: dict[str, npt.NDArray[np.uint8] | str] = {}
    for layer in LAYERS:
        try:
            png = client.map_png(env_id, layer, mission_id=mission_id)
        except ServiceError as exc:
            pictures[layer] = exc.detail
            continue
        if keep is not None:
            keep.with_name(f"{keep.name}-{layer}.png").write_bytes(png)
        bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            pictures[layer] = "the service's picture could not be decoded"
            continue
        pictures[layer] = np.ascontiguousarray(bgr[:, :, ::-1], np.uint8)
    return pictures


def scale_bar_metres(width_m: float) -> float:
    """A round length (1, 2 or 5 x 10^k m) about a quarter of ``width_m`` (the console's)."""
    target = width_m / 4
    step = 10.0 ** math.floor(math.log10(target))
    return float(next((f * step for f in (5, 2, 1) if f * step <= target), step))


def maps_figure(
    pictures: dict[str, npt.NDArray[np.uint8] | str],
    env: JSONObject,
    world: World | None = None,
    title: str = "",
) -> Figure:
    """One figure of the maps, each with what it means: the world's ground truth (when
    given) beside the semantic map, a class key under both, the uncertainty and coverage
    maps with colour bars of their fixed scales, a scale bar in metres on every map."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import LogNorm, PowerNorm
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    classes = [c for c in env["classes"] if c["id"] != env["void_id"]]
    colours = {int(c["id"]): tuple(int(v) for v in c["color"]) for c in env["classes"]}
    panels: dict[str, npt.NDArray[np.uint8] | str] = {}
    if world is not None:
        lut = np.zeros((256, 3), np.uint8)
        for cls_id, rgb in colours.items():
            lut[cls_id] = rgb
        panels["ground truth"] = lut[world.labels]
    panels.update(pictures)
    width_m, height_m = float(env["width_m"]), float(env["height_m"])
    metres = scale_bar_metres(width_m)
    fig = Figure(figsize=(3.6 * len(panels), 5.0), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (name, picture) in zip(axes, panels.items(), strict=True):
        ax.set_title(name)
        ax.set_xticks([])
        ax.set_yticks([])
        if isinstance(picture, str):
            ax.text(0.5, 0.5, picture, ha="center", va="center", wrap=True, fontsize=8)
            continue
        ax.imshow(picture, extent=(0, width_m, height_m, 0), interpolation="nearest")
        ax.add_artist(
            AnchoredSizeBar(
                ax.transData,
                metres,
                f"{metres:g} m",
                "lower left",
                pad=0.4,
                sep=3,
                color="white",
                frameon=True,
                size_vertical=height_m / 150,
            )
        ).patch.set(facecolor="black", alpha=0.6)
        if name == "uncertainty":
            bound = math.log(len(env["classes"]))
            bar = fig.colorbar(
                ScalarMappable(PowerNorm(UNCERTAINTY_GAMMA, 0.0, bound), cmap="inferno"),
                ax=ax,
                orientation="horizontal",
                shrink=0.9,
            )
            ticks = [0.0, bound / 4, bound]  # the middle of a square-root scale is ln K / 4
            bar.set_ticks(ticks, labels=[f"{t:.2f}" if t else "0" for t in ticks])
            bar.minorticks_off()
            bar.set_label(
                f"mutual information, nats (0 to ln {len(env['classes'])}, square-root scale)"
            )
        elif name == "coverage":
            bar = fig.colorbar(
                ScalarMappable(LogNorm(1, COVERAGE_MAX_HITS), cmap="viridis"),
                ax=ax,
                orientation="horizontal",
                shrink=0.9,
            )
            ticks = [2**k for k in range(int(math.log2(COVERAGE_MAX_HITS)) + 1)]
            bar.set_ticks(ticks, labels=[str(t) for t in ticks])
            bar.minorticks_off()
            bar.set_label(f"frames that saw the cell (≥ {COVERAGE_MAX_HITS} at the top)")
    keyed = [
        ax for ax, name in zip(axes, panels, strict=True) if name in ("ground truth", "semantics")
    ]
    if keyed:
        handles = [
            Patch(
                facecolor=np.array(colours[int(c["id"])]) / 255,
                edgecolor="black",
                label=str(c["name"]),
            )
            for c in classes
        ]
        fig.legend(
            handles=handles,
            loc="outside lower left",
            ncols=min(len(handles), 6),
            title="classes",
            fontsize=8,
            title_fontsize=8,
            frameon=False,
        )
    if title:
        fig.suptitle(title)
    return fig


def _mission_maps(
    client: GroundStation,
    env: JSONObject,
    r: CampaignRow,
    pictures: Path,
    world: World | None,
) -> list[str]:
    lines = [f"## Mission {r.mission_index}", ""]
    stem = f"mission{r.mission_index}"
    shown = map_pictures(client, int(env["id"]), r.mission_id, keep=pictures / stem)
    fig = maps_figure(shown, env, world, title=f"after mission {r.mission_index}")
    fig.savefig(pictures / f"{stem}-maps.png", dpi=110)
    lines.append(f"![maps after mission {r.mission_index}](maps/{stem}-maps.png)")
    lines.append("")
    names = (["ground truth"] if world is not None else []) + list(LAYERS)
    lines += [f"- {CAPTIONS[n]}" for n in names]
    full = [
        f"[{layer}](maps/{stem}-{layer}.png)"
        for layer in LAYERS
        if isinstance(shown[layer], np.ndarray)
    ]
    if full:
        lines.append(f"- the service's pictures at full size: {', '.join(full)}")
    return [*lines, ""]


def write_report(
    out: Path,
    client: GroundStation,
    env_id: int,
    rows: list[CampaignRow],
    station_env: dict[str, str],
    profile: DemoProfile,
    seconds: float,
    budgets: str,
    world: World | None = None,
) -> Path:
    """``report.md`` in ``out``: the run's set-up and budgets, the per-mission table, the mIoU
    plot and each mission's maps (beside the ``world``'s ground truth when given); returns
    its path."""
    pictures = out / "maps"
    pictures.mkdir(parents=True, exist_ok=True)
    ipp(["history", str(env_id), "--plot", str(out / "miou.png")], station_env)
    lines = [
        f"# Demo report: profile `{profile.name}`, {len(rows)} missions",
        "",
        f"World: synthetic {profile.world_style} style, {profile.world_size_px}² cells at "
        f"{profile.resolution_m} m, pretrained on {profile.pretraining_view} views; "
        f"camera {profile.camera_px}² px at {profile.altitude_m:.1f} m; "
        f"budget {profile.budget_s:.0f} s per mission; ERFNet `{profile.model_width}`, "
        f"T = {profile.mc_samples}; α = {profile.alpha}, β = {profile.beta:.0%}. "
        f"{budgets} Wall time {seconds / 60:.1f} min. Every number below comes from this run.",
        "",
        *_report_table(history := client.history(env_id), rows),
        "",
        *_wait_table(history),
        "",
        "![mIoU over missions and labelled pixels](miou.png)",
        "",
    ]
    env = client.get_environment(env_id)
    for r in rows:
        lines += _mission_maps(client, env, r, pictures, world)
    report = out / "report.md"
    report.write_text("\n".join(lines))
    return report
