"""Requests cannot queue jobs without bound: past ``queued_jobs_per_area`` queued jobs in one
area, a request that would queue one more gets 429 with Retry-After and nothing is stored;
the service's own follow-up jobs are never refused."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.core import queue
from service.core.models import Job
from tests.support.api import TINY_ENV

Headers = dict[str, str]


def _queued(session: Session, env_id: int) -> int:
    return int(
        session.scalar(
            select(func.count()).select_from(Job).where(
                Job.environment_id == env_id, Job.status == "queued"
            )
        )
        or 0
    )


def test_requests_past_the_bound_get_429_and_store_nothing(
    client: TestClient, operator: Headers, db_session: Session,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("IPP_QUEUED_JOBS_PER_AREA", "2")
    env = client.post("/environments", json=TINY_ENV, headers=operator).json()
    other = client.post("/environments", json={**TINY_ENV, "name": "other"},
                        headers=operator).json()
    runs = f"/environments/{env['id']}/pretraining-runs"
    for _ in range(2):
        assert client.post(runs, json={"init": "random"}, headers=operator).status_code == 201
    refused = client.post(runs, json={"init": "random"}, headers=operator)
    assert refused.status_code == 429, refused.text
    assert refused.headers["retry-after"] == "30"
    body = refused.json()
    assert body["error"] == "TooManyRequests" and "queued_jobs_per_area=2" in body["detail"]
    training = client.post(f"/environments/{env['id']}/training-runs", headers=operator)
    assert training.status_code == 429, training.text
    assert _queued(db_session, env["id"]) == 2
    # Another area has a bound of its own.
    elsewhere = f"/environments/{other['id']}/pretraining-runs"
    assert client.post(elsewhere, json={"init": "random"}, headers=operator).status_code == 201

    # The service's own follow-ups (the training after the last label, a map rebuild) pass.
    queue.enqueue(db_session, kind="rebuild_maps", environment_id=env["id"])
    assert _queued(db_session, env["id"]) == 3
    # A queued job that starts frees a place.
    assert queue.claim(db_session, worker="w") is not None
    assert queue.claim(db_session, worker="w") is not None
    assert client.post(runs, json={"init": "random"}, headers=operator).status_code == 201


def test_the_bound_is_documented_where_it_can_answer(client: TestClient) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    for path in ("/environments/{env_id}/pretraining-runs",
                 "/environments/{env_id}/training-runs",
                 "/environments/{env_id}/model-versions/{model_version_id}/activate"):
        assert "429" in paths[path]["post"]["responses"], path


def test_pretraining_is_bounded_by_the_profile_whatever_the_dataset(tmp_path: Path) -> None:
    """10 000 uploaded pairs once planned 2 344 steps of a tiny-profile run whose profile
    says 20: one epoch of a dataset that size is more steps than the profile allows."""
    from service.core.settings import Settings
    from service.jobs.pretraining import pretrain_config
    from service.profiles import load_profile

    settings = Settings(data_dir=tmp_path / "data", profile="tiny")
    tiny = load_profile("tiny")
    assert tiny.pretrain_eval_every == 0  # validates once an epoch
    big = pretrain_config(settings, tiny, 7, 10_000, tmp_path)
    assert (big.max_steps, big.max_epochs, big.val_every_steps) == (tiny.pretrain_steps, 1,
                                                                      tiny.pretrain_steps)
    small = pretrain_config(settings, tiny, 7, 8, tmp_path)  # 2 batches an epoch
    assert small.max_steps == tiny.pretrain_steps and small.val_every_steps is None
    assert small.max_epochs == tiny.pretrain_steps // 2
    quick = load_profile("quick")
    stepped = pretrain_config(settings, quick, 7, 10_000, tmp_path)
    assert (stepped.max_steps, stepped.val_every_steps) == (quick.pretrain_steps,
                                                            quick.pretrain_eval_every)


def test_a_pretraining_run_can_be_cancelled(client: TestClient, operator: Headers,
                                             db_session: Session) -> None:
    env = client.post("/environments", json=TINY_ENV, headers=operator).json()
    run = client.post(f"/environments/{env['id']}/pretraining-runs", json={"init": "random"},
                      headers=operator).json()
    cancelled = client.post(f"/pretraining-runs/{run['id']}/cancel", headers=operator)
    assert cancelled.status_code == 200, cancelled.text
    assert cancelled.json()["status"] == "cancelled"
    again = client.post(f"/pretraining-runs/{run['id']}/cancel", headers=operator)
    assert again.status_code == 409 and "cancelled" in again.json()["detail"]
    assert client.post("/pretraining-runs/999999/cancel", headers=operator).status_code == 404
    # A running one is asked to stop: its heartbeat says so, and the job ends cancelled.
    running = client.post(f"/environments/{env['id']}/pretraining-runs",
                          json={"init": "random"}, headers=operator).json()
    claimed = queue.claim(db_session, worker="w")
    assert claimed is not None and claimed.id == running["id"]
    db_session.commit()
    assert client.post(f"/pretraining-runs/{running['id']}/cancel",
                       headers=operator).status_code == 200
    assert not queue.heartbeat(db_session, running["id"], "w")


def test_a_cancelled_training_fails_its_mission_saying_so(
    client: TestClient, operator: Headers, db_session: Session
) -> None:
    """A mission waiting on its training is not left 'training' for ever when the run is
    cancelled: queued (the request cancels it) or running (its process ends it)."""
    from service.missions import lifecycle
    from tests.support.seed import new_mission, seed_labelled_area

    seeded = seed_labelled_area(db_session, frames=1, queries=5)
    queued = queue.enqueue(db_session, kind="train", environment_id=seeded.env_id,
                           mission_id=seeded.mission_id)
    db_session.commit()
    assert client.post(f"/training-runs/{queued.id}/cancel", headers=operator).status_code == 200
    mission = client.get(f"/missions/{seeded.mission_id}", headers=operator).json()
    assert mission["status"] == "failed"
    assert mission["error"] == f"train job {queued.id} was cancelled"

    second = new_mission(db_session, seeded.env_id, index=2, status="training")
    running = queue.enqueue(db_session, kind="train", environment_id=seeded.env_id,
                            mission_id=second.id)
    assert queue.claim(db_session, worker="w") is not None
    assert client.post(f"/training-runs/{running.id}/cancel", headers=operator).status_code == 200
    assert lifecycle.cancelled(db_session, running.id, "w")  # what its process does next
    db_session.commit()
    db_session.refresh(second)
    assert (second.status, second.error) == ("failed", f"train job {running.id} was cancelled")
