"""The demo's report: the training budget it ran under, the per-mission table (pretrained
first) and each mission's maps, written as ``report.md``."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from mission_sim.campaign import CampaignRow
from mission_sim.client import GroundStation, JSONObject, ServiceError
from mission_sim.station import ipp

if TYPE_CHECKING:
    from mission_sim.demo import DemoProfile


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
        "its first epoch, and its model promoted (the wait before the next mission plans):",
        "",
        "| mission | queued | started | first epoch | promoted |",
        "|---:|---:|---:|---:|---:|",
    ]
    for h in waited:
        w = h["wait"]
        cells = [
            "-" if w.get(k) is None else f"{float(w[k]):.1f}"
            for k in ("queued_s", "started_s", "first_epoch_s", "promoted_s")
        ]
        lines.append(f"| {h['mission_index']} | " + " | ".join(cells) + " |")
    return lines


def _mission_maps(client: GroundStation, env_id: int, r: CampaignRow, pictures: Path) -> list[str]:
    lines = [f"## Mission {r.mission_index}", ""]
    for layer in ("semantics", "uncertainty", "coverage"):
        try:
            picture = client.map_png(env_id, layer, mission_id=r.mission_id)
        except ServiceError as exc:
            lines.append(f"({layer}: {exc.detail})")
            continue
        name = f"mission{r.mission_index}-{layer}.png"
        (pictures / name).write_bytes(picture)
        lines.append(f"![{layer} map after mission {r.mission_index}](maps/{name})")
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
) -> Path:
    """``report.md`` in ``out``: the run's set-up and budgets, the per-mission table, the mIoU
    plot and each mission's maps; returns its path."""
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
    for r in rows:
        lines += _mission_maps(client, env_id, r, pictures)
    report = out / "report.md"
    report.write_text("\n".join(lines))
    return report
