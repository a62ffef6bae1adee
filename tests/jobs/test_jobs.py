"""The job queue and the worker: atomic claims, stale heartbeats, retries, cancellation,
and the whole train → evaluate → promote → rebuild chain on real processes."""

from __future__ import annotations

import datetime as dt
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from service.core import queue
from service.core.db import engine_from_settings, make_sessionmaker, unit_of_work
from service.core.events import events_after
from service.core.migrate import upgrade
from service.core.models import (
    Environment,
    Evaluation,
    Job,
    MapSnapshot,
    Mission,
    ModelVersion,
    PseudoLabel,
    utcnow,
)
from service.core.settings import Settings
from service.jobs.worker import Worker
from service.missions import lifecycle as mission_lifecycle
from service.learning.history import rows as history_rows
from tests.support.processes import job_process
from tests.support.seed import seed_labelled_area


def test_claim_is_exclusive_and_oldest_first(db_session: Session) -> None:
    seeded = seed_labelled_area(db_session, frames=1, queries=5)
    first = queue.enqueue(db_session, kind="train", environment_id=seeded.env_id)
    second = queue.enqueue(db_session, kind="rebuild_maps", environment_id=seeded.env_id)
    a = queue.claim(db_session, worker="a")
    b = queue.claim(db_session, worker="b")
    assert (a.id, a.worker, a.status, a.attempts) == (first.id, "a", "running", 1)
    assert b is not None and b.id == second.id
    assert queue.claim(db_session, worker="c") is None


def test_stale_job_is_requeued_then_fails_after_its_attempts(
    db_session: Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("IPP_JOB_MAX_ATTEMPTS", "2")
    seeded = seed_labelled_area(db_session, frames=1, queries=5)
    job = queue.enqueue(db_session, kind="train", environment_id=seeded.env_id,
                        mission_id=seeded.mission_id)
    for attempt in (1, 2):
        claimed = queue.claim(db_session, worker=f"w{attempt}")
        assert claimed is not None and claimed.attempts == attempt
        claimed.heartbeat_at = claimed.heartbeat_at - dt.timedelta(seconds=120)
        db_session.flush()
        assert mission_lifecycle.requeue_stale(db_session, stale_after_s=60) == [job.id]
    db_session.refresh(job)
    assert job.status == "failed" and "stopped heartbeating" in (job.error or "")
    mission = db_session.get(Mission, seeded.mission_id)  # not left 'training' for ever
    assert mission is not None and mission.status == "failed"
    assert "stopped heartbeating" in (mission.error or "")


def test_heartbeat_reports_cancellation(db_session: Session) -> None:
    seeded = seed_labelled_area(db_session, frames=1, queries=5)
    queue.enqueue(db_session, kind="train", environment_id=seeded.env_id)
    job = queue.claim(db_session, worker="w")
    assert job is not None and queue.heartbeat(db_session, job.id, "w")
    queue.cancel(db_session, job)
    assert not queue.heartbeat(db_session, job.id, "w")
    assert not queue.heartbeat(db_session, job.id, "someone-else")


def test_training_queued_once_per_area(db_session: Session) -> None:
    seeded = seed_labelled_area(db_session, frames=1, queries=5)
    queue.enqueue_training(db_session, environment_id=seeded.env_id, mission_id=None)
    with pytest.raises(Exception, match="already"):
        queue.enqueue_training(db_session, environment_id=seeded.env_id, mission_id=None)


def test_a_failed_attempt_is_retried_then_fails_the_job_and_its_mission(
    db_session: Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("IPP_JOB_MAX_ATTEMPTS", "2")
    seeded = seed_labelled_area(db_session, frames=1, queries=5)
    job = queue.enqueue(db_session, kind="train", environment_id=seeded.env_id,
                        mission_id=seeded.mission_id)
    claimed = queue.claim(db_session, worker="w1")
    assert claimed is not None
    assert mission_lifecycle.fail_attempt(db_session, job.id, "someone-else", error="x") is None
    assert mission_lifecycle.fail_attempt(db_session, job.id, "w1", error="job process was killed by "
                              "SIGKILL") == "queued"
    mission = db_session.get(Mission, seeded.mission_id)
    assert mission is not None and mission.status == "training"  # it is retried
    assert queue.claim(db_session, worker="w2") is not None
    assert mission_lifecycle.fail_attempt(db_session, job.id, "w2", error="job process was killed by "
                              "SIGKILL") == "failed"
    db_session.refresh(job)
    db_session.refresh(mission)
    assert (job.status, job.attempts) == ("failed", 2)
    assert mission.status == "failed"
    assert mission.error is not None and "after 2 attempts" in mission.error
    assert "SIGKILL" in mission.error and mission.error.startswith("train job")


def test_an_attempt_killed_after_its_promotion_succeeded(db_session: Session) -> None:
    """The promotion (and the rebuild it queues) committed before the process died: the job
    did its work, so it neither fails nor trains again."""
    seeded = seed_labelled_area(db_session, frames=1, queries=5)
    job = queue.enqueue(db_session, kind="train", environment_id=seeded.env_id,
                        mission_id=seeded.mission_id)
    assert queue.claim(db_session, worker="w") is not None
    version = ModelVersion(environment_id=seeded.env_id, version=1, job_id=job.id,
                           checkpoint_path="unused.ckpt", width="tiny")
    db_session.add(version)
    db_session.flush()
    assert mission_lifecycle.fail_attempt(db_session, job.id, "w", error="killed") == "succeeded"
    db_session.refresh(job)
    assert job.status == "succeeded" and job.result["model_version_id"] == version.id
    assert "killed" in job.result["recovered"]


def test_a_completion_that_died_after_opening_its_tasks_succeeded(db_session: Session) -> None:
    """The completion's last commit (tasks open, the mission moved on) went in before its
    process died, or before its worker stopped heart-beating: the job did its work. It
    succeeds and is not retried (a retry fails on a mission that is no longer completing)."""
    seeded = seed_labelled_area(db_session, frames=1, queries=5)
    mission = db_session.get_one(Mission, seeded.mission_id)
    assert mission.status == "training"  # its tasks were made and answered
    died = queue.enqueue(db_session, kind="complete", environment_id=seeded.env_id,
                         mission_id=seeded.mission_id)
    assert queue.claim(db_session, worker="w", kinds=("complete",)) is not None
    assert mission_lifecycle.fail_attempt(db_session, died.id, "w", error="killed") == "succeeded"
    db_session.refresh(died)
    assert died.status == "succeeded" and died.attempts == 1
    assert died.result["mission_status"] == "training" and "killed" in died.result["recovered"]
    stale = queue.enqueue(db_session, kind="complete", environment_id=seeded.env_id,
                          mission_id=seeded.mission_id)
    assert queue.claim(db_session, worker="w", kinds=("complete",)) is not None
    stale.heartbeat_at = utcnow() - dt.timedelta(hours=1)
    db_session.flush()
    assert mission_lifecycle.requeue_stale(db_session, stale_after_s=60) == [stale.id]
    db_session.refresh(stale)
    assert stale.status == "succeeded" and "heartbeat" in stale.result["recovered"]
    db_session.refresh(mission)
    assert mission.status == "training" and mission.error is None


# --- real processes on a SQLite file --------------------------------------------------------


@pytest.fixture
def file_settings(tmp_path: Path) -> Settings:
    settings = Settings(data_dir=tmp_path / "data", profile="tiny", embedded_worker=False,
                        job_stale_after_s=3.0, job_heartbeat_s=0.5, job_poll_s=0.2,
                        cache_dir=tmp_path / "cache")
    settings.data_dir.mkdir(parents=True)
    upgrade(settings.effective_database_url)
    return settings


@pytest.fixture
def file_sessions(file_settings: Settings) -> sessionmaker[Session]:
    engine = engine_from_settings(file_settings)
    yield make_sessionmaker(engine)
    engine.dispose()


def _wait(sessions: sessionmaker[Session], job_id: int, statuses: set[str],
          timeout: float = 120, stage: str | None = None) -> Job:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with sessions() as session:
            job = session.get(Job, job_id)
            assert job is not None
            if job.status in statuses and (stage is None or job.progress.get("stage") == stage):
                return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} did not reach {statuses}: {job.status} {job.error}")


@pytest.mark.slow
def test_train_evaluate_promote_rebuild(file_settings: Settings,
                                        file_sessions: sessionmaker[Session]) -> None:
    with unit_of_work(file_sessions) as session:
        seeded = seed_labelled_area(session)
        job = queue.enqueue_training(session, environment_id=seeded.env_id,
                                     mission_id=seeded.mission_id)
    assert Worker(file_settings).run(max_jobs=2) == 2
    with file_sessions() as session:
        train = session.get(Job, job.id)
        assert train is not None and train.status == "succeeded", train.error
        env = session.get(Environment, seeded.env_id)
        assert env is not None and env.current_model_id is not None
        version = session.get(ModelVersion, env.current_model_id)
        assert version is not None and Path(version.checkpoint_path).exists()
        evaluation = session.scalar(select(Evaluation))
        assert evaluation is not None and 0.0 <= evaluation.miou <= 1.0
        assert evaluation.human_pixels == session.scalar(select(func.count()).select_from(
            __import__("service.core.models", fromlist=["PixelQuery"]).PixelQuery).where(
            __import__("service.core.models", fromlist=["PixelQuery"]).PixelQuery.class_id.is_not(None)))
        assert train.result["test_miou"] == pytest.approx(evaluation.miou)
        # The budget it trained with, by name and caps (tiny: one budget).
        assert train.result["training_budget"] == {
            "name": "fast", "pretrain_steps": 20, "max_epochs": 3, "patience": 2
        }
        rebuild = session.scalar(select(Job).where(Job.kind == "rebuild_maps"))
        assert rebuild is not None and rebuild.status == "succeeded", rebuild.error
        assert session.scalar(select(MapSnapshot).where(MapSnapshot.kind == "rebuild"))
        mission = session.get(Mission, seeded.mission_id)
        assert mission is not None and mission.status == "done"
        (row,) = history_rows(session, env)
        assert row.miou == evaluation.miou and row.mission_index == 1
        # The live events of it all, in order, each from the transaction of its change.
        told = [(e.kind, e.data) for e in events_after(session, 0, env.id, 1000).events]
    kinds = [k for k, _ in told]
    assert kinds[:2] == ["job.queued", "job.started"]
    epochs = [d for k, d in told if k == "job.epoch"]
    assert [d["epoch"] for d in epochs] == list(range(len(epochs))) and epochs
    assert all(d["job_id"] == job.id and d["epochs"] == train.progress.get("max_epochs", d["epochs"])
               for d in epochs)
    assert epochs[-1]["val_miou"] is None or 0.0 <= epochs[-1]["val_miou"] <= 1.0
    (promoted,) = [d for k, d in told if k == "model.promoted"]
    assert promoted == {"model_version_id": version.id, "version": version.version,
                        "val_miou": version.val_miou, "job_id": job.id}
    queued = [d for k, d in told if k == "job.queued"]
    assert [d["job_kind"] for d in queued] == ["train", "rebuild_maps"]
    assert ("job.finished", {"job_id": job.id, "job_kind": "train", "error": None}) in told
    (rebuilt,) = [d for k, d in told if k == "maps.rebuilt"]
    assert rebuilt["job_id"] == rebuild.id and rebuilt["model_version_id"] == version.id
    assert kinds[-2:] == ["mission.status", "job.finished"]  # done, then the rebuild ends
    assert told[-2][1] == {"mission_id": seeded.mission_id, "status": "done"}
    order = [kinds.index(k) for k in ("job.started", "job.epoch", "model.promoted",
                                      "maps.rebuilt")]
    assert order == sorted(order)


@pytest.mark.slow
def test_failing_job_records_error_and_keeps_the_model(
    file_settings: Settings, file_sessions: sessionmaker[Session], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("IPP_JOB_MAX_ATTEMPTS", "1")  # one try: the failure is final
    with unit_of_work(file_sessions) as session:
        seeded = seed_labelled_area(session, queries=0)  # nothing labelled: fit must refuse
        job = queue.enqueue(session, kind="train", environment_id=seeded.env_id,
                            mission_id=seeded.mission_id)
    Worker(file_settings).run(max_jobs=1)
    with file_sessions() as session:
        failed = session.get(Job, job.id)
        assert failed is not None and failed.status == "failed"
        assert "no labelled pixels" in (failed.error or "")
        env = session.get(Environment, seeded.env_id)
        assert env is not None and env.current_model_id is None
        mission = session.get(Mission, seeded.mission_id)
        assert mission is not None and mission.status == "failed"
        told = [(e.kind, e.data) for e in events_after(session, 0, env.id, 100).events]
    assert [k for k, _ in told] == ["job.queued", "job.started", "job.failed", "mission.status"]
    assert told[2][1]["error"].startswith("ValueError: environment")
    assert told[3][1] == {"mission_id": seeded.mission_id, "status": "failed"}


@pytest.mark.slow
def test_worker_killed_mid_run_is_retried_by_another(
    file_settings: Settings, file_sessions: sessionmaker[Session]
) -> None:
    with unit_of_work(file_sessions) as session:
        seeded = seed_labelled_area(session)
        job = queue.enqueue_training(session, environment_id=seeded.env_id,
                                     mission_id=seeded.mission_id)
    command = [sys.executable, "-m", "service.cli", "worker", "--max-jobs", "1"]
    first = subprocess.Popen(command, env={**os.environ, **file_settings.as_env()})
    running = _wait(file_sessions, job.id, {"running"}, stage="fitting")
    first_worker = running.worker
    os.kill(first.pid, signal.SIGKILL)
    first.wait()
    second = subprocess.Popen(command, env={**os.environ, **file_settings.as_env()})
    try:
        done = _wait(file_sessions, job.id, {"succeeded", "failed"}, timeout=180)
    finally:
        second.wait(timeout=120)
    assert done.status == "succeeded", done.error
    assert done.attempts == 2 and done.worker != first_worker
    with file_sessions() as session:
        assert session.scalar(select(func.count()).select_from(Evaluation)) == 1
        assert session.scalar(select(func.count()).select_from(ModelVersion)) == 1


def test_a_rebuild_for_a_version_no_longer_current_stores_nothing(
    file_settings: Settings, file_sessions: sessionmaker[Session], tmp_path: Path
) -> None:
    """Two workers finished two rebuilds out of order, and the older version's maps landed
    last. A rebuild makes the maps of the version it was queued for, and one whose version
    was replaced meanwhile is dropped; the mission it would have finished still is."""
    import torch

    from service.jobs.tasks import run_rebuild_maps
    from service.jobs.versions import JobRun
    from service.perception.registry import initial_model
    from service.profiles import settings_profile

    profile = settings_profile(file_settings)
    with unit_of_work(file_sessions) as session:
        seeded = seed_labelled_area(session, frames=2, queries=20)
        versions = []
        for number in (1, 2):
            path = tmp_path / f"v{number}.pt"
            torch.save(initial_model(profile.model_width, 7, profile.dropout_p).state_dict(), path)
            row = ModelVersion(environment_id=seeded.env_id, version=number,
                               checkpoint_path=str(path), width=profile.model_width)
            session.add(row)
            session.flush()
            versions.append(row.id)
        env = session.get(Environment, seeded.env_id)
        env.current_model_id = versions[1]  # v2 was activated after v1's rebuild was queued
        stale = queue.enqueue(session, kind="rebuild_maps", environment_id=seeded.env_id,
                              mission_id=seeded.mission_id,
                              payload={"model_version_id": versions[0]})
    with unit_of_work(file_sessions) as session:
        job = queue.claim(session, worker="w")
        assert job is not None and job.id == stale.id
        session.expunge(job)

    result = run_rebuild_maps(JobRun(file_settings, profile, file_sessions, job, lambda _: None))
    assert result["superseded"] and result["current_model_version_id"] == versions[1]
    with file_sessions() as session:
        assert session.scalar(select(func.count()).select_from(MapSnapshot)) == 0
        assert session.scalar(select(func.count()).select_from(PseudoLabel)) == 0
        kinds = [e.kind for e in events_after(session, 0, seeded.env_id, 1000).events]
        assert "maps.superseded" in kinds and "maps.rebuilt" not in kinds
        mission = session.get(Mission, seeded.mission_id)
        assert mission is not None and mission.status == "done"

    # The current version's rebuild makes its maps, with that version.
    with unit_of_work(file_sessions) as session:
        queue.enqueue(session, kind="rebuild_maps", environment_id=seeded.env_id,
                      mission_id=seeded.mission_id, payload={"model_version_id": versions[1]})
    with unit_of_work(file_sessions) as session:
        job = queue.claim(session, worker="w")
        assert job is not None
        session.expunge(job)
    result = run_rebuild_maps(JobRun(file_settings, profile, file_sessions, job, lambda _: None))
    assert result["model_version_id"] == versions[1] and "superseded" not in result
    with file_sessions() as session:
        (rebuilt,) = [e.data for e in events_after(session, 0, seeded.env_id, 1000).events
                      if e.kind == "maps.rebuilt"]
        assert rebuilt["model_version_id"] == versions[1]


@pytest.mark.slow
def test_a_killed_job_process_is_retried_and_its_mission_goes_on(
    file_settings: Settings, file_sessions: sessionmaker[Session]
) -> None:
    """kill -9 of the job's own process (not its worker) mid-fit is one failed attempt: the
    same worker runs it again, and the mission does not stay 'training'."""
    with unit_of_work(file_sessions) as session:
        seeded = seed_labelled_area(session)
        job = queue.enqueue_training(session, environment_id=seeded.env_id,
                                     mission_id=seeded.mission_id)
    command = [sys.executable, "-m", "service.cli", "worker", "--max-jobs", "2"]
    worker = subprocess.Popen(command, env={**os.environ, **file_settings.as_env()})
    try:
        _wait(file_sessions, job.id, {"running"}, stage="fitting")
        os.kill(job_process(job.id, worker.pid), signal.SIGKILL)
        done = _wait(file_sessions, job.id, {"succeeded", "failed"}, timeout=180)
    finally:
        worker.terminate()
        worker.wait(timeout=60)
    assert done.status == "succeeded", done.error
    assert done.attempts == 2
    with file_sessions() as session:
        told = [e.data for e in events_after(session, 0, seeded.env_id, 1000).events
                if e.kind == "job.queued" and e.data.get("retry")]
        assert [d["error"] for d in told] == ["job process was killed by SIGKILL"]
        assert session.scalar(select(func.count()).select_from(ModelVersion)) == 1
        mission = session.get(Mission, seeded.mission_id)
        assert mission is not None and mission.status != "failed"


def test_training_seed_follows_the_mission_seed_and_the_job() -> None:
    """Repeats of a campaign reuse job ids (a fresh database each); their re-trainings must
    still draw differently, and one job of one mission always the same."""
    import os
    import subprocess
    import sys

    from service.jobs.tasks import training_seed

    # The same in another process with another hash seed: a rerun of the job (another worker,
    # after a restart) trains with the same seed.
    probe = "from service.jobs.tasks import training_seed; print(training_seed(2, 0))"
    other = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                           check=True, env={**os.environ, "PYTHONHASHSEED": "12345"})
    assert int(other.stdout) == training_seed(2, 0)
    assert len({training_seed(2, s) for s in (0, 1000, 2000)}) == 3
    assert len({training_seed(j, 0) for j in (2, 5, 8)}) == 3
    assert all(0 <= training_seed(j, s) < 2**31 for j in (1, 99) for s in (0, 7))


@pytest.mark.parametrize("init", ["random", "dataset"])
def test_pretraining_makes_version_zero_where_the_area_has_test_images(
    init: str, file_settings: Settings, file_sessions: sessionmaker[Session], tmp_path: Path
) -> None:
    """Both inits end to end: version 0 stored, scored on the area's dense test images (a
    random init's checkpoint once lacked what evaluation's loader needs: KeyError)."""
    import numpy as np

    from service.core.images import encode_png

    payload: dict[str, str] = {"init": init}
    if init == "dataset":
        rng = np.random.default_rng(0)
        for split, n in (("train", 4), ("val", 1)):
            for folder in ("images", "labels"):
                (tmp_path / "ds" / split / folder).mkdir(parents=True)
            for i in range(n):
                rgb = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
                labels = rng.integers(0, 7, (32, 32), dtype=np.uint8)
                (tmp_path / "ds" / split / "images" / f"{i}.png").write_bytes(encode_png(rgb))
                (tmp_path / "ds" / split / "labels" / f"{i}.png").write_bytes(
                    encode_png(labels, rgb=False)
                )
        payload["dataset"] = str(tmp_path / "ds")
    with unit_of_work(file_sessions) as session:
        seeded = seed_labelled_area(session, frames=1, queries=5)  # dense test + val images
        job = queue.enqueue(session, kind="pretrain", environment_id=seeded.env_id,
                            payload=payload)
    Worker(file_settings).run(max_jobs=1)
    with file_sessions() as session:
        done = session.get(Job, job.id)
        assert done is not None and done.status == "succeeded", done.error if done else None
        assert done.attempts == 1 and done.result["init"] == init
        assert done.result["model_version"] == 0 and done.result["test_miou"] is not None
        env = session.get(Environment, seeded.env_id)
        assert env is not None and env.current_model_id == done.result["model_version_id"]
        # Its epochs with their total, beside its steps (`ipp watch`: "step 20/20 (epoch
        # 5/5)"); the last step is in the last epoch, not one past it.
        epochs = [e.data for e in events_after(session, 0, seeded.env_id, 1000).events
                  if e.kind == "job.epoch"]
    if init == "dataset":
        assert epochs
        for told in epochs:
            assert told["epochs"] >= 1 and 0 <= told["epoch"] < told["epochs"], told
            assert 0 < told["step"] <= told["max_steps"], told
        assert epochs[-1]["epoch"] == epochs[-1]["epochs"] - 1 or (
            epochs[-1]["step"] < epochs[-1]["max_steps"])
