"""Model versions and rollback: list an area's versions, make an earlier (or later) one
current, which queues the map rebuild with it and is recorded; promotions are recorded too;
the refusals name what was wrong and change nothing."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from service.core.models import Environment, Job, ModelActivation, ModelVersion
from service.core.settings import Settings
from service.jobs.versions import JobRun, LabelsUsed, evaluate_and_promote
from service.perception.registry import initial_model, save_checkpoint
from service.profiles import settings_profile
from tests.support.api import TINY_ENV, db_state

pytestmark = pytest.mark.postgres


def _area(client: TestClient, operator: dict[str, str], name: str = "field") -> int:
    response = client.post("/environments", json={**TINY_ENV, "name": name}, headers=operator)
    assert response.status_code == 201, response.text
    return int(response.json()["id"])


def _versions(
    sessions: sessionmaker[Session], settings: Settings, env_id: int, count: int
) -> list[int]:
    """``count`` stored versions of the area (real checkpoints of distinct fresh models, as
    a training stores them), the last one current; their ids, oldest first."""
    ids = []
    with sessions() as session:
        parent = None
        for version in range(count):
            path = settings.checkpoints_dir / f"env{env_id}-v{version}.ckpt"
            save_checkpoint(initial_model("tiny", 7, seed=100 + version), path)
            row = ModelVersion(
                environment_id=env_id,
                version=version,
                parent_id=parent,
                checkpoint_path=str(path),
                width="tiny",
                val_miou=0.1 * (version + 1),
            )
            session.add(row)
            session.flush()
            parent = row.id
            ids.append(row.id)
        env = session.get(Environment, env_id)
        assert env is not None
        env.current_model_id = ids[-1]
        session.commit()
    return ids


def test_versions_are_listed_with_the_current_one_marked_and_paged(
    client: TestClient, operator: dict[str, str], db_sessions: sessionmaker[Session],
    settings: Settings,
) -> None:
    env_id = _area(client, operator)
    ids = _versions(db_sessions, settings, env_id, 3)
    listed = client.get(f"/environments/{env_id}/model-versions", headers=operator)
    assert listed.status_code == 200
    body = listed.json()
    assert [v["id"] for v in body] == ids
    assert [v["version"] for v in body] == [0, 1, 2]
    assert [v["current"] for v in body] == [False, False, True]
    assert [v["parent_id"] for v in body] == [None, ids[0], ids[1]]
    assert body[1]["val_miou"] == pytest.approx(0.2) and body[1]["width"] == "tiny"
    page = client.get(
        f"/environments/{env_id}/model-versions", params={"limit": 2}, headers=operator
    )
    assert [v["id"] for v in page.json()] == ids[:2]
    assert 'rel="next"' in page.headers["link"] and "offset=2" in page.headers["link"]


def test_rollback_makes_the_earlier_version_current_and_queues_the_rebuild(
    client: TestClient, operator: dict[str, str], db_sessions: sessionmaker[Session],
    settings: Settings,
) -> None:
    env_id = _area(client, operator)
    ids = _versions(db_sessions, settings, env_id, 3)
    runtime = client.app.state.runtime  # type: ignore[attr-defined]
    with db_sessions() as session:
        env = session.get(Environment, env_id)
        assert env is not None
        assert runtime.model(session, env)[0] == ids[2]  # serving v2 before

    response = client.post(
        f"/environments/{env_id}/model-versions/{ids[0]}/activate", headers=operator
    )
    assert response.status_code == 200, response.text
    activation = response.json()
    assert activation["reason"] == "rollback"
    assert (activation["model_version_id"], activation["version"]) == (ids[0], 0)
    assert (activation["previous_model_version_id"], activation["previous_version"]) == (
        ids[2], 2,
    )
    assert activation["principal"].startswith("operator-")

    got = client.get(f"/environments/{env_id}", headers=operator).json()
    assert got["current_model_version"] == 0
    # live clients hear of it: the activation and the rebuild it queued, as events
    page = client.get("/events", params={"format": "json", "environment_id": env_id},
                      headers=operator).json()
    kinds = {e["kind"]: e["data"] for e in page["events"]}
    assert kinds["model.activated"] == {
        "model_version_id": ids[0], "version": 0, "previous_model_version_id": ids[2],
        "reason": "rollback", "job_id": activation["job_id"],
    }
    assert kinds["job.queued"]["job_id"] == activation["job_id"]
    listed = client.get(f"/environments/{env_id}/model-versions", headers=operator).json()
    assert [v["current"] for v in listed] == [True, False, False]
    with db_sessions() as session:
        job = session.get(Job, activation["job_id"])
        assert job is not None and (job.kind, job.status) == ("rebuild_maps", "queued")
        assert job.environment_id == env_id and job.mission_id is None
        assert job.payload == {"model_version_id": ids[0], "activation_id": activation["id"]}
        env = session.get(Environment, env_id)
        assert env is not None
        # the process's registry serves the activated version from the next request on
        version, model = runtime.model(session, env)
        assert version == ids[0]
        expected = initial_model("tiny", 7, seed=100)
        for mine, theirs in zip(model.parameters(), expected.parameters(), strict=True):
            assert bool((mine.detach().cpu() == theirs.detach()).all())

    # roll forward again: "activate", recorded after the rollback
    forward = client.post(
        f"/environments/{env_id}/model-versions/{ids[1]}/activate", headers=operator
    )
    assert forward.status_code == 200 and forward.json()["reason"] == "activate"
    record = client.get(f"/environments/{env_id}/model-activations", headers=operator)
    assert record.status_code == 200
    assert [(a["reason"], a["previous_version"], a["version"]) for a in record.json()] == [
        ("rollback", 2, 0),
        ("activate", 0, 1),
    ]
    page = client.get(
        f"/environments/{env_id}/model-activations", params={"limit": 1, "offset": 1},
        headers=operator,
    )
    assert [a["version"] for a in page.json()] == [1] and "link" not in page.headers


def _refused(client: TestClient, path: str, headers: dict[str, str],
             sessions: sessionmaker[Session]) -> tuple[int, dict[str, Any]]:
    with sessions() as session:
        before = db_state(session)
    response = client.post(path, headers=headers)
    with sessions() as session:
        assert db_state(session) == before  # a refusal changes nothing
    return response.status_code, response.json()


def test_refusals_name_the_version_and_change_nothing(
    client: TestClient, operator: dict[str, str], annotator: dict[str, str],
    vehicle: dict[str, str], db_sessions: sessionmaker[Session], settings: Settings,
) -> None:
    env_id = _area(client, operator)
    other_id = _area(client, operator, name="other")
    ids = _versions(db_sessions, settings, env_id, 2)
    other = _versions(db_sessions, settings, other_id, 1)

    status, body = _refused(
        client, f"/environments/{env_id}/model-versions/{ids[1]}/activate", operator, db_sessions
    )
    assert status == 409 and body["error"] == "Conflict"
    assert f"Model version {ids[1]} (v1) is the current model" in body["detail"]

    status, body = _refused(
        client, f"/environments/{env_id}/model-versions/{other[0]}/activate", operator,
        db_sessions,
    )
    assert status == 422 and body["error"] == "Unprocessable"
    assert f"Model version {other[0]} belongs to environment {other_id}" in body["detail"]

    status, body = _refused(
        client, f"/environments/{env_id}/model-versions/999999/activate", operator, db_sessions
    )
    assert status == 404 and "Model version 999999 does not exist" in body["detail"]

    status, body = _refused(
        client, f"/environments/999999/model-versions/{ids[0]}/activate", operator, db_sessions
    )
    assert status == 404 and "Environment 999999" in body["detail"]

    for who in (annotator, vehicle):
        status, body = _refused(
            client, f"/environments/{env_id}/model-versions/{ids[0]}/activate", who,
            db_sessions,
        )
        assert status == 403 and body["error"] == "Forbidden"

    (settings.checkpoints_dir / f"env{env_id}-v0.ckpt").unlink()  # v0's file is gone
    status, body = _refused(
        client, f"/environments/{env_id}/model-versions/{ids[0]}/activate", operator, db_sessions
    )
    assert status == 409 and "checkpoint of model version" in body["detail"]


def test_a_promotion_after_training_is_recorded(
    client: TestClient, operator: dict[str, str], db_sessions: sessionmaker[Session],
    settings: Settings, tmp_path: Path,
) -> None:
    env_id = _area(client, operator)
    ids = _versions(db_sessions, settings, env_id, 1)
    with db_sessions() as session:
        job = Job(kind="train", environment_id=env_id, status="running", payload={},
                  progress={}, result={})
        session.add(job)
        session.commit()
        env = session.get(Environment, env_id)
        assert env is not None
        session.expunge_all()
    checkpoint = tmp_path / "fitted.ckpt"
    save_checkpoint(initial_model("tiny", 7, seed=7), checkpoint)
    run = JobRun(settings, settings_profile(settings), db_sessions, job, lambda _p: None)
    promoted = evaluate_and_promote(
        run, env, checkpoint, test=[], val_miou=0.5, parent_id=ids[0], labels=LabelsUsed()
    )
    with db_sessions() as session:
        (row,) = session.scalars(select(ModelActivation)).all()
        assert (row.model_version_id, row.previous_model_version_id) == (
            promoted.model_version_id, ids[0],
        )
        assert (row.reason, row.principal_id, row.job_id) == ("promoted", None, job.id)
    record = client.get(f"/environments/{env_id}/model-activations", headers=operator).json()
    assert [(a["reason"], a["previous_version"], a["version"], a["principal"])
            for a in record] == [("promoted", 0, 1, None)]


def test_ipp_history_lists_rollbacks_between_the_missions(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import datetime as dt

    from typer.testing import CliRunner

    from service.cli import app
    from service.core.db import make_engine
    from service.core.migrate import upgrade
    from service.core.models import Evaluation, Principal
    from tests.support.seed import new_mission

    monkeypatch.setenv("IPP_DATA_DIR", str(tmp_path / "data"))
    settings = Settings()
    settings.data_dir.mkdir(parents=True)
    upgrade(settings.effective_database_url)
    engine = make_engine(settings.effective_database_url)
    t0 = dt.datetime(2026, 12, 16, 12, 0, tzinfo=dt.UTC)
    with Session(engine) as session:
        env = Environment(name="h", width_m=10, height_m=10, resolution_m=1, classes=[],
                          void_id=0)
        alice = Principal(name="alice", role="operator", token_hash="a" * 64)
        session.add_all([env, alice])
        session.flush()
        versions = []
        for k in range(2):
            mission = new_mission(session, env.id, index=k + 1, status="done")
            version = ModelVersion(environment_id=env.id, version=k, checkpoint_path="x",
                                   width="tiny")
            session.add(version)
            session.flush()
            versions.append(version)
            session.add(Evaluation(environment_id=env.id, mission_id=mission.id,
                                   model_version_id=version.id, miou=0.25 + k / 10,
                                   miou_ci_low=0.231 + k / 10, miou_ci_high=0.269 + k / 10,
                                   accuracy=0.5, per_class_iou={}, human_pixels=10 * (k + 1),
                                   pseudo_pixels=0, created_at=t0 + dt.timedelta(hours=2 * k)))
            session.add(ModelActivation(environment_id=env.id, model_version_id=version.id,
                                        reason="promoted", created_at=t0 + dt.timedelta(hours=2 * k)))
        # between the missions' evaluations: a rollback to v0 and forward again to v1
        session.add(ModelActivation(environment_id=env.id, model_version_id=versions[0].id,
                                    previous_model_version_id=versions[1].id, reason="rollback",
                                    principal_id=alice.id, created_at=t0 + dt.timedelta(hours=3)))
        session.commit()
        env_id = env.id
    engine.dispose()
    # evaluation 2 was at t0+2h, the rollback at t0+3h: it is listed after both missions;
    # at 80 columns every cell keeps to one line (the rollback row wrapped), in percent
    # (0.350 here, 35.0 % in the console) with the interval the API returns.
    result = CliRunner().invoke(app, ["history", str(env_id)], terminal_width=80)
    assert result.exit_code == 0, result.output
    assert max(len(line) for line in result.output.splitlines()) <= 80, result.output
    rows = [[cell.strip() for cell in line.split("│")[1:-1]]
            for line in result.output.splitlines() if "│" in line]
    assert [r[:3] for r in rows] == [
        ["1", "v0", "0"], ["2", "v1", "0"], ["rollback", "v1→v0", "by alice"],
    ], result.output
    assert rows[2][3:5] == ["2026-12-16", "15:00 UTC"]
    assert rows[-2][5:] == ["35.0 ± 1.9", "50.0"], result.output
    assert "mIoU %" in result.output and "acc." in result.output
    assert "pixel counts cumulative" in " ".join(result.output.split())
    assert "promoted" not in result.output  # promotions are the mission rows themselves


def test_the_rebuild_of_an_activation_leaves_a_training_mission_training(
    db_sessions: sessionmaker[Session], settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("IPP_JOB_MAX_ATTEMPTS", "1")
    """The rebuild a rollback queues fuses every frame with the activated model and writes
    its snapshot, but does not end the newest mission's training (only the rebuild after a
    training finishes the mission it trained on)."""
    from service.core.models import MapSnapshot, Mission, Principal
    from service.jobs.tasks import run_rebuild_maps
    from service.jobs.versions import activate_version
    from tests.support.seed import seed_labelled_area

    with db_sessions() as session:
        seeded = seed_labelled_area(session, frames=2, queries=5, status="training")
        session.commit()
    ids = _versions(db_sessions, settings, seeded.env_id, 2)
    with db_sessions() as session:
        env = session.get(Environment, seeded.env_id, with_for_update=True)
        assert env is not None
        who = session.scalars(select(Principal)).first()
        assert who is not None
        activation = activate_version(session, env, ids[0], principal_id=who.id)
        session.commit()
        job = session.get(Job, activation.job_id)
        assert job is not None
        session.expunge(job)

    def run(job: Job) -> dict[str, Any]:
        return run_rebuild_maps(
            JobRun(settings, settings_profile(settings), db_sessions, job, lambda _p: None)
        )

    assert run(job)["frames"] == 2
    with db_sessions() as session:
        mission = session.get(Mission, seeded.mission_id)
        assert mission is not None and mission.status == "training"
        snap = session.scalars(select(MapSnapshot).where(MapSnapshot.kind == "rebuild")).one()
        assert snap.model_version_id == ids[0]
        after_training = Job(kind="rebuild_maps", environment_id=seeded.env_id,
                             mission_id=seeded.mission_id, status="running",
                             payload={"model_version_id": ids[0]}, progress={}, result={})
        session.add(after_training)
        session.commit()
        session.expunge(after_training)
    run(after_training)
    with db_sessions() as session:
        mission = session.get(Mission, seeded.mission_id)
        assert mission is not None and mission.status == "done"


def test_each_version_names_its_parent_and_why_it_was_promoted(
    client: TestClient, operator: dict[str, str], db_sessions: sessionmaker[Session],
    settings: Settings, tmp_path: Path,
) -> None:
    """The console showed the parent's id, and nothing said why v2 was promoted with a
    lower val mIoU than v1: the rule (every training's model is promoted) is in the list."""
    from tests.support.api import TINY_MISSION

    env_id = _area(client, operator)
    mission = client.post(f"/environments/{env_id}/missions", json=TINY_MISSION,
                          headers=operator).json()

    def promote(kind: str, payload: dict[str, Any], mission_id: int | None,
                val_miou: float | None) -> int:
        with db_sessions() as session:
            env = session.get(Environment, env_id)
            assert env is not None
            job = Job(kind=kind, environment_id=env_id, status="running", payload=payload,
                      progress={}, result={}, mission_id=mission_id)
            session.add(job)
            session.commit()
            parent_id = env.current_model_id
            session.expunge_all()
        checkpoint = tmp_path / f"job{job.id}.ckpt"
        save_checkpoint(initial_model("tiny", 7, seed=job.id), checkpoint)
        run = JobRun(settings, settings_profile(settings), db_sessions, job, lambda _p: None)
        return evaluate_and_promote(
            run, env, checkpoint, test=[], val_miou=val_miou, parent_id=parent_id,
            labels=LabelsUsed(), pretrained=kind == "pretrain",
        ).model_version_id

    ids = [promote("pretrain", {"init": "random"}, None, None),
           promote("train", {}, mission["id"], 0.5),
           promote("train", {}, None, 0.3)]  # lower val mIoU than its parent, promoted
    body = client.get(f"/environments/{env_id}/model-versions", headers=operator).json()
    assert [v["id"] for v in body] == ids
    assert [(v["version"], v["parent_version"], v["current"]) for v in body] == [
        (0, None, False), (1, 0, False), (2, 1, True)]
    assert [v["promotion_rule"] for v in body] == ["pretrained", "newest_labels",
                                                  "newest_labels"]
    assert body[0]["promoted_because"] == "random init: the area's starting model"
    assert body[1]["promoted_because"].startswith(
        f"trained after mission {mission['index']} on every label so far")
    assert body[2]["promoted_because"].startswith("trained by hand")
    assert "whatever its val mIoU" in body[2]["promoted_because"]
    page = client.get(f"/environments/{env_id}/model-versions", params={"limit": 1,
                      "offset": 1}, headers=operator).json()
    assert [(v["version"], v["parent_version"]) for v in page] == [(1, 0)]
