"""Sixteen oracle annotators label one mission at once over HTTP (a real uvicorn server, on
SQLite and, with IPP_TEST_DATABASE_URL, PostgreSQL). Two of them walk away from their first
task halfway, so its lease expires and someone else finishes it; their late answers are
refused. Afterwards: no task was held by two annotators at once, every query has exactly
one answer (the true class), nothing was lost, no 5xx, one training run queued."""

from __future__ import annotations

import itertools
import os
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
from sqlalchemy import Engine, func, select, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session

from service.core.auth import Role, create_token
from service.core.db import make_engine
from service.core.models import Frame, Job, LabelTask, Mission, PixelAnswer, PixelQuery
from tests.support.databases import BACKENDS
from tests.support.seed import SeededMission, seed_labelling_mission, true_answers, truth_class
from tests.support.servers import live_server

pytestmark = pytest.mark.slow

ANNOTATORS = 16
QUITTERS = 2  # of them walk away from their first task halfway and try to finish it too late
TASKS = 40
QUERIES = 50
BATCH = 25
LEASE_TTL_S = 5.0  # long enough that a loaded CI box does not expire working leases
SCHEMA = "labeling_concurrency"


@pytest.fixture(params=BACKENDS)
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'concurrency.sqlite3'}"
        return
    # A schema of its own, so the session-wide test database (public schema) stays intact.
    base = os.environ["IPP_TEST_DATABASE_URL"]
    admin = make_engine(base)
    with admin.begin() as conn:
        conn.execute(text(f"DROP SCHEMA IF EXISTS {SCHEMA} CASCADE"))
        conn.execute(text(f"CREATE SCHEMA {SCHEMA}"))
    url = make_url(base).update_query_dict({"options": f"-csearch_path={SCHEMA}"})
    try:
        yield url.render_as_string(hide_password=False)
    finally:
        with admin.begin() as conn:
            conn.execute(text(f"DROP SCHEMA IF EXISTS {SCHEMA} CASCADE"))
        admin.dispose()


@dataclass
class Hold:
    """One annotator's hold on one task, as the client saw it: from sending the lease
    request to the last accepted answer (a superset of the real lease period)."""

    task_id: int
    principal_id: int
    start: float
    end: float


@dataclass
class Log:
    holds: list[Hold] = field(default_factory=list)
    statuses: Counter[tuple[str, int]] = field(default_factory=Counter)
    refused_late: int = 0
    recorded: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def status(self, what: str, code: int) -> None:
        with self.lock:
            self.statuses[(what, code)] += 1


def annotate(
    base_url: str,
    token: str,
    principal_id: int,
    seq_of_frame: dict[int, int],
    quitter: bool,
    log: Log,
    errors: list[BaseException],
    leased: threading.Event,
) -> None:
    try:
        with httpx.Client(
            base_url=base_url, headers={"Authorization": f"Bearer {token}"}, timeout=60
        ) as client:
            _annotate(client, principal_id, seq_of_frame, quitter, log, leased)
    except BaseException as exc:  # surfaced by the test thread
        errors.append(exc)


def _annotate(
    client: httpx.Client,
    principal_id: int,
    seq_of_frame: dict[int, int],
    quitter: bool,
    log: Log,
    leased: threading.Event,
) -> None:
    while True:
        sent = time.monotonic()
        response = client.post("/labeling/tasks/lease")
        log.status("lease", response.status_code)
        leased.set()
        if response.status_code == 204:
            # Others may still hold tasks that come back when a lease runs out.
            progress = client.get("/labeling/progress").json()["missions"][0]
            if progress["tasks_done"] == progress["tasks"]:
                return
            time.sleep(0.1)
            continue
        assert response.status_code == 200, response.text
        task = response.json()
        hold = Hold(task["id"], principal_id, sent, time.monotonic())
        answers = true_answers(task, seq_of_frame)
        for i in range(0, len(answers), BATCH):
            if quitter and i > 0:
                quitter = False
                time.sleep(LEASE_TTL_S + 1.0)  # walk away: the lease expires meanwhile
                late = client.post(f"/labeling/tasks/{task['id']}/answers", json=answers[i:])
                log.status("answers", late.status_code)
                assert late.status_code == 409, late.text
                with log.lock:
                    log.refused_late += 1
                    log.holds.append(hold)
                return  # gone for good: someone else has to finish the task
            response = client.post(
                f"/labeling/tasks/{task['id']}/answers", json=answers[i : i + BATCH]
            )
            log.status("answers", response.status_code)
            if response.status_code == 409:
                break  # our lease ran out under load: lease again, the rest stays open
            assert response.status_code == 200, response.text
            hold.end = time.monotonic()
            with log.lock:
                log.recorded += response.json()["recorded"]
        with log.lock:
            log.holds.append(hold)


def seed(
    engine: Engine, *, rng_seed: int = 7, repeated: int = 0, name: str = "oracle"
) -> tuple[SeededMission, dict[int, int], list[tuple[int, str]]]:
    with Session(engine) as session:
        seeded = seed_labelling_mission(
            session, tasks=TASKS, queries_per_task=QUERIES, size=96, rng_seed=rng_seed,
            repeated=repeated,
        )
        seqs = dict(
            session.execute(
                select(Frame.id, Frame.seq).where(Frame.mission_id == seeded.mission_id)
            ).all()
        )
        people = []
        for i in range(ANNOTATORS):
            principal, token = create_token(
                session=session, role=Role.annotator, name=f"{name}-{i}"
            )
            people.append((principal.id, token))
        session.commit()
    return seeded, seqs, people


def test_sixteen_annotators_label_a_mission_without_stepping_on_each_other(
    database_url: str, tmp_path: Path
) -> None:
    log = Log()
    errors: list[BaseException] = []
    with live_server(
        tmp_path / "data", database_url=database_url, lease_ttl_s=LEASE_TTL_S
    ) as live:
        base_url = live.base_url
        engine = make_engine(database_url)
        try:
            seeded, seqs, people = seed(engine)
            leased = [threading.Event() for _ in people]
            threads = [
                threading.Thread(
                    target=annotate,
                    args=(base_url, token, pid, seqs, i < QUITTERS, log, errors, leased[i]),
                )
                for i, (pid, token) in enumerate(people)
            ]
            # The quitters lease first, so each walks away from a fresh task of 50 queries
            # (not from the other quitter's half-done one).
            for thread, ready in zip(threads[:QUITTERS], leased, strict=False):
                thread.start()
                assert ready.wait(timeout=60), "a quitter could not lease"
            for thread in threads[QUITTERS:]:
                thread.start()
            for thread in threads:
                thread.join(timeout=300)
            assert not any(t.is_alive() for t in threads), "annotators still busy after 300 s"
            assert errors == []
            check_database(engine, seeded, seqs, log)
        finally:
            engine.dispose()

    assert not [k for k in log.statuses if k[1] >= 500], log.statuses
    assert log.refused_late == QUITTERS
    assert log.recorded == TASKS * QUERIES
    check_holds(log.holds)


def check_holds(holds: list[Hold]) -> None:
    by_task: dict[int, list[Hold]] = defaultdict(list)
    for hold in holds:
        by_task[hold.task_id].append(hold)
    assert len(by_task) == TASKS
    for task_id, task_holds in by_task.items():
        for a, b in itertools.combinations(task_holds, 2):
            if a.principal_id != b.principal_id:
                assert a.end <= b.start or b.end <= a.start, f"task {task_id} held by two at once"


def check_database(engine: Engine, seeded: SeededMission, seqs: dict[int, int], log: Log) -> None:
    with Session(engine) as session:
        queries = session.execute(
            select(
                PixelQuery.id,
                PixelQuery.row,
                PixelQuery.col,
                PixelQuery.answered,
                PixelQuery.class_id,
                PixelQuery.answered_by_id,
                LabelTask.frame_id,
            ).join(LabelTask, LabelTask.id == PixelQuery.task_id)
        ).all()
        assert len(queries) == TASKS * QUERIES
        for qid, row, col, answered, class_id, by, frame_id in queries:
            assert answered and by is not None, f"query {qid} has no answer"
            assert class_id == truth_class(seqs[frame_id], row, col), f"query {qid}"
        # One history row per query: nothing lost, nothing written twice.
        per_query = session.execute(
            select(PixelAnswer.query_id, func.count()).group_by(PixelAnswer.query_id)
        ).all()
        assert len(per_query) == TASKS * QUERIES and {n for _q, n in per_query} == {1}

        # Server side: within a task, each principal's answers form one unbroken run.
        history = session.execute(
            select(PixelQuery.task_id, PixelAnswer.principal_id, PixelAnswer.answered_at)
            .join(PixelQuery, PixelQuery.id == PixelAnswer.query_id)
            .order_by(PixelAnswer.answered_at, PixelAnswer.id)
        ).all()
        runs: dict[int, list[int]] = defaultdict(list)
        for task_id, who, _at in history:
            if not runs[task_id] or runs[task_id][-1] != who:
                runs[task_id].append(who)
        for task_id, who_in_turn in runs.items():
            assert len(who_in_turn) == len(set(who_in_turn)), f"task {task_id}: {who_in_turn}"
        handed_over = sum(len(w) > 1 for w in runs.values())
        # The abandoned tasks were finished by someone else.
        assert handed_over >= QUITTERS, (runs, log.statuses, log.refused_late)

        tasks = session.execute(
            select(LabelTask.status, LabelTask.lease_holder_id, LabelTask.completed_at)
        ).all()
        assert all(s == "done" and h is None and c is not None for s, h, c in tasks)
        mission = session.get(Mission, seeded.mission_id)
        assert mission is not None and mission.status == "training"
        jobs = session.execute(select(Job.kind, Job.mission_id)).all()
        assert [tuple(j) for j in jobs] == [("train", seeded.mission_id)]


def test_sixteen_annotators_vote_on_repeated_queries_without_a_5xx(
    database_url: str, tmp_path: Path
) -> None:
    """Every query asked of two annotators (a mission with repeat_share 1): batches that
    write several annotators' counters and complete tasks run side by side. On PostgreSQL
    they deadlocked (7 of 91 batches answered 500) until the counters were written in one
    order (labeling_api.counters.write_annotator_counts)."""
    lease_ttl_s = 30.0  # no lease runs out here: this is about concurrent writers
    log = Log()
    errors: list[BaseException] = []
    with live_server(
        tmp_path / "data", database_url=database_url, lease_ttl_s=lease_ttl_s
    ) as live:
        base_url = live.base_url
        engine = make_engine(database_url)
        try:
            seeded, seqs, people = seed(engine, rng_seed=8, repeated=QUERIES, name="voter")
            threads = [
                threading.Thread(
                    target=annotate,
                    args=(base_url, token, pid, seqs, False, log, errors, threading.Event()),
                )
                for pid, token in people
            ]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join(timeout=300)
            assert not any(t.is_alive() for t in threads), "annotators still busy after 300 s"
            assert errors == []
            with Session(engine) as session:
                statuses = session.scalars(
                    select(LabelTask.status).where(LabelTask.mission_id == seeded.mission_id)
                ).all()
                assert statuses == ["done"] * TASKS
                mission = session.get(Mission, seeded.mission_id)
                assert mission is not None and mission.status == "training"
                jobs = session.scalar(
                    select(func.count()).select_from(Job).where(Job.kind == "train")
                )
                assert jobs == 1
        finally:
            engine.dispose()
    assert not [k for k in log.statuses if k[1] >= 500], log.statuses
    assert log.statuses[("answers", 200)] > TASKS  # two annotators' batches per task at least


def test_concurrent_leases_of_one_annotator_hold_one_task(
    database_url: str, tmp_path: Path
) -> None:
    """Ten lease requests at once with one token: one task, leased once (PostgreSQL gave
    eight different tasks, each held until its lease ran out)."""
    lease_ttl_s = 60.0
    with live_server(
        tmp_path / "data", database_url=database_url, lease_ttl_s=lease_ttl_s
    ) as live:
        base_url = live.base_url
        engine = make_engine(database_url)
        try:
            with Session(engine) as session:
                seeded = seed_labelling_mission(session, tasks=10, queries_per_task=5, size=32)
                _principal, token = create_token(session=session, role=Role.annotator,
                                                 name="greedy")
                session.commit()
            start = threading.Barrier(10)
            got: list[int] = []
            lock = threading.Lock()

            def lease() -> None:
                with httpx.Client(base_url=base_url, timeout=60,
                                  headers={"Authorization": f"Bearer {token}"}) as client:
                    start.wait()
                    response = client.post("/labeling/tasks/lease")
                assert response.status_code == 200, response.text
                with lock:
                    got.append(response.json()["id"])

            threads = [threading.Thread(target=lease) for _ in range(10)]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join(timeout=60)
            assert len(got) == 10 and len(set(got)) == 1, got
            with Session(engine) as session:
                held = session.scalar(
                    select(func.count()).select_from(LabelTask).where(
                        LabelTask.mission_id == seeded.mission_id,
                        LabelTask.lease_holder_id.is_not(None),
                    )
                )
            assert held == 1
        finally:
            engine.dispose()
