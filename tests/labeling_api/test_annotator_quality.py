"""Annotator quality (issue 14.3): repeated pixel queries go to a second annotator and to a
third when the two disagree; the majority is what training, the export and progress see
(ties and unsure left out); the mission trains once every query has its answers; and
``GET /labeling/annotators`` gives each annotator's answers, pace, unsure share and
agreement with the majority. SQLite and (with IPP_TEST_DATABASE_URL) PostgreSQL."""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select, update
from sqlalchemy.orm import Session, sessionmaker

from service.app import create_app
from service.core.images import decode_label_png
from service.core.models import (
    Environment,
    Job,
    LabelTask,
    Mission,
    PixelAnswer,
    PixelQuery,
    QueryVote,
)
from service.core.settings import Settings
from service.jobs.training_data import human_images
from tests.support.api import error_of, principal_id
from tests.support.seed import SeededMission, truth

Headers = dict[str, str]
Sessions = sessionmaker[Session]
REAL = (1, 2, 3, 4, 5, 6)


@pytest.fixture
def annotators(make_token: Callable[[str], str]) -> list[Headers]:
    return [{"Authorization": f"Bearer {make_token('annotator')}"} for _ in range(3)]


def other(class_id: int, shift: int = 1) -> int:
    """A real class other than ``class_id`` (``shift`` picks which)."""
    return REAL[(REAL.index(class_id) + shift) % len(REAL)]


def lease_or_none(client: TestClient, headers: Headers) -> dict[str, Any] | None:
    response = client.post("/labeling/tasks/lease", headers=headers)
    if response.status_code == 204:
        return None
    assert response.status_code == 200, response.text
    body: dict[str, Any] = response.json()
    return body


def send(client: TestClient, headers: Headers, task_id: int, answers: dict[int, int | None]) -> Any:
    body = [{"query_id": q, "class_id": c} for q, c in answers.items()]
    response = client.post(f"/labeling/tasks/{task_id}/answers", json=body, headers=headers)
    assert response.status_code == 200, response.text
    return response.json()


def repeated_ids(db_sessions: Sessions, task_id: int) -> list[int]:
    with db_sessions() as session:
        return list(
            session.scalars(
                select(PixelQuery.id)
                .where(PixelQuery.task_id == task_id, PixelQuery.votes_needed > 1)
                .order_by(PixelQuery.id)
            )
        )


def jobs(db_sessions: Sessions) -> list[tuple[str, int | None]]:
    with db_sessions() as session:
        return [tuple(j) for j in session.execute(select(Job.kind, Job.mission_id)).all()]  # type: ignore[misc]


def mission_status(db_sessions: Sessions, mission_id: int) -> str:
    with db_sessions() as session:
        status = session.scalar(select(Mission.status).where(Mission.id == mission_id))
    assert status is not None
    return status


# ---- who gets a repeated query ----


def test_a_repeated_query_goes_to_a_different_annotator_and_training_waits_for_it(
    client: TestClient,
    annotators: list[Headers],
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    a, b, _c = annotators
    seeded = seed(tasks=1, queries_per_task=4, repeated=2)
    task_id = seeded.task_ids[0]
    answers = truth(db_sessions, task_id)
    twice = repeated_ids(db_sessions, task_id)
    assert len(twice) == 2

    first = lease_or_none(client, a)
    assert first is not None and first["id"] == task_id and len(first["queries"]) == 4
    result = send(client, a, task_id, answers)
    # A's part is done: the two single queries are decided, the repeated ones wait, and
    # A's lease ended so the task can go to someone else.
    assert (result["done"], result["answered"], result["open"]) == (False, 2, 2)
    assert result["lease_expires_at"] is None
    assert lease_or_none(client, a) is None  # nothing A may answer
    assert mission_status(db_sessions, seeded.mission_id) == "labelling"
    assert jobs(db_sessions) == []
    # A cannot answer them again, not even by posting without a lease: the same answer
    # re-sent (a lost response) is acknowledged as the vote it already is, another refused.
    path = f"/labeling/tasks/{task_id}/answers"
    again = client.post(
        path, json=[{"query_id": twice[0], "class_id": answers[twice[0]]}], headers=a
    )
    assert again.status_code == 200 and again.json()["recorded"] == 0
    changed = [{"query_id": twice[0], "class_id": other(answers[twice[0]])}]
    refused = client.post(path, json=changed, headers=a)
    assert "no lease" in error_of(refused, 409)

    second = lease_or_none(client, b)
    assert second is not None and second["id"] == task_id
    assert [q["id"] for q in second["queries"]] == twice
    result = send(client, b, task_id, {q: answers[q] for q in twice})
    assert (result["done"], result["answered"], result["open"]) == (True, 4, 0)
    assert jobs(db_sessions) == [("train", seeded.mission_id)]
    assert mission_status(db_sessions, seeded.mission_id) == "training"

    with db_sessions() as session:
        votes = session.execute(
            select(QueryVote.query_id, QueryVote.principal_id).order_by(QueryVote.query_id)
        ).all()
        decided = dict(
            session.execute(
                select(PixelQuery.id, PixelQuery.class_id).where(PixelQuery.task_id == task_id)
            ).all()
        )
    a_id, b_id = principal_id(db_sessions, a), principal_id(db_sessions, b)
    assert sorted(votes) == sorted((q, who) for q in twice for who in (a_id, b_id))
    assert decided == answers


def test_disagreement_asks_a_third_who_decides_and_a_tie_is_left_out(
    client: TestClient,
    annotators: list[Headers],
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    a, b, c = annotators
    seeded = seed(tasks=1, queries_per_task=3, repeated=3)
    task_id = seeded.task_ids[0]
    answers = truth(db_sessions, task_id)
    agreed, majority, tie = repeated_ids(db_sessions, task_id)

    assert lease_or_none(client, a) is not None
    send(client, a, task_id, answers)
    assert lease_or_none(client, b) is not None
    wrong = {agreed: answers[agreed], majority: other(answers[majority]), tie: other(answers[tie])}
    result = send(client, b, task_id, wrong)
    assert (result["done"], result["answered"]) == (False, 1)  # only `agreed` is decided
    assert lease_or_none(client, a) is None and lease_or_none(client, b) is None

    third = lease_or_none(client, c)
    assert third is not None and [q["id"] for q in third["queries"]] == [majority, tie]
    result = send(client, c, task_id, {majority: answers[majority], tie: other(answers[tie], 2)})
    assert (result["done"], result["answered"]) == (True, 3)
    assert jobs(db_sessions) == [("train", seeded.mission_id)]

    with db_sessions() as session:
        decided = dict(
            session.execute(
                select(PixelQuery.id, PixelQuery.class_id).where(PixelQuery.task_id == task_id)
            ).all()
        )
        needed = dict(
            session.execute(
                select(PixelQuery.id, PixelQuery.votes_needed).where(
                    PixelQuery.task_id == task_id
                )
            ).all()
        )
        task = session.get(LabelTask, task_id)
        assert task is not None
        counters = (task.answered_count, task.unsure_count)
        # Training reads the majority; the tie is no label at all.
        env = session.get(Environment, seeded.environment_id)
        assert env is not None
        images, pixels = human_images(session, env)
        rows = {
            q: (r, col)
            for q, r, col in session.execute(
                select(PixelQuery.id, PixelQuery.row, PixelQuery.col).where(
                    PixelQuery.task_id == task_id
                )
            )
        }
    assert decided == {agreed: answers[agreed], majority: answers[majority], tie: None}
    assert needed == {agreed: 2, majority: 3, tie: 3}
    assert counters == (3, 1)  # progress: three decided, one of them without a class
    assert pixels == 2 and len(images) == 1
    mask = images[0].mask
    assert mask[rows[agreed]] == answers[agreed]
    assert mask[rows[majority]] == answers[majority]
    assert mask[rows[tie]] == seeded.void_id


def test_the_export_and_progress_follow_the_majority(
    client: TestClient,
    annotators: list[Headers],
    operator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    a, b, c = annotators
    seeded = seed(tasks=1, queries_per_task=4, repeated=2)
    task_id = seeded.task_ids[0]
    answers = truth(db_sessions, task_id)
    first, second = repeated_ids(db_sessions, task_id)
    lease_or_none(client, a)
    send(client, a, task_id, answers)
    progress = client.get("/labeling/progress", headers=operator).json()["missions"][0]
    assert (progress["queries"], progress["answered"], progress["tasks_done"]) == (4, 2, 0)
    lease_or_none(client, b)
    send(client, b, task_id, {first: None, second: other(answers[second])})  # unsure, wrong
    lease_or_none(client, c)
    send(client, c, task_id, {first: None, second: other(answers[second], 2)})
    # first: two of three unsure (no label); second: a three-way tie (no label).
    progress = client.get("/labeling/progress", headers=operator).json()["missions"][0]
    assert (progress["answered"], progress["unsure"], progress["tasks_done"]) == (4, 2, 1)

    export = client.get(f"/missions/{seeded.mission_id}/labels", headers=operator)
    assert export.status_code == 200, export.text
    (human,) = export.json()["human"]
    with db_sessions() as session:
        where = {
            q: (r, col)
            for q, r, col in session.execute(
                select(PixelQuery.id, PixelQuery.row, PixelQuery.col).where(
                    PixelQuery.task_id == task_id
                )
            )
        }
    singles = {q: c for q, c in answers.items() if q not in (first, second)}
    assert sorted(tuple(p) for p in human["pixels"]) == sorted(
        (*where[q], c) for q, c in singles.items()
    )
    png = client.get(
        f"/missions/{seeded.mission_id}/labels",
        params={"format": "png", "frame_id": seeded.frame_ids[0]},
        headers=operator,
    )
    assert png.status_code == 200
    mask = decode_label_png(png.content)
    assert int((mask != seeded.void_id).sum()) == len(singles)
    assert mask[where[first]] == mask[where[second]] == seeded.void_id


def test_an_annotator_may_change_an_open_answer_but_not_a_decided_one(
    client: TestClient,
    annotators: list[Headers],
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    a, b, c = annotators
    seeded = seed(tasks=1, queries_per_task=3, repeated=2)
    task_id = seeded.task_ids[0]
    answers = truth(db_sessions, task_id)
    first, second = repeated_ids(db_sessions, task_id)
    (single,) = set(answers) - {first, second}
    task = lease_or_none(client, a)
    assert task is not None
    # A page at a time: A answers one repeated query wrongly, then changes it (still open).
    assert send(client, a, task_id, {first: other(answers[first])})["recorded"] == 1
    assert send(client, a, task_id, {first: answers[first]})["recorded"] == 1
    assert send(client, a, task_id, {first: answers[first]})["recorded"] == 0  # no-op
    assert send(client, a, task_id, {second: answers[second], single: answers[single]})[
        "lease_expires_at"
    ] is None
    lease_or_none(client, b)
    assert send(client, b, task_id, {first: answers[first]})["answered"] == 2  # decided
    # B may not change the decided one; the refusal writes nothing.
    with db_sessions() as session:
        before = session.scalar(select(func.count(PixelAnswer.id)))
    refused = client.post(
        f"/labeling/tasks/{task_id}/answers",
        json=[{"query_id": first, "class_id": other(answers[first])}],
        headers=b,
    )
    assert f"query_id {first}" in error_of(refused, 409)
    with db_sessions() as session:
        assert session.scalar(select(func.count(PixelAnswer.id))) == before
        votes = session.scalar(
            select(func.count()).select_from(QueryVote).where(QueryVote.query_id == first)
        )
    assert votes == 2  # A once (changed in place), B once: nobody answered it twice
    # B still holds the task for `second`; C gets nothing until B is through.
    assert lease_or_none(client, c) is None
    assert send(client, b, task_id, {second: answers[second]})["done"]
    assert jobs(db_sessions) == [("train", seeded.mission_id)]


def test_repeat_share_zero_missions_never_touch_votes(
    client: TestClient,
    annotators: list[Headers],
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    a, b, _c = annotators
    seeded = seed(tasks=2, queries_per_task=3)
    for headers in (a, b):
        task = lease_or_none(client, headers)
        assert task is not None
        assert send(client, headers, task["id"], truth(db_sessions, task["id"]))["done"]
    with db_sessions() as session:
        assert session.scalar(select(func.count()).select_from(QueryVote)) == 0
    assert jobs(db_sessions) == [("train", seeded.mission_id)]


# ---- GET /labeling/annotators ----


def test_annotators_gives_answers_pace_unsure_and_agreement(
    client: TestClient,
    annotators: list[Headers],
    operator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    a, b, c = annotators
    seeded = seed(tasks=1, queries_per_task=6, repeated=4)
    task_id = seeded.task_ids[0]
    answers = truth(db_sessions, task_id)
    rep = repeated_ids(db_sessions, task_id)
    singles = [q for q in answers if q not in rep]
    # A (clean): two batches. B (noisy): wrong on rep[0] and rep[1], unsure on rep[2].
    # C decides rep[0] and rep[1] (with A).
    lease_or_none(client, a)
    send(client, a, task_id, {q: answers[q] for q in rep[:2]})
    send(client, a, task_id, {q: answers[q] for q in [*rep[2:], *singles]})
    lease_or_none(client, b)
    send(
        client,
        b,
        task_id,
        {rep[0]: other(answers[rep[0]]), rep[1]: other(answers[rep[1]]), rep[2]: None,
         rep[3]: answers[rep[3]]},
    )
    lease_or_none(client, c)
    send(client, c, task_id, {rep[0]: answers[rep[0]], rep[1]: answers[rep[1]], rep[2]: None})
    # rep[2]: A class, B unsure, C unsure: the majority is unsure (A disagrees).
    ids = [principal_id(db_sessions, h) for h in (a, b, c)]
    # Pin the batch times: A's two batches 90 s apart, B's and C's single batches.
    t0 = dt.datetime(2026, 12, 16, 12, 0, tzinfo=dt.UTC)
    with db_sessions() as session:
        stamps = sorted(
            set(
                session.scalars(
                    select(PixelAnswer.answered_at).where(PixelAnswer.principal_id == ids[0])
                )
            )
        )
        assert len(stamps) == 2
        for i, stamp in enumerate(stamps):
            session.execute(
                update(PixelAnswer)
                .where(PixelAnswer.principal_id == ids[0], PixelAnswer.answered_at == stamp)
                .values(answered_at=t0 + dt.timedelta(seconds=90 * i))
            )
        session.commit()

    response = client.get("/labeling/annotators", headers=operator)
    assert response.status_code == 200, response.text
    rows = {r["principal_id"]: r for r in response.json()}
    assert list(rows) == ids
    ra, rb, rc = (rows[i] for i in ids)
    assert (ra["answers"], ra["unsure"], ra["unsure_share"]) == (6, 0, 0.0)
    assert ra["active_s"] == pytest.approx(90.0)
    assert ra["answers_per_minute"] == pytest.approx(4 / 1.5)  # the second batch's 4
    assert (rb["answers"], rb["unsure"]) == (4, 1) and rb["unsure_share"] == pytest.approx(0.25)
    assert rb["answers_per_minute"] is None  # one batch: no active time to measure
    # A: majority on all 4 (agreed on rep[0], rep[1], rep[3]; not on rep[2]).
    assert (ra["repeated_queries"], ra["agreed"], ra["ties"]) == (4, 3, 0)
    assert ra["agreement"] == pytest.approx(0.75)
    # B: agreed on rep[2] (unsure) and rep[3]; C: on all three of theirs.
    assert (rb["repeated_queries"], rb["agreed"], rb["agreement"]) == (4, 2, 0.5)
    assert (rc["repeated_queries"], rc["agreed"], rc["agreement"]) == (3, 3, 1.0)

    # Operators only; paged like the other lists.
    assert client.get("/labeling/annotators", headers=a).status_code == 403
    page = client.get("/labeling/annotators", params={"limit": 2}, headers=operator)
    assert [r["principal_id"] for r in page.json()] == ids[:2]
    assert 'rel="next"' in page.headers["Link"]
    rest = client.get("/labeling/annotators", params={"limit": 2, "offset": 2}, headers=operator)
    assert [r["principal_id"] for r in rest.json()] == ids[2:] and "Link" not in rest.headers


# ---- the mission field ----


@pytest.mark.parametrize("bad", [-0.1, 1.5, "half", True])
def test_a_bad_repeat_share_is_refused_naming_it(
    client: TestClient, operator: Headers, bad: object
) -> None:
    env = client.post(
        "/environments",
        json={"name": "repeats", "width_m": 60.0, "height_m": 60.0, "resolution_m": 0.6},
        headers=operator,
    )
    assert env.status_code == 201, env.text
    response = client.post(
        f"/environments/{env.json()['id']}/missions",
        json={"budget_s": 100, "altitude_m": 14.4, "camera_px": 48, "repeat_share": bad},
        headers=operator,
    )
    assert "repeat_share" in error_of(response, 422)


def test_repeat_share_is_stored_and_defaults_to_the_setting(
    settings: Settings, db_sessions: Sessions, make_token: Callable[[str], str]
) -> None:
    operator = {"Authorization": f"Bearer {make_token('operator')}"}
    app = create_app(settings.model_copy(update={"repeat_share": 0.4}), sessions=db_sessions)
    with TestClient(app, raise_server_exceptions=False) as client:
        env = client.post(
            "/environments",
            json={"name": "repeats-ok", "width_m": 60.0, "height_m": 60.0, "resolution_m": 0.6},
            headers=operator,
        ).json()
        spec = {"budget_s": 100, "altitude_m": 14.4, "camera_px": 48}
        made = client.post(
            f"/environments/{env['id']}/missions",
            json={**spec, "repeat_share": 0.0},
            headers=operator,
        )
        assert made.status_code == 201, made.text
        assert made.json()["repeat_share"] == 0.0  # named: kept, even where it is 0
        with db_sessions() as session:
            session.execute(update(Mission).values(status="done"))
            session.commit()
        default = client.post(f"/environments/{env['id']}/missions", json=spec, headers=operator)
        assert default.status_code == 201, default.text
        assert default.json()["repeat_share"] == 0.4  # IPP_REPEAT_SHARE
    assert Settings().repeat_share == 0.0
