"""``kill -9`` of the service in the middle of a burst of frame uploads and answers, and of a
worker in the middle of a training run, on real processes and a SQLite file: the database
passes ``PRAGMA integrity_check``, every acknowledged frame and answer is there, the
clients' retries finish the missions, and the job is run again by the next worker."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from sqlalchemy import func, select, text
from sqlalchemy.orm import Session, sessionmaker

from mission_sim.client import GroundStation, Pose, ServiceError
from mission_sim.station import free_port
from service.core import queue
from service.core.auth import Role, create_token
from service.core.db import engine_from_settings, make_sessionmaker, unit_of_work
from service.core.migrate import upgrade
from service.core.models import (
    Evaluation,
    Frame,
    Job,
    LabelTask,
    Mission,
    PixelAnswer,
    Principal,
)
from service.core.settings import Settings
from tests.support.api import TINY_ENV, TINY_MISSION, png
from tests.support.seed import seed_labelled_area, seed_labelling_mission
from tests.support.servers import start_serve

pytestmark = pytest.mark.slow

FRAMES = 24
ANNOTATORS = 3


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    settings = Settings(data_dir=tmp_path / "data", profile="tiny", job_heartbeat_s=0.5,
                        job_poll_s=0.2, job_stale_after_s=3.0, cache_dir=tmp_path / "cache")
    settings.data_dir.mkdir(parents=True)
    upgrade(settings.effective_database_url)
    return settings


@pytest.fixture
def sessions(settings: Settings) -> Iterator[sessionmaker[Session]]:
    engine = engine_from_settings(settings)
    yield make_sessionmaker(engine)
    engine.dispose()


def integrity(sessions: sessionmaker[Session]) -> str:
    with sessions() as session:
        return str(session.execute(text("PRAGMA integrity_check")).scalar())


def test_kill_9_of_the_service_mid_burst(settings: Settings,
                                         sessions: sessionmaker[Session]) -> None:
    tokens: dict[str, str] = {}
    with unit_of_work(sessions) as session:
        seeded = seed_labelling_mission(session, tasks=6, queries_per_task=40)
        for role, name in [("operator", "op"), ("vehicle", "uav"),
                           *[("annotator", f"ann-{i}") for i in range(ANNOTATORS)]]:
            _p, tokens[name] = create_token(session=session, role=Role(role), name=name)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = start_serve(settings, port, settings.data_dir / "serve.log")
    try:
        with GroundStation(url, tokens["op"]) as operator:
            env = operator.create_environment(**TINY_ENV)
            mission = operator.create_mission(int(env["id"]), TINY_MISSION)
        mission_id = int(mission["id"])
        frames_acked: dict[int, str] = {}
        answers_acked: set[tuple[int, int, str]] = set()
        stop = threading.Event()
        lock = threading.Lock()

        def fly() -> None:
            with GroundStation(url, tokens["uav"], retries=0, timeout=10) as uav:
                for seq in range(FRAMES):
                    image = png(48, seed=seq)
                    try:
                        uav.upload_frame(mission_id, image_png=image, seq=seq,
                                         kind="waypoint" if seq % 3 == 0 else "in_between",
                                         pose=Pose(14.4 + seq, 14.4, 14.4))
                    except (httpx.HTTPError, ServiceError):
                        return
                    with lock:
                        frames_acked[seq] = hashlib.sha256(image).hexdigest()

        def annotate(name: str) -> None:
            with GroundStation(url, tokens[name], retries=0, timeout=10) as client:
                while not stop.is_set():
                    try:
                        lease = client.lease_task()
                        if lease is None:
                            return
                        for query in lease.queries:  # one answer per request: a burst
                            client.answer(lease.task_id, [(query.id, 1 + query.id % 6)])
                            with lock:
                                answers_acked.add((query.id, 1 + query.id % 6, name))
                    except (httpx.HTTPError, ServiceError):
                        return

        threads = [threading.Thread(target=fly)] + [
            threading.Thread(target=annotate, args=(f"ann-{i}",)) for i in range(ANNOTATORS)
        ]
        for thread in threads:
            thread.start()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # mid-burst: some of each acknowledged, not all
            with lock:
                if len(frames_acked) >= 4 and len(answers_acked) >= 20:
                    break
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        stop.set()
        for thread in threads:
            thread.join(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert 4 <= len(frames_acked) < FRAMES and len(answers_acked) >= 20

    assert integrity(sessions) == "ok"
    with sessions() as session:
        stored = dict(session.execute(
            select(Frame.seq, Frame.sha256).where(Frame.mission_id == mission_id)).all())
        given = set(session.execute(
            select(PixelAnswer.query_id, PixelAnswer.class_id, Principal.name)
            .join(Principal, Principal.id == PixelAnswer.principal_id)
        ).all())
    assert {s: stored.get(s) for s in frames_acked} == frames_acked
    assert answers_acked <= given

    # The clients retry: every frame again (the stored ones are a no-op), complete, label.
    proc = start_serve(settings, port, settings.data_dir / "serve.log")
    try:
        with GroundStation(url, tokens["uav"]) as uav:
            for seq in range(FRAMES):
                uav.upload_frame(mission_id, image_png=png(48, seed=seq), seq=seq,
                                 kind="waypoint" if seq % 3 == 0 else "in_between",
                                 pose=Pose(14.4 + seq, 14.4, 14.4))
            assert uav.complete_mission(mission_id, wait=False)["status"] == "completing"
            # A worker runs the completion (claimed before any training queued meanwhile).
            worker = subprocess.run(
                [sys.executable, "-m", "service.cli", "worker", "--max-jobs", "1"],
                env={**os.environ, **settings.as_env()}, timeout=300, check=True,
            )
            assert worker.returncode == 0
            assert uav.get_mission(mission_id)["status"] == "labelling"
        for name in (f"ann-{i}" for i in range(ANNOTATORS)):
            with GroundStation(url, tokens[name]) as client:
                while (lease := client.lease_task()) is not None:
                    client.answer(lease.task_id, [(q.id, 1) for q in lease.queries])
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    assert integrity(sessions) == "ok"
    with sessions() as session:
        assert session.scalar(select(func.count()).select_from(Frame)
                              .where(Frame.mission_id == mission_id)) == FRAMES
        for done in (mission_id, seeded.mission_id):
            status = session.scalar(select(Mission.status).where(Mission.id == done))
            assert status == "training", (done, status)
            assert session.scalar(select(func.count()).select_from(LabelTask).where(
                LabelTask.mission_id == done, LabelTask.status != "done")) == 0
        jobs = session.scalars(select(Job.mission_id).where(Job.kind == "train")).all()
    assert sorted(jobs) == sorted([mission_id, seeded.mission_id])  # each queued once


def test_kill_9_of_a_worker_mid_training(settings: Settings,
                                         sessions: sessionmaker[Session]) -> None:
    with unit_of_work(sessions) as session:
        seeded = seed_labelled_area(session)
        job_id = queue.enqueue_training(session, environment_id=seeded.env_id,
                                        mission_id=seeded.mission_id).id
    command = [sys.executable, "-m", "service.cli", "worker", "--max-jobs", "1"]
    env = {**os.environ, **settings.as_env()}
    first = subprocess.Popen(command, env=env)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            with sessions() as session:
                job = session.get(Job, job_id)
                assert job is not None
                if job.status == "running" and job.progress.get("stage") == "fitting":
                    break
            time.sleep(0.1)
        else:
            raise AssertionError("the job never started fitting")
        os.kill(first.pid, signal.SIGKILL)
        first.wait()
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert integrity(sessions) == "ok"
    second = subprocess.run([*command, "--idle-exit", "10"], env=env, timeout=300, check=False)
    assert second.returncode == 0
    assert integrity(sessions) == "ok"
    with sessions() as session:
        job = session.get(Job, job_id)
        assert job is not None and job.status == "succeeded", job.error
        assert job.attempts == 2  # retried: the killed attempt counted
        assert session.scalar(select(func.count()).select_from(Evaluation)) == 1
