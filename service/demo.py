"""``ipp demo``: the whole loop on the embedded default, from nothing to a report.

Target and source worlds → pretraining (cached) → a real service and worker on loopback
with a fresh SQLite data dir → evaluation set → N missions flown by the simulated vehicle
(frontier planner) → oracle annotation over REST → re-training after each mission → the
per-mission table and a report folder with the mIoU plot and the maps of every mission.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from mission_sim.camera import Camera
from mission_sim.campaign import CampaignRow, run_campaign
from mission_sim.client import GroundStation
from mission_sim.evalset import upload_evaluation_set
from mission_sim.vehicle import MissionSpec
from mission_sim.world import World, generate_world, save_world
from service.core.auth import Role, create_token
from service.core.db import engine_from_settings, make_sessionmaker, unit_of_work
from service.core.migrate import upgrade
from service.core.models import Job
from service.core.processes import child_env, die_with_parent, stop_process
from service.core.settings import Settings
from service.jobs import queue
from service.learning.history import rows as history_rows
from service.learning.plots import plot_history
from service.missions.flights import get_environment
from service.profiles import Profile


@dataclass(frozen=True)
class DemoResult:
    rows: list[CampaignRow]
    report: Path
    seconds: float


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def running_service(settings: Settings, log: Path) -> Iterator[str]:
    """``ipp serve`` (with its embedded worker) as a child process; stopped cleanly."""
    url = f"http://{settings.host}:{settings.port}"
    with log.open("w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve"],
            env=child_env({**os.environ, **settings.as_env()}),
            preexec_fn=die_with_parent(signal.SIGTERM),  # no server outlives the demo
            stdout=out,
            stderr=subprocess.STDOUT,
        )
        try:
            deadline = time.monotonic() + 120
            while True:
                if proc.poll() is not None:
                    raise RuntimeError(f"the service exited with {proc.returncode}; see {log}")
                try:
                    if httpx.get(f"{url}/health", timeout=2).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the service did not start within 120 s; see {log}")
                time.sleep(0.2)
            yield url
        finally:
            # uvicorn shuts down, then `ipp serve` stops its worker and the worker its job
            stop_process(proc, timeout_s=60)


def _tokens(settings: Settings) -> dict[str, str]:
    engine = engine_from_settings(settings)
    tokens = {}
    with unit_of_work(make_sessionmaker(engine)) as session:
        for role in Role:
            _principal, tokens[role.value] = create_token(
                session=session, role=role, name=f"demo-{role.value}"
            )
    engine.dispose()
    return tokens


def _pretrain(settings: Settings, env_id: int, console: Console) -> None:
    """Queue version 0 (source-world pretraining) and follow it; the service's worker runs
    it, from the cache when this configuration was pretrained before."""
    engine = engine_from_settings(settings)
    sessions = make_sessionmaker(engine)
    with unit_of_work(sessions) as session:
        job_id = queue.enqueue(
            session, kind="pretrain", environment_id=env_id, payload={"init": "source"}
        ).id
    with Progress(
        TextColumn("[bold]pretraining[/bold] {task.description}"),
        BarColumn(),
        TimeElapsedColumn(),
        console=console,
    ) as bars:
        bar = bars.add_task("queued", total=None)
        while True:
            with sessions() as session:
                job = session.get(Job, job_id)
                assert job is not None
                status, progress, error = job.status, dict(job.progress), job.error
            if status in ("succeeded", "failed", "cancelled"):
                break
            epoch = progress.get("epoch")
            bars.update(bar, description=f"{status} epoch {epoch}" if epoch is not None else status)
            time.sleep(0.5)
    engine.dispose()
    if status != "succeeded":
        raise RuntimeError(f"pretraining {status}: {error}")


def _write_report(
    out: Path,
    url: str,
    token: str,
    env_id: int,
    rows: list[CampaignRow],
    settings: Settings,
    profile: Profile,
    seconds: float,
) -> Path:
    pictures = out / "maps"
    pictures.mkdir(parents=True, exist_ok=True)
    engine = engine_from_settings(settings)
    with make_sessionmaker(engine)() as session:
        history = history_rows(session, get_environment(session, env_id))
    engine.dispose()
    plot_history(history, out / "miou.png")
    headers = {"Authorization": f"Bearer {token}"}
    lines = [
        f"# Demo report: profile `{profile.name}`, {len(rows)} missions",
        "",
        f"World: synthetic target style, {profile.world_size_px}² cells at "
        f"{profile.resolution_m} m; camera {profile.camera_px}² px at {profile.altitude_m:.1f} m; "
        f"budget {profile.budget_s:.0f} s per mission; ERFNet `{profile.model_width}`, "
        f"T = {profile.mc_samples}; α = {profile.alpha}, β = {profile.beta:.0%}. "
        f"Wall time {seconds / 60:.1f} min. Every number below comes from this run.",
        "",
        "| mission | waypoint frames | in-between frames | human pixels | pseudo pixels | "
        "mIoU | accuracy | model |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for h in history:
        if h.mission_id is None:
            lines.append(
                f"| pretrained | - | - | 0 | 0 | {100 * h.miou:.1f} % | "
                f"{100 * h.accuracy:.1f} % | v{h.model_version} |"
            )
    for r in rows:
        lines.append(
            f"| {r.mission_index} | {r.waypoint_frames} | {r.in_between_frames} | "
            f"{r.human_pixels if r.human_pixels is not None else '-'} | "
            f"{r.pseudo_pixels if r.pseudo_pixels is not None else '-'} | "
            f"{'-' if r.miou is None else f'{100 * r.miou:.1f} %'} | "
            f"{'-' if r.accuracy is None else f'{100 * r.accuracy:.1f} %'} | "
            f"{'-' if r.model_version is None else f'v{r.model_version}'} |"
        )
    lines += ["", "![mIoU over missions and labelled pixels](miou.png)", ""]
    with httpx.Client(base_url=url, headers=headers, timeout=120) as http:
        for r in rows:
            lines.append(f"## Mission {r.mission_index}")
            lines.append("")
            for layer in ("semantics", "uncertainty", "coverage"):
                response = http.get(
                    f"/environments/{env_id}/maps/{layer}.png", params={"mission_id": r.mission_id}
                )
                if response.status_code != 200:
                    lines.append(f"({layer}: {response.json().get('detail')})")
                    continue
                name = f"mission{r.mission_index}-{layer}.png"
                (pictures / name).write_bytes(response.content)
                lines.append(f"![{layer} map after mission {r.mission_index}](maps/{name})")
            lines.append("")
    report = out / "report.md"
    report.write_text("\n".join(lines))
    return report


def run_demo(
    profile: Profile, out: Path, *, console: Console | None = None, keep_data: bool = False
) -> DemoResult:
    console = console or Console()
    started = time.monotonic()
    out = out.resolve()
    data_dir = out / "data"
    if data_dir.exists() and not keep_data:
        shutil.rmtree(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    settings = Settings(
        data_dir=data_dir,
        profile=profile.name,
        host="127.0.0.1",
        port=_free_port(),
        embedded_worker=True,
        profile_file=out / "profile.json",
    )
    # The service and its worker run exactly this profile, overrides included.
    (out / "profile.json").write_text(profile.model_dump_json(indent=2))
    with console.status("generating the target world"):
        world: World = generate_world(
            size=profile.world_size_px,
            seed=profile.world_seed,
            style="target",
            resolution_m=profile.resolution_m,
        )
        save_world(world, out / "world")
    upgrade(settings.effective_database_url)
    tokens = _tokens(settings)
    console.print(f"service data in {data_dir}; operator token {tokens['operator']}")
    with running_service(settings, out / "service.log") as url:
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
            _pretrain(settings, env_id, console)
            spec = MissionSpec(
                planner=profile.planner,
                budget_s=profile.budget_s,
                altitude_m=profile.altitude_m,
                camera_px=profile.camera_px,
                half_fov_deg=profile.half_fov_deg,
                v_max=profile.v_max,
                a_max=profile.a_max,
                capture_spacing_m=profile.capture_spacing_m,
                human_strategy=profile.human_strategy,  # type: ignore[arg-type]
                pseudo_strategy=profile.pseudo_strategy,  # type: ignore[arg-type]
                human_alpha=profile.alpha,
                human_beta=profile.beta,
                pseudo_alpha=profile.alpha,
                pseudo_beta=profile.beta,
                step_px=profile.step_px,
                c_u=profile.c_u,
            )
        rows = run_campaign(
            base_url=url,
            operator_token=tokens["operator"],
            vehicle_token=tokens["vehicle"],
            annotator_tokens=tokens["annotator"],
            world=world,
            mission_spec=spec,
            missions=profile.missions,
            env_id=env_id,
            console=console,
            training_timeout_s=3600.0,
            poll_s=1.0,
        )
        seconds = time.monotonic() - started
        report = _write_report(
            out, url, tokens["operator"], env_id, rows, settings, profile, seconds
        )
    console.print(f"report: {report}  ({seconds / 60:.1f} min)")
    return DemoResult(rows, report, seconds)
