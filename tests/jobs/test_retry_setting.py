"""Every job takes its number of attempts from IPP_JOB_MAX_ATTEMPTS, whichever path queued
it: the queue reads the setting itself and no caller can pass another."""

from __future__ import annotations

import inspect

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.core import queue
from service.core.models import Job, LabelTask, Mission
from service.jobs import versions
from service.missions import lifecycle
from tests.support.api import TINY_ENV
from tests.support.seed import seed_labelled_area, seed_labelling_mission

Headers = dict[str, str]


@pytest.fixture(autouse=True)
def five_attempts(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("IPP_JOB_MAX_ATTEMPTS", "5")


def test_no_caller_can_pass_its_own_number_of_attempts() -> None:
    for fn in (queue.enqueue, queue.enqueue_training, lifecycle.labels_done,
               versions.activate_version):
        assert "max_attempts" not in inspect.signature(fn).parameters, fn.__name__


def test_jobs_queued_over_rest_take_the_setting(client: TestClient, operator: Headers) -> None:
    env = client.post("/environments", json=TINY_ENV, headers=operator).json()
    pretraining = client.post(f"/environments/{env['id']}/pretraining-runs",
                              json={"init": "random"}, headers=operator)
    assert pretraining.status_code == 201, pretraining.text
    assert pretraining.json()["max_attempts"] == 5
    training = client.post(f"/environments/{env['id']}/training-runs", headers=operator)
    assert training.status_code == 201, training.text
    assert training.json()["max_attempts"] == 5


def test_the_training_the_last_task_queues_takes_the_setting(db_session: Session) -> None:
    seeded = seed_labelling_mission(db_session, tasks=1, queries_per_task=0, kind="dense")
    tasks = select(LabelTask).where(LabelTask.mission_id == seeded.mission_id)
    for task in db_session.scalars(tasks):
        task.status = "done"
    mission = db_session.get(Mission, seeded.mission_id)
    assert mission is not None
    job = lifecycle.labels_done(db_session, mission)
    assert job is not None and job.max_attempts == 5


def test_jobs_the_worker_queues_take_the_setting(db_session: Session) -> None:
    seeded = seed_labelled_area(db_session, frames=1, queries=5)
    job = queue.enqueue(db_session, kind="rebuild_maps", environment_id=seeded.env_id)
    assert job.max_attempts == 5
    assert db_session.scalars(select(Job.max_attempts)).all() == [5]
