"""The reads the operator's console adds: an area's missions, a mission's frame poses (the
flown path), and the console page with its files, served by the service itself."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from service.core import queue
from tests.support.api import TINY_ENV, TINY_MISSION, meta, png

pytestmark = pytest.mark.postgres


def test_missions_and_frame_poses_are_listed_in_order(
    client: TestClient, operator: dict[str, str], vehicle: dict[str, str],
    complete: Callable[..., Any],
) -> None:
    env = client.post("/environments", json=TINY_ENV, headers=operator).json()
    first = client.post(f"/environments/{env['id']}/missions", json=TINY_MISSION,
                        headers=vehicle).json()
    poses = [(14.4, 14.4), (30.0, 20.5), (41.0, 60.0)]
    for seq, (x, y) in enumerate(poses):
        kind = "waypoint" if seq != 1 else "in_between"
        stored = client.post(f"/missions/{first['id']}/frames", headers=vehicle,
                             files={"image": ("f.png", png(seed=seq), "image/png")},
                             data={"meta": meta(seq, x=x, y=y, kind=kind)})
        assert stored.status_code == 201, stored.text
    complete(first["id"], vehicle)

    listed = client.get(f"/environments/{env['id']}/missions", headers=operator)
    assert listed.status_code == 200
    (mission,) = listed.json()
    assert mission["id"] == first["id"] and mission["frames"] == 3
    assert mission["waypoint_frames"] == 2 and mission["status"] != "flying"

    frames = client.get(f"/missions/{first['id']}/frames", headers=operator)
    assert frames.status_code == 200
    assert [(f["pose"]["x"], f["pose"]["y"]) for f in frames.json()] == poses
    assert [f["kind"] for f in frames.json()] == ["waypoint", "in_between", "waypoint"]
    page = client.get(f"/missions/{first['id']}/frames", params={"limit": 2},
                      headers=operator)
    assert len(page.json()) == 2 and "offset=2" in page.headers["link"]

    assert client.get("/missions/999999/frames", headers=operator).status_code == 404
    missing = client.get("/environments/999999/missions", headers=operator)
    assert missing.status_code == 404 and "Environment 999999" in missing.json()["detail"]


def test_the_console_page_and_its_files_are_served(client: TestClient) -> None:
    page = client.get("/console/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "/console/static/console.js" in page.text
    assert client.get("/console", follow_redirects=False).status_code == 307
    script = client.get("/console/static/console.js")
    assert script.status_code == 200 and "text/javascript" in script.headers["content-type"]
    shared = client.get("/static/ipp.js")  # the API call both pages make, with the token
    assert shared.status_code == 200 and "Authorization" in shared.text
    assert "/static/ipp.js" in page.text
    style = client.get("/console/static/console.css")
    assert style.status_code == 200 and "text/css" in style.headers["content-type"]
    unknown = client.get("/console/static/..%2Fconsole.py")
    assert unknown.status_code == 404 and unknown.json()["error"] == "NotFound"


def test_every_job_of_an_area_is_listed_and_numbered_within_its_kind(
    client: TestClient, operator: dict[str, str], db_session: Session
) -> None:
    """Training runs were numbered by job id, which rebuilds and pretraining share: the
    console showed runs 2, 4, 7. Each kind now counts from 1."""
    env = client.post("/environments", json=TINY_ENV, headers=operator).json()
    other = client.post("/environments", json={**TINY_ENV, "name": "other"},
                        headers=operator).json()
    made = []
    for env_id, kind in ((env["id"], "pretrain"), (env["id"], "train"), (other["id"], "train"),
                         (env["id"], "rebuild_maps"), (env["id"], "train")):
        job = queue.enqueue(db_session, kind=kind, environment_id=env_id)
        if kind == "train":  # one at a time: the first is done before the next is queued
            job.status = "succeeded"
        made.append(job.id)
    db_session.commit()

    listed = client.get(f"/environments/{env['id']}/jobs", headers=operator)
    assert listed.status_code == 200, listed.text
    assert [(j["kind"], j["number"]) for j in listed.json()] == [
        ("pretrain", 1), ("train", 1), ("rebuild_maps", 1), ("train", 2)
    ]
    assert [j["id"] for j in listed.json()] == [made[0], made[1], made[3], made[4]]
    trains = client.get(f"/environments/{env['id']}/jobs", params={"kind": "train"},
                        headers=operator).json()
    assert [j["number"] for j in trains] == [1, 2]
    # The same numbers wherever a job is shown.
    runs = client.get(f"/environments/{env['id']}/training-runs", headers=operator).json()
    assert [(r["id"], r["number"]) for r in runs] == [(made[1], 1), (made[4], 2)]
    assert client.get(f"/training-runs/{made[4]}", headers=operator).json()["number"] == 2
    assert client.get(f"/pretraining-runs/{made[0]}", headers=operator).json()["number"] == 1
    theirs = client.get(f"/environments/{other['id']}/jobs", headers=operator).json()
    assert [(j["kind"], j["number"]) for j in theirs] == [("train", 1)]
    page = client.get(f"/environments/{env['id']}/jobs", params={"limit": 2, "offset": 2},
                      headers=operator)
    assert [j["number"] for j in page.json()] == [1, 2]  # numbered whatever the page
    bad = client.get(f"/environments/{env['id']}/jobs", params={"kind": "fly"},
                     headers=operator)
    assert bad.status_code == 422 and "kind" in bad.json()["detail"]


def test_a_training_runs_epochs_are_counted_from_1_and_only_its_last_attempts(
    client: TestClient, operator: dict[str, str], db_session: Session
) -> None:
    """The epoch chart drew the epochs the page happened to see, from 0: now the run's own
    curve, as many points as the runs table's epochs."""
    from service.core.events import record_job

    env = client.post("/environments", json=TINY_ENV, headers=operator).json()
    run = queue.enqueue(db_session, kind="train", environment_id=env["id"])
    run.status = "running"
    other = queue.enqueue(db_session, kind="rebuild_maps", environment_id=env["id"])
    for epoch, val in ((0, 0.1), (1, 0.2)):  # attempt 1, then the worker died
        record_job(db_session, "job.epoch", run, epoch=epoch, epochs=3, val_miou=val)
    record_job(db_session, "job.epoch", other, epoch=5, epochs=9, val_miou=0.9)
    for epoch, val in ((0, 0.15), (1, 0.25), (2, 0.3)):  # attempt 2, all three epochs
        record_job(db_session, "job.epoch", run, epoch=epoch, epochs=3, val_miou=val)
    db_session.commit()

    got = client.get(f"/training-runs/{run.id}/epochs", headers=operator)
    assert got.status_code == 200, got.text
    assert got.json() == [{"epoch": 1, "val_miou": 0.15}, {"epoch": 2, "val_miou": 0.25},
                          {"epoch": 3, "val_miou": 0.3}]
    missing = client.get(f"/training-runs/{other.id}/epochs", headers=operator)
    assert missing.status_code == 404
    assert missing.json()["detail"] == f"Training run {other.id} does not exist."
