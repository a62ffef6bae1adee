"""The annotator API (``/labeling/...``) and the operator's label export, on SQLite and (with
IPP_TEST_DATABASE_URL) PostgreSQL: leases, answers and their history, dense masks, task
completion queueing training once, and every refusal leaving the database as it was."""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select, update
from sqlalchemy.orm import Session, sessionmaker

from service.core.images import decode_label_png, encode_png
from service.core.models import (
    Event,
    Frame,
    Job,
    LabelTask,
    Mission,
    PixelAnswer,
    PixelQuery,
    PseudoLabel,
    utcnow,
)
from tests.support.api import db_state, error_of, principal_id
from tests.support.seed import SeededMission, truth

Headers = dict[str, str]
Sessions = sessionmaker[Session]


@pytest.fixture
def other_annotator(make_token: Callable[[str], str]) -> Headers:
    return {"Authorization": f"Bearer {make_token('annotator')}"}


@contextmanager
def unchanged(db_sessions: Sessions) -> Iterator[None]:
    """The block's requests are refused: every table holds what it held before."""
    with db_sessions() as session:
        before = db_state(session)
    yield
    with db_sessions() as session:
        assert db_state(session) == before


def lease(client: TestClient, headers: Headers) -> dict[str, Any]:
    response = client.post("/labeling/tasks/lease", headers=headers)
    assert response.status_code == 200, response.text
    body: dict[str, Any] = response.json()
    return body


def expire_lease(db_sessions: Sessions, task_id: int) -> None:
    with db_sessions() as session:
        session.execute(
            update(LabelTask)
            .where(LabelTask.id == task_id)
            .values(lease_expires_at=utcnow() - dt.timedelta(seconds=1))
        )
        session.commit()


def answer_all(client: TestClient, headers: Headers, task_id: int, answers: dict[int, int]) -> Any:
    body = [{"query_id": q, "class_id": c} for q, c in answers.items()]
    response = client.post(f"/labeling/tasks/{task_id}/answers", json=body, headers=headers)
    assert response.status_code == 200, response.text
    return response.json()


# ---- leasing ----


def test_lease_hands_out_the_oldest_open_task_with_what_to_label(
    client: TestClient, annotator: Headers, seed: Callable[..., SeededMission]
) -> None:
    seeded = seed(tasks=2, queries_per_task=5, size=32)
    task = lease(client, annotator)
    assert task["id"] == seeded.task_ids[0]
    assert task["mission_id"] == seeded.mission_id
    assert task["frame_id"] == seeded.frame_ids[0]
    assert task["kind"] == "sparse"
    assert (task["total"], task["answered"]) == (5, 0)
    assert len(task["queries"]) == 5
    assert all(0 <= q["row"] < 32 and 0 <= q["col"] < 32 for q in task["queries"])
    assert task["image_url"] == f"/labeling/tasks/{task['id']}/image"
    assert (task["width_px"], task["height_px"]) == (32, 32)
    assert [c["id"] for c in task["classes"]] == list(range(7))
    assert task["void_id"] == 0
    expires = dt.datetime.fromisoformat(task["lease_expires_at"])
    assert dt.timedelta(seconds=590) < expires - utcnow() <= dt.timedelta(seconds=600)


def test_lease_is_204_when_nothing_is_open(client: TestClient, annotator: Headers) -> None:
    response = client.post("/labeling/tasks/lease", headers=annotator)
    assert response.status_code == 204
    assert response.content == b""


def test_holder_gets_the_same_task_back_and_others_get_the_next(
    client: TestClient,
    annotator: Headers,
    other_annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
    make_token: Callable[[str], str],
) -> None:
    seeded = seed(tasks=2, queries_per_task=3)
    first = lease(client, annotator)
    again = lease(client, annotator)
    assert again["id"] == first["id"] == seeded.task_ids[0]
    assert again["lease_expires_at"] >= first["lease_expires_at"]  # renewed
    assert lease(client, other_annotator)["id"] == seeded.task_ids[1]
    # The second annotator asking again renews its own lease, never takes the first's.
    assert lease(client, other_annotator)["id"] == seeded.task_ids[1]
    # Both taken: a third annotator finds nothing.
    third = {"Authorization": f"Bearer {make_token('annotator')}"}
    assert client.post("/labeling/tasks/lease", headers=third).status_code == 204
    with db_sessions() as session:
        holders = dict(session.execute(select(LabelTask.id, LabelTask.lease_holder_id)).all())
    assert holders[seeded.task_ids[0]] == principal_id(db_sessions, annotator)
    assert holders[seeded.task_ids[1]] == principal_id(db_sessions, other_annotator)


def test_all_tasks_leased_is_204_for_a_third_annotator(
    client: TestClient,
    annotator: Headers,
    make_token: Callable[[str], str],
    seed: Callable[..., SeededMission],
) -> None:
    seed(tasks=1, queries_per_task=3)
    lease(client, annotator)
    third = {"Authorization": f"Bearer {make_token('annotator')}"}
    assert client.post("/labeling/tasks/lease", headers=third).status_code == 204


def test_an_expired_lease_returns_the_task_to_the_queue(
    client: TestClient,
    annotator: Headers,
    other_annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seeded = seed(tasks=1, queries_per_task=4)
    task = lease(client, annotator)
    answers = truth(db_sessions, task["id"])
    first_query = next(iter(answers))
    answer_all(client, annotator, task["id"], {first_query: answers[first_query]})
    expire_lease(db_sessions, task["id"])

    taken = lease(client, other_annotator)
    assert taken["id"] == seeded.task_ids[0]
    assert taken["answered"] == 1  # the first annotator's answer stayed
    assert first_query not in {q["id"] for q in taken["queries"]}

    # The first annotator lost it: answers are refused and nothing is recorded.
    late = [{"query_id": q, "class_id": c} for q, c in answers.items()]
    with unchanged(db_sessions):
        response = client.post(
            f"/labeling/tasks/{task['id']}/answers", json=late, headers=annotator
        )
        assert "leased to another annotator" in error_of(response, 409)


def test_answering_after_the_own_lease_expired_is_409(
    client: TestClient,
    annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seed(tasks=1, queries_per_task=2)
    task = lease(client, annotator)
    expire_lease(db_sessions, task["id"])
    body = [{"query_id": task["queries"][0]["id"], "class_id": 1}]
    with unchanged(db_sessions):
        response = client.post(
            f"/labeling/tasks/{task['id']}/answers", json=body, headers=annotator
        )
        assert "expired" in error_of(response, 409)
    # Leasing again (nobody else took it) gives it back.
    assert lease(client, annotator)["id"] == task["id"]


def test_a_re_sent_batch_is_acknowledged_after_the_lease_expired(
    client: TestClient,
    annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    # The page lost the first response (the server restarted) and sends the batch again.
    seed(tasks=1, queries_per_task=3)
    task = lease(client, annotator)
    first, second = (q["id"] for q in task["queries"][:2])
    answer_all(client, annotator, task["id"], {first: 2, second: None})
    expire_lease(db_sessions, task["id"])
    path = f"/labeling/tasks/{task['id']}/answers"
    with unchanged(db_sessions):
        again = answer_all(client, annotator, task["id"], {first: 2, second: None})
        assert (again["recorded"], again["answered"], again["done"]) == (0, 2, False)
        assert again["lease_expires_at"] is None  # acknowledged, not re-leased
        # Anything new or changed in it needs a live lease.
        changed = [{"query_id": first, "class_id": 3}]
        assert "expired" in error_of(client.post(path, json=changed, headers=annotator), 409)
        third = task["queries"][2]["id"]
        more = [{"query_id": first, "class_id": 2}, {"query_id": third, "class_id": 1}]
        assert "expired" in error_of(client.post(path, json=more, headers=annotator), 409)


def test_a_re_sent_last_batch_is_acknowledged_once_the_task_is_done(
    client: TestClient,
    annotator: Headers,
    other_annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seed(tasks=1, queries_per_task=2)
    task = lease(client, annotator)
    answers = truth(db_sessions, task["id"])
    assert answer_all(client, annotator, task["id"], answers)["done"] is True
    path = f"/labeling/tasks/{task['id']}/answers"
    body = [{"query_id": q, "class_id": c} for q, c in answers.items()]
    with unchanged(db_sessions):
        again = answer_all(client, annotator, task["id"], answers)
        assert (again["recorded"], again["answered"], again["total"]) == (0, 2, 2)
        assert again["done"] is True
        # Someone else's copy of the batch is not theirs to re-send.
        response = client.post(path, json=body, headers=other_annotator)
        assert "only your own answers" in error_of(response, 409)
        other_class = 1 if body[0]["class_id"] != 1 else 2
        changed = [{"query_id": body[0]["query_id"], "class_id": other_class}]
        response = client.post(path, json=changed, headers=annotator)
        assert error_of(response, 409) == (  # the mission's last task: it trains on them
            f"Label task {task['id']} is done and its answers can't be changed: its mission "
            f"{task['mission_id']} is training (its labels are being used).")


def test_the_annotator_may_change_a_just_finished_task_while_its_mission_labels(
    client: TestClient,
    annotator: Headers,
    other_annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    """The page's Undo stopped at a task boundary: the finished task took no change."""
    seeded = seed(tasks=2, queries_per_task=2)
    first = lease(client, annotator)
    answers = truth(db_sessions, first["id"])
    assert answer_all(client, annotator, first["id"], answers)["done"] is True
    second = lease(client, annotator)
    assert second["id"] != first["id"]
    query, was = next(iter(answers.items()))
    now = 1 if was != 1 else 2
    path = f"/labeling/tasks/{first['id']}/answers"
    changed = client.post(path, json=[{"query_id": query, "class_id": now}], headers=annotator)
    assert changed.status_code == 200, changed.text
    assert {k: changed.json()[k] for k in ("recorded", "answered", "total", "done")} == {
        "recorded": 1, "answered": 2, "total": 2, "done": True}
    with db_sessions() as session:
        stored = session.get(PixelQuery, query)
        assert stored is not None and stored.class_id == now
        history = session.scalars(select(PixelAnswer.class_id).where(
            PixelAnswer.query_id == query).order_by(PixelAnswer.id)).all()
        assert list(history) == [was, now]
        held = session.get(LabelTask, second["id"])
        assert held is not None and held.lease_holder_id == principal_id(db_sessions, annotator)
        done = session.get(LabelTask, first["id"])
        assert done is not None and done.status == "done"
        assert session.get(Mission, seeded.mission_id).status == "labelling"  # type: ignore[union-attr]
    progress = client.get(f"/labeling/progress?mission_id={seeded.mission_id}",
                          headers=annotator).json()["missions"][0]
    assert (progress["answered"], progress["tasks_done"]) == (2, 1)  # counted once

    with unchanged(db_sessions):
        theirs = client.post(path, json=[{"query_id": query, "class_id": was}],
                             headers=other_annotator)
        assert "only your own answers" in error_of(theirs, 409)
    with db_sessions() as session:
        session.execute(update(LabelTask).where(LabelTask.id == first["id"]).values(
            completed_at=utcnow() - dt.timedelta(seconds=601)))
        session.commit()
    with unchanged(db_sessions):
        late = client.post(path, json=[{"query_id": query, "class_id": was}], headers=annotator)
        assert "it was done 601 s ago; answers can be changed for 600 s" in error_of(late, 409)


def test_a_re_sent_vote_is_acknowledged_after_the_lease_was_handed_on(
    client: TestClient,
    annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seed(tasks=1, queries_per_task=2, repeated=1)
    task = lease(client, annotator)
    answers = truth(db_sessions, task["id"])
    first = answer_all(client, annotator, task["id"], answers)
    # The repeated query waits for a second annotator: this one's lease ended.
    assert (first["done"], first["lease_expires_at"]) == (False, None)
    with unchanged(db_sessions):
        again = answer_all(client, annotator, task["id"], answers)
        assert (again["recorded"], again["done"]) == (0, False)


@pytest.mark.parametrize("role", ["operator", "vehicle"])
def test_only_annotators_lease(
    client: TestClient,
    role: str,
    make_token: Callable[[str], str],
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seed(tasks=1, queries_per_task=2)
    headers = {"Authorization": f"Bearer {make_token(role)}"}
    with unchanged(db_sessions):
        assert role in error_of(client.post("/labeling/tasks/lease", headers=headers), 403)
        error_of(client.post("/labeling/tasks/lease"), 401)


# ---- answers ----


def test_partial_answers_renew_the_lease_and_count(
    client: TestClient,
    annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seed(tasks=1, queries_per_task=6)
    task = lease(client, annotator)
    answers = list(truth(db_sessions, task["id"]).items())
    with db_sessions() as session:
        session.execute(
            update(LabelTask)
            .where(LabelTask.id == task["id"])
            .values(lease_expires_at=utcnow() + dt.timedelta(seconds=5))
        )
        session.commit()
    result = answer_all(client, annotator, task["id"], dict(answers[:2]))
    assert result["answered"] == 2
    assert result["open"] == 4
    assert result["total"] == 6
    assert result["recorded"] == 2
    assert result["done"] is False
    renewed = dt.datetime.fromisoformat(result["lease_expires_at"])
    assert renewed - utcnow() > dt.timedelta(seconds=590)
    # A new lease call shows only what is still open.
    again = lease(client, annotator)
    assert again["answered"] == 2
    assert {q["id"] for q in again["queries"]} == {q for q, _ in answers[2:]}


def test_same_answer_is_a_no_op_and_a_change_is_kept_in_the_history(
    client: TestClient,
    annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seed(tasks=1, queries_per_task=3)
    task = lease(client, annotator)
    qid = task["queries"][0]["id"]
    assert answer_all(client, annotator, task["id"], {qid: 2})["recorded"] == 1
    with db_sessions() as session:
        before = db_state(session)
    assert answer_all(client, annotator, task["id"], {qid: 2})["recorded"] == 0
    with db_sessions() as session:
        after = db_state(session)
    # Only the lease was renewed.
    assert after["pixel_query"] == before["pixel_query"]
    assert after["pixel_answer"] == before["pixel_answer"]
    assert answer_all(client, annotator, task["id"], {qid: 5})["recorded"] == 1
    assert answer_all(client, annotator, task["id"], {qid: None})["recorded"] == 1
    who = principal_id(db_sessions, annotator)
    with db_sessions() as session:
        history = session.execute(
            select(PixelAnswer.class_id, PixelAnswer.principal_id)
            .where(PixelAnswer.query_id == qid)
            .order_by(PixelAnswer.id)
        ).all()
        query = session.get(PixelQuery, qid)
        assert query is not None
        assert (query.answered, query.class_id, query.answered_by_id) == (True, None, who)
        assert query.answered_at is not None
    assert [tuple(h) for h in history] == [(2, who), (5, who), (None, who)]


def test_a_query_named_twice_in_one_batch_takes_the_last_answer(
    client: TestClient,
    annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seed(tasks=1, queries_per_task=2)
    task = lease(client, annotator)
    qid = task["queries"][0]["id"]
    body = [{"query_id": qid, "class_id": 1}, {"query_id": qid, "class_id": 3}]
    response = client.post(f"/labeling/tasks/{task['id']}/answers", json=body, headers=annotator)
    assert response.json()["recorded"] == 1
    with db_sessions() as session:
        assert session.scalar(select(PixelQuery.class_id).where(PixelQuery.id == qid)) == 3


@pytest.mark.parametrize(
    ("class_id", "named"), [(0, "class_id 0"), (7, "class_id 7"), (-1, "class_id -1")]
)
def test_a_class_that_is_not_an_answer_is_422(
    client: TestClient,
    annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
    class_id: int,
    named: str,
) -> None:
    seed(tasks=1, queries_per_task=2)
    task = lease(client, annotator)
    body = [{"query_id": q["id"], "class_id": 1} for q in task["queries"][:1]]
    body.append({"query_id": task["queries"][1]["id"], "class_id": class_id})
    with unchanged(db_sessions):
        response = client.post(
            f"/labeling/tasks/{task['id']}/answers", json=body, headers=annotator
        )
        assert named in error_of(response, 422)


def test_a_query_of_another_task_is_422(
    client: TestClient,
    annotator: Headers,
    other_annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seed(tasks=2, queries_per_task=2)
    mine = lease(client, annotator)
    theirs = lease(client, other_annotator)
    foreign = theirs["queries"][0]["id"]
    body = [{"query_id": mine["queries"][0]["id"], "class_id": 1}]
    body += [{"query_id": foreign, "class_id": 1}, {"query_id": 999_999, "class_id": 1}]
    with unchanged(db_sessions):
        response = client.post(
            f"/labeling/tasks/{mine['id']}/answers", json=body, headers=annotator
        )
        detail = error_of(response, 422)
    assert str(foreign) in detail and "999999" in detail


@pytest.mark.parametrize(
    "body",
    [
        {"query_id": 1, "class_id": 1},
        [{"query_id": 1}],
        [{"query_id": "1", "class_id": 1}],
        [{"query_id": 1, "class_id": 1, "extra": True}],
    ],
)
def test_malformed_answers_use_the_shared_error_shape(
    client: TestClient,
    annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
    body: Any,
) -> None:
    seed(tasks=1, queries_per_task=2)
    task = lease(client, annotator)
    with unchanged(db_sessions):
        response = client.post(
            f"/labeling/tasks/{task['id']}/answers", json=body, headers=annotator
        )
        error_of(response, 422)
        assert response.json()["error"] == "ValidationError"


def test_answering_without_a_lease_is_409(
    client: TestClient,
    annotator: Headers,
    other_annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seeded = seed(tasks=2, queries_per_task=2)
    with db_sessions() as session:
        qid = session.scalar(
            select(PixelQuery.id).where(PixelQuery.task_id == seeded.task_ids[1]).limit(1)
        )
    body = [{"query_id": qid, "class_id": 1}]
    path = f"/labeling/tasks/{seeded.task_ids[1]}/answers"
    with unchanged(db_sessions):
        assert "no lease" in error_of(client.post(path, json=body, headers=annotator), 409)
    lease(client, other_annotator)  # task 0
    lease(client, annotator)  # task 1
    path0 = f"/labeling/tasks/{seeded.task_ids[0]}/answers"
    with unchanged(db_sessions):
        response = client.post(path0, json=body, headers=annotator)
        assert "leased to another annotator" in error_of(response, 409)


def test_unknown_task_is_404(
    client: TestClient, annotator: Headers, operator: Headers, db_sessions: Sessions
) -> None:
    body = [{"query_id": 1, "class_id": 1}]
    with unchanged(db_sessions):
        for response in (
            client.post("/labeling/tasks/424242/answers", json=body, headers=annotator),
            client.post("/labeling/tasks/424242/release", headers=annotator),
            client.get("/labeling/tasks/424242/image", headers=annotator),
            client.put(
                "/labeling/tasks/424242/mask",
                content=encode_png(np.zeros((4, 4), np.uint8), rgb=False),
                headers={**annotator, "Content-Type": "image/png"},
            ),
            client.get("/missions/424242/labels", headers=operator),
        ):
            assert "424242" in error_of(response, 404)


# ---- completion ----


def test_finishing_the_last_task_queues_training_exactly_once(
    client: TestClient,
    annotator: Headers,
    other_annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seeded = seed(tasks=2, queries_per_task=4)
    first, second = lease(client, annotator), lease(client, other_annotator)
    assert answer_all(client, annotator, first["id"], truth(db_sessions, first["id"]))["done"]
    with db_sessions() as session:
        assert session.scalar(select(func.count(Job.id))) == 0
        mission = session.get(Mission, seeded.mission_id)
        assert mission is not None and mission.status == "labelling"
        done = session.get(LabelTask, first["id"])
        assert done is not None
        assert (done.status, done.lease_holder_id, done.lease_expires_at) == ("done", None, None)
        assert done.completed_at is not None

    result = answer_all(client, other_annotator, second["id"], truth(db_sessions, second["id"]))
    assert result == {
        "task_id": second["id"],
        "total": 4,
        "answered": 4,
        "open": 0,
        "recorded": 4,
        "done": True,
        "lease_expires_at": None,
    }
    with db_sessions() as session:
        jobs = session.execute(select(Job.kind, Job.mission_id, Job.status)).all()
        mission = session.get(Mission, seeded.mission_id)
        assert mission is not None and mission.status == "training"
    assert [tuple(j) for j in jobs] == [("train", seeded.mission_id, "queued")]

    # A done task takes nothing more, and nothing is leased any more.
    qid = next(iter(truth(db_sessions, second["id"])))
    with unchanged(db_sessions):
        response = client.post(
            f"/labeling/tasks/{second['id']}/answers",
            json=[{"query_id": qid, "class_id": 6}],
            headers=other_annotator,
        )
        assert "done" in error_of(response, 409)
        assert client.post("/labeling/tasks/lease", headers=annotator).status_code == 204


def test_the_events_of_the_last_answers_keep_the_order_they_were_recorded_in(
    client: TestClient,
    annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    # The progress event is one Core INSERT run at once; the mission's status and the training
    # job's events are ORM rows flushed at commit. Ids must still follow the order of the code:
    # the mission moves on, then the progress that made it move.
    seeded = seed(tasks=1, queries_per_task=3)
    task = lease(client, annotator)
    with db_sessions() as session:
        first = session.scalar(select(func.max(Event.id))) or 0
    assert answer_all(client, annotator, task["id"], truth(db_sessions, task["id"]))["done"]
    with db_sessions() as session:
        events = session.execute(
            select(Event.kind, Event.data).where(Event.id > first).order_by(Event.id)
        ).all()
    kinds = [kind for kind, _data in events]
    assert kinds[-1] == "labeling.progress" and kinds.count("labeling.progress") == 1
    assert "mission.status" in kinds and "job.queued" in kinds
    assert events[-1].data == {
        "mission_id": seeded.mission_id,
        "answered": 3,
        "total": 3,
        "tasks": 1,
        "tasks_done": 1,
    }


def test_a_task_made_without_a_query_count_is_counted_from_its_queries(
    client: TestClient,
    annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    # Lease and answers read a task's size from its counters; a task of older code has none.
    seed(tasks=1, queries_per_task=4)
    with db_sessions() as session:
        session.execute(update(LabelTask).values(query_count=None))
        session.commit()
    task = lease(client, annotator)
    assert (task["total"], task["answered"]) == (4, 0)
    answers = list(truth(db_sessions, task["id"]).items())
    result = answer_all(client, annotator, task["id"], dict(answers[:3]))
    assert (result["total"], result["answered"], result["done"]) == (4, 3, False)
    result = answer_all(client, annotator, task["id"], dict(answers[3:]))
    assert (result["total"], result["answered"], result["done"]) == (4, 4, True)


def test_unsure_answers_complete_a_task_too(
    client: TestClient,
    annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seed(tasks=1, queries_per_task=3)
    task = lease(client, annotator)
    result = answer_all(client, annotator, task["id"], {q["id"]: None for q in task["queries"]})
    assert result["done"] is True


# ---- dense masks ----


def test_a_dense_mask_completes_its_task(
    client: TestClient,
    annotator: Headers,
    operator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seeded = seed(tasks=1, kind="dense", size=24)
    task = lease(client, annotator)
    assert (task["kind"], task["total"], task["queries"]) == ("dense", 0, [])
    mask = np.random.default_rng(1).integers(0, 7, (24, 24), dtype=np.uint8)
    response = client.put(
        f"/labeling/tasks/{task['id']}/mask",
        content=encode_png(mask, rgb=False),
        headers={**annotator, "Content-Type": "image/png"},
    )
    assert response.status_code == 200, response.text
    assert response.json() == {"task_id": task["id"], "done": True, "width_px": 24, "height_px": 24}
    with db_sessions() as session:
        stored = session.get(LabelTask, task["id"])
        assert stored is not None and stored.mask_png is not None
        assert stored.status == "done"
        assert stored.mask_by_id == principal_id(db_sessions, annotator)
        np.testing.assert_array_equal(decode_label_png(stored.mask_png), mask)
        mission = session.get(Mission, seeded.mission_id)
        assert mission is not None and mission.status == "training"
        assert session.scalar(select(func.count(Job.id))) == 1

    exported = client.get(
        f"/missions/{seeded.mission_id}/labels",
        params={"format": "png", "frame_id": seeded.frame_ids[0]},
        headers=operator,
    )
    np.testing.assert_array_equal(decode_label_png(exported.content), mask)
    listing = client.get(f"/missions/{seeded.mission_id}/labels", headers=operator).json()
    assert [d["frame_id"] for d in listing["dense"]] == seeded.frame_ids


@pytest.mark.parametrize(
    ("mask", "status", "named"),
    [
        (encode_png(np.ones((20, 24), np.uint8), rgb=False), 422, "24x20"),
        (encode_png(np.full((24, 24), 9, np.uint8), rgb=False), 422, "[9]"),
        (encode_png(np.ones((24, 24, 3), np.uint8)), 422, "single-channel"),
        (b"not a png", 422, "not a PNG"),
    ],
)
def test_a_bad_mask_is_refused(
    client: TestClient,
    annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
    mask: bytes,
    status: int,
    named: str,
) -> None:
    seed(tasks=1, kind="dense", size=24)
    task = lease(client, annotator)
    with unchanged(db_sessions):
        response = client.put(
            f"/labeling/tasks/{task['id']}/mask",
            content=mask,
            headers={**annotator, "Content-Type": "image/png"},
        )
        assert named in error_of(response, status)


def test_masks_and_answers_go_to_the_right_kind_of_task(
    client: TestClient,
    annotator: Headers,
    other_annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seed(tasks=1, queries_per_task=2, size=24)
    seed(tasks=1, kind="dense", size=24)
    sparse, dense = lease(client, annotator), lease(client, other_annotator)
    png = encode_png(np.ones((24, 24), np.uint8), rgb=False)
    with unchanged(db_sessions):
        response = client.put(
            f"/labeling/tasks/{sparse['id']}/mask",
            content=png,
            headers={**annotator, "Content-Type": "image/png"},
        )
        assert "sparse" in error_of(response, 422)
        response = client.post(
            f"/labeling/tasks/{dense['id']}/answers",
            json=[{"query_id": 1, "class_id": 1}],
            headers=other_annotator,
        )
        assert "dense" in error_of(response, 422)
        # Without the lease: 409 before anything else is looked at.
        response = client.put(
            f"/labeling/tasks/{dense['id']}/mask",
            content=png,
            headers={**annotator, "Content-Type": "image/png"},
        )
        assert "another annotator" in error_of(response, 409)


# ---- release, image, progress ----


def test_release_returns_the_task_to_the_queue(
    client: TestClient,
    annotator: Headers,
    other_annotator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seed(tasks=1, queries_per_task=2)
    task = lease(client, annotator)
    with unchanged(db_sessions):
        response = client.post(f"/labeling/tasks/{task['id']}/release", headers=other_annotator)
        assert "only the holder" in error_of(response, 409)
    response = client.post(f"/labeling/tasks/{task['id']}/release", headers=annotator)
    assert response.json() == {"task_id": task["id"], "released": True}
    with db_sessions() as session:
        released = session.get(LabelTask, task["id"])
        assert released is not None
        assert (released.lease_holder_id, released.lease_expires_at) == (None, None)
    # Releasing what one does not hold is a no-op.
    with unchanged(db_sessions):
        response = client.post(f"/labeling/tasks/{task['id']}/release", headers=annotator)
        assert response.json() == {"task_id": task["id"], "released": False}
    assert lease(client, other_annotator)["id"] == task["id"]


def test_the_task_image_is_the_frame_png(
    client: TestClient,
    annotator: Headers,
    operator: Headers,
    vehicle: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seeded = seed(tasks=1, queries_per_task=1)
    with db_sessions() as session:
        frame = session.get(Frame, seeded.frame_ids[0])
        assert frame is not None
        png = frame.image_png
    for headers in (annotator, operator):
        response = client.get(f"/labeling/tasks/{seeded.task_ids[0]}/image", headers=headers)
        assert response.status_code == 200
        assert response.headers["content-type"] == "image/png"
        assert response.content == png
    error_of(client.get(f"/labeling/tasks/{seeded.task_ids[0]}/image", headers=vehicle), 403)


def test_progress_per_mission_and_per_annotator(
    client: TestClient,
    annotator: Headers,
    other_annotator: Headers,
    operator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seeded = seed(tasks=3, queries_per_task=4)
    first, second = lease(client, annotator), lease(client, other_annotator)
    answer_all(client, annotator, first["id"], truth(db_sessions, first["id"]))
    partial = dict(list(truth(db_sessions, second["id"]).items())[:2])
    qid = next(iter(partial))
    answer_all(client, other_annotator, second["id"], {qid: 1})
    answer_all(client, other_annotator, second["id"], {**partial, qid: None})

    body = client.get("/labeling/progress", headers=operator).json()
    assert body["missions"] == [
        {
            "mission_id": seeded.mission_id,
            "status": "labelling",
            "tasks": 3,
            "tasks_done": 1,
            "tasks_leased": 1,
            "queries": 12,
            "answered": 6,
            "unsure": 1,
        }
    ]
    people = {a["principal_id"]: a for a in body["annotators"]}
    me, them = principal_id(db_sessions, annotator), principal_id(db_sessions, other_annotator)
    assert people[me] | {"name": ""} == {
        "principal_id": me,
        "name": "",
        "tasks": 1,
        "tasks_done": 1,
        "answers_given": 4,
        "answered": 4,
        "unsure": 0,
        "masks": 0,
    }
    assert people[them]["tasks"] == 1 and people[them]["tasks_done"] == 0
    assert people[them]["answers_given"] == 3  # qid twice: 1, then unsure
    assert (people[them]["answered"], people[them]["unsure"]) == (2, 1)

    filtered = client.get(
        "/labeling/progress", params={"mission_id": seeded.mission_id + 1000}, headers=annotator
    ).json()
    assert filtered == {"missions": [], "annotators": []}


# ---- export ----


def test_export_lists_human_and_pseudo_labels_per_frame(
    client: TestClient,
    annotator: Headers,
    operator: Headers,
    seed: Callable[..., SeededMission],
    db_sessions: Sessions,
) -> None:
    seeded = seed(tasks=1, queries_per_task=3, size=16)
    task = lease(client, annotator)
    queries = {q["id"]: (q["row"], q["col"]) for q in task["queries"]}
    ids = list(queries)
    answer_all(client, annotator, task["id"], {ids[0]: 2, ids[1]: None, ids[2]: 5})
    with db_sessions() as session:
        inbetween = Frame(
            mission_id=seeded.mission_id,
            seq=99,
            kind="in_between",
            x=1.0,
            y=1.0,
            z=30.0,
            width_px=16,
            height_px=16,
            image_png=b"png",
            sha256="0" * 64,
        )
        session.add(inbetween)
        session.flush()
        for pixels in ([[0, 0, 1]], [[1, 2, 3], [15, 15, 4]]):  # the newer one counts
            session.add(
                PseudoLabel(
                    frame_id=inbetween.id,
                    after_mission_id=seeded.mission_id,
                    strategy="uncertainty_random",
                    pixels=pixels,
                    count=len(pixels),
                )
            )
            session.flush()
        pseudo_frame = inbetween.id
        session.commit()

    error_of(client.get(f"/missions/{seeded.mission_id}/labels", headers=annotator), 403)
    body = client.get(f"/missions/{seeded.mission_id}/labels", headers=operator).json()
    assert body["mission_id"] == seeded.mission_id and body["void_id"] == 0
    assert body["dense"] == []
    [human] = body["human"]
    assert human["frame_id"] == seeded.frame_ids[0] and human["task_id"] == task["id"]
    assert sorted(map(tuple, human["pixels"])) == sorted(
        [(*queries[ids[0]], 2), (*queries[ids[2]], 5)]
    )
    [pseudo] = body["pseudo"]
    assert pseudo["frame_id"] == pseudo_frame
    assert pseudo["pixels"] == [[1, 2, 3], [15, 15, 4]]

    def mask(frame_id: int) -> Any:
        response = client.get(
            f"/missions/{seeded.mission_id}/labels",
            params={"format": "png", "frame_id": frame_id},
            headers=operator,
        )
        assert response.status_code == 200, response.text
        assert response.headers["content-type"] == "image/png"
        return decode_label_png(response.content)

    human_mask = mask(seeded.frame_ids[0])
    expected = np.zeros((16, 16), np.uint8)
    expected[queries[ids[0]]] = 2
    expected[queries[ids[2]]] = 5
    np.testing.assert_array_equal(human_mask, expected)
    pseudo_mask = mask(pseudo_frame)
    assert pseudo_mask[1, 2] == 3 and pseudo_mask[15, 15] == 4 and pseudo_mask[0, 0] == 0
    assert int((pseudo_mask != 0).sum()) == 2

    path = f"/missions/{seeded.mission_id}/labels"
    assert "frame_id" in error_of(client.get(path, params={"format": "png"}, headers=operator), 422)
    error_of(client.get(path, params={"format": "tiff"}, headers=operator), 422)
    other = seed(tasks=1, queries_per_task=1)
    assert str(other.frame_ids[0]) in error_of(
        client.get(
            path, params={"format": "png", "frame_id": other.frame_ids[0]}, headers=operator
        ),
        404,
    )


# ---- the page ----


def test_the_annotator_page_loads_without_a_token(client: TestClient) -> None:
    page = client.get("/labeling/")
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    assert "/labeling/static/app.js" in page.text
    assert client.get("/labeling", follow_redirects=False).status_code in (307, 308)
    script = client.get("/labeling/static/app.js")
    assert script.status_code == 200 and "javascript" in script.headers["content-type"]
    assert "text/css" in client.get("/labeling/static/app.css").headers["content-type"]
    assert "index.html" not in error_of(client.get("/labeling/static/..%2Fqueue.py"), 404)
    error_of(client.get("/labeling/static/index.html"), 404)
