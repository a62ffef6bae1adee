"""``ipp watch``: the real CLI against a real server on loopback prints one line per event of
its area (a tiny flight's real events), resumes a dropped stream without a loss or a repeat,
and exits with 130 on Ctrl-C."""

from __future__ import annotations

import datetime as dt
import io
import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from rich.console import Console
from sqlalchemy.orm import Session
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.core.events import record_event
from service.watch import Watcher, summary
from tests.support.api import TINY_ENV, TINY_MISSION, meta, png
from tests.support.servers import LiveServer, live_server


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "service.cli", "watch", *args]


def fly(live: LiveServer) -> tuple[int, int, dict[str, str]]:
    """An area with a mission, its first frame and one waypoint, over HTTP."""
    token = live.token("operator")
    with httpx.Client(base_url=live.base_url, timeout=60,
                      headers={"Authorization": f"Bearer {token}"}) as http:
        env = http.post("/environments", json=TINY_ENV).json()
        http.post("/environments", json={**TINY_ENV, "name": "elsewhere"})
        mission = http.post(f"/environments/{env['id']}/missions", json=TINY_MISSION).json()
        pose = mission["start_pose"]
        r = http.post(f"/missions/{mission['id']}/frames",
                      files={"image": ("f.png", png(), "image/png")},
                      data={"meta": meta(0, pose["x"], pose["y"], pose["z"])})
        assert r.status_code == 201, r.text
        step = http.get(f"/missions/{mission['id']}/next-waypoint")
        assert step.status_code == 200, step.text
    return env["id"], mission["id"], {"token": token}


@pytest.fixture
def server(tmp_path: Path) -> Iterator[LiveServer]:
    with live_server(tmp_path / "data") as live:
        yield live


def test_watch_once_prints_the_areas_events(server: LiveServer) -> None:
    env_id, mission_id, auth = fly(server)
    done = subprocess.run(
        cli(str(env_id), "--once", "--url", server.base_url),
        env={**os.environ, "IPP_TOKEN": auth["token"], "COLUMNS": "200"},
        capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    kinds = [line.split()[1] for line in lines]
    # Fusion runs behind the upload (the pipeline): its event may come before or after the
    # waypoint's, never before the frame's.
    assert kinds[:2] == ["mission.status", "frame.stored"]
    assert sorted(kinds[2:]) == ["frame.fused", "waypoint.planned"]
    assert f"mission {mission_id} is flying" in lines[0]
    assert f"mission {mission_id}: frame" in lines[1] and "waypoint" in lines[1]
    # Only this area's, and the refusals: a bad token, an unknown area.
    bad = subprocess.run(cli(str(env_id), "--once", "--url", server.base_url, "--token", "x"),
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1 and "401" in bad.stdout
    unknown = subprocess.run(cli("999", "--once", "--url", server.base_url),
                             env={**os.environ, "IPP_TOKEN": auth["token"]},
                             capture_output=True, text=True, timeout=120)
    assert unknown.returncode == 1 and "Environment 999" in unknown.stdout


class DropStreams:
    """Cut every /events connection after ``after`` events (an abrupt end, as a network
    drop looks to the client)."""

    def __init__(self, app: ASGIApp, after: int) -> None:
        self.app, self.after, self.drops = app, after, 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] != "/events":
            await self.app(scope, receive, send)
            return
        sent = 0

        async def counting(message: Message) -> None:
            nonlocal sent
            await send(message)
            if message["type"] == "http.response.body" and b"\nid: " in b"\n" + message.get(
                "body", b""
            ):
                sent += 1
                if sent >= self.after:
                    self.drops += 1
                    raise ConnectionResetError("dropped by the test")

        await self.app(scope, receive, counting)


def test_a_dropped_stream_is_resumed_without_a_loss_or_a_repeat(tmp_path: Path) -> None:
    drops: list[DropStreams] = []

    def wrap(app: ASGIApp) -> ASGIApp:
        drops.append(DropStreams(app, after=2))
        return drops[0]

    with live_server(tmp_path / "data", wrap=wrap) as live:
        with live.session() as session:
            from service.core.models import Environment

            env = Environment(name="a", width_m=10.0, height_m=10.0, resolution_m=1.0,
                              classes=[{"id": 0, "name": "void", "color": [0, 0, 0]}])
            session.add(env)
            session.commit()
            env_id = env.id
        for epoch in range(7):
            with Session(live.engine) as session:
                record_event(session, kind="job.epoch", environment_id=env_id, job_id=3,
                             epoch=epoch, epochs=7, val_miou=0.5 + epoch / 100)
                session.commit()
        out = io.StringIO()
        watcher = Watcher(url=live.base_url, token=live.token("annotator"),
                          environment_id=env_id, console=Console(file=out, width=200))
        try:
            watcher.follow(max_reconnects=10, max_events=7)
        finally:
            watcher.close()
    printed = out.getvalue().splitlines()
    epochs = [line for line in printed if "job.epoch" in line]
    assert [re.search(r": epoch (\d+/7),", line).group(1) for line in epochs  # type: ignore[union-attr]
            ] == [f"{i + 1}/7" for i in range(7)]
    assert drops[0].drops >= 3  # every 2 events the connection went, and came back
    lost = [line for line in printed if "connection lost" in line]
    assert len(lost) >= 3
    assert sum("connection back after" in line for line in printed) == len(lost)


def test_an_outage_is_said_once_with_its_time_not_at_every_retry(
    monkeypatch: pytest.MonkeyPatch
) -> None:
    """"connection lost" was printed at every retry (every 5 s), without a time."""
    import service.watch
    from mission_sim.station import free_port

    monkeypatch.setattr(service.watch, "RECONNECT_S", (0.01,))
    out = io.StringIO()
    watcher = Watcher(url=f"http://127.0.0.1:{free_port()}", token="t", environment_id=1,
                      console=Console(file=out, width=200))
    try:
        with pytest.raises(service.watch.WatchError, match="gave up after 5 reconnections"):
            watcher.follow(max_reconnects=5)
    finally:
        watcher.close()
    (said,) = [line for line in out.getvalue().splitlines() if line.strip()]
    assert re.match(r"^\d\d:\d\d:\d\d  connection lost \(ConnectError: .*\); reconnecting, "
                    r"from event 0 on$", said), said


def test_watch_names_versions_by_number_from_the_area(server: LiveServer) -> None:
    """An event before --after promoted the version: its number comes from the area's list."""
    from service.core.models import Environment, ModelVersion

    with server.session() as session:
        env = Environment(name="a", width_m=10.0, height_m=10.0, resolution_m=1.0,
                          classes=[{"id": 0, "name": "void", "color": [0, 0, 0]}])
        session.add(env)
        session.flush()
        version = ModelVersion(environment_id=env.id, version=3, checkpoint_path="x",
                               width="tiny")
        session.add(version)
        session.flush()
        record_event(session, kind="maps.rebuilt", environment_id=env.id, job_id=2,
                     model_version_id=version.id)
        session.commit()
        env_id, version_id = env.id, version.id
    assert version_id != 3
    out = io.StringIO()
    watcher = Watcher(url=server.base_url, token=server.token("operator"),
                      environment_id=env_id, console=Console(file=out, width=200))
    try:
        assert watcher.once() == 1
    finally:
        watcher.close()
    assert out.getvalue().rstrip().endswith("maps rebuilt with v3 (job 2)"), out.getvalue()


def test_ctrl_c_exits_with_130(server: LiveServer) -> None:
    env_id, _mission_id, auth = fly(server)
    watch = subprocess.Popen(
        cli(str(env_id), "--url", server.base_url, "--token", auth["token"]),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "COLUMNS": "200"})
    try:
        assert watch.stdout is not None
        first = watch.stdout.readline()  # it follows: the events already there come first
        assert "mission.status" in first, first
        watch.send_signal(signal.SIGINT)
        assert watch.wait(timeout=30) == 130
    finally:
        if watch.poll() is None:
            watch.kill()
            watch.wait()
        if watch.stdout is not None:
            watch.stdout.close()


@pytest.mark.parametrize("kind,data,needle", [
    ("frame.fused", {"mission_id": 1, "frame_ids": [4, 5, 6], "map_version": None},
     "frames 4..6 fused with the initial model"),
    ("waypoint.planned", {"mission_id": 1, "done": True, "budget_left_s": 2.0},
     "no next waypoint (2.0 s left)"),
    ("job.failed", {"job_id": 2, "job_kind": "train", "error": "ValueError: no labels"},
     "job 2 (train) failed: ValueError: no labels"),
    ("model.promoted", {"model_version_id": 9, "version": 2, "val_miou": 0.41234, "job_id": 5},
     "v2 is current (promoted by job 5), val mIoU 41.2 %"),
    # versions by number (v3), not "model 4" (its id); a sentence, not JSON
    ("model.activated", {"model_version_id": 4, "version": 1, "previous_model_version_id": 9,
                         "reason": "rollback", "job_id": 7},
     "v1 is current: rolled back from v2 by an operator; the maps are rebuilt with it (job 7)"),
    ("model.activated", {"model_version_id": 9, "version": 2, "previous_model_version_id": 4,
                         "reason": "activate", "job_id": 8},
     "v2 is current: activated; was v1 by an operator; the maps are rebuilt with it (job 8)"),
    ("maps.rebuilt", {"job_id": 7, "model_version_id": 4}, "maps rebuilt with v1 (job 7)"),
    ("maps.rebuilt", {"job_id": 7, "model_version_id": 99},
     "maps rebuilt with model version id 99 (job 7)"),  # not the area's: said as an id
    ("frame.fused", {"mission_id": 1, "frame_ids": [4], "map_version": 9},
     "frame 4 fused with v2"),
    # pretraining's epochs with their total, beside its steps
    ("job.epoch", {"job_id": 3, "job_kind": "pretrain", "epoch": 2, "epochs": 45, "step": 30,
                   "max_steps": 450, "val_miou": 0.25}, "job 3: step 30/450 (epoch 3/45), "
     "val mIoU 25.0 %"),
    ("labeling.progress", {"mission_id": 1, "answered": 3, "total": 10, "tasks": 2,
                           "tasks_done": 0}, "3/10 queries answered, 0/2 tasks done"),
])
def test_summaries(kind: str, data: dict[str, Any], needle: str) -> None:
    assert summary({"kind": kind, "data": data}, {4: 1, 9: 2}).endswith(needle)


def test_the_watch_line_has_the_local_time() -> None:
    from service.watch import line

    at = "2026-12-16T10:00:00+00:00"
    got = line({"kind": "mission.status", "created_at": at,
                "data": {"mission_id": 1, "status": "done"}})
    local = dt.datetime.fromisoformat(at).astimezone().strftime("%H:%M:%S")
    assert got.startswith(f"{local}  mission.status") and got.endswith("mission 1 is done")
