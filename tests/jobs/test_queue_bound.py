"""Requests cannot queue jobs without bound: past ``queued_jobs_per_area`` queued jobs in one
area, a request that would queue one more gets 429 with Retry-After and nothing is stored;
the service's own follow-up jobs are never refused."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.core import queue
from service.core.models import Job
from tests.helpers import TINY_ENV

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
