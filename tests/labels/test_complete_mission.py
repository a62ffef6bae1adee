"""Completing a flight is a job (``complete``): it never holds the write lock for long (the
selection runs outside any transaction and the rows go in bounded chunks); a failed attempt
stores nothing, is retried, and after its last attempt the mission flies again, saying why; a
completion whose process died is retried by the queue (a vehicle asking again meanwhile gets
the same job, not a refusal). On a real SQLite file (one transaction is one write lock
there), counting rows per transaction; each job runs as a worker's job process runs it."""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import Engine, delete, event, func, insert, select, update
from sqlalchemy.orm import Session, sessionmaker
from torch import nn

from service.core import queue
from service.core.db import engine_from_settings, make_sessionmaker, unit_of_work
from service.core.errors import Conflict
from service.core.migrate import upgrade
from service.core.models import (
    Environment,
    Frame,
    Job,
    LabelTask,
    MapSnapshot,
    Mission,
    PixelQuery,
    Principal,
    utcnow,
)
from service.core.settings import Settings
from service.jobs.run import run_job
from service.labels import after_flight
from service.maps.area import AreaMap, fuse_next_batch, fuse_stored_frames, new_area_map
from service.maps.semantic_map import SemanticMap
from service.missions import lifecycle
from service.missions.service import abort_mission
from service.profiles import settings_profile
from service.runtime import Runtime
from tests.support.maps import assert_same_map
from tests.support.seed import seed_labelled_area

ALPHA = 1500
FRAMES = 3


@pytest.fixture
def file_settings(tmp_path: Path) -> Settings:
    settings = Settings(data_dir=tmp_path / "data", profile="tiny", embedded_worker=False,
                        cache_dir=tmp_path / "cache")
    settings.data_dir.mkdir(parents=True)
    upgrade(settings.effective_database_url)
    return settings


@pytest.fixture
def engine(file_settings: Settings) -> Iterator[Engine]:
    engine = engine_from_settings(file_settings)
    yield engine
    engine.dispose()


@pytest.fixture
def runtime(engine: Engine, file_settings: Settings) -> Runtime:
    settings = file_settings
    return Runtime(settings=settings, profile=settings_profile(settings),
                   sessions=make_sessionmaker(engine))


@pytest.fixture
def mission_id(runtime: Runtime) -> int:
    """A flying mission with FRAMES waypoint frames (48² px) and no tasks yet."""
    with unit_of_work(runtime.sessions) as session:
        seeded = seed_labelled_area(session, frames=FRAMES, queries=0, status="flying")
        session.execute(delete(LabelTask).where(LabelTask.mission_id == seeded.mission_id))
        session.execute(
            update(Mission)
            .where(Mission.id == seeded.mission_id)
            .values(human_strategy="random", human_alpha=ALPHA, pseudo_strategy="none")
        )
        return seeded.mission_id


class RowsPerTransaction:
    """Rows written by each transaction (executemany counts its parameter sets)."""

    def __init__(self, engine: Engine) -> None:
        self.current = 0
        self.done: list[int] = []
        event.listen(engine, "before_cursor_execute", self._execute)
        event.listen(engine, "commit", self._end)
        event.listen(engine, "rollback", self._end)

    def _execute(self, _conn: Any, _cursor: Any, statement: str, parameters: Any,
                 _context: Any, executemany: bool) -> None:
        if statement.lstrip().upper().startswith(("INSERT", "UPDATE", "DELETE")):
            self.current += len(parameters) if executemany else 1

    def _end(self, _conn: Any) -> None:
        if self.current:
            self.done.append(self.current)
        self.current = 0


def start(runtime: Runtime, mission_id: int, flight_map: MapSnapshot | None = None) -> int:
    """What POST .../complete does: the mission is 'completing' and its job queued."""
    with unit_of_work(runtime.sessions) as session:
        mission = session.get(Mission, mission_id, with_for_update=True)
        assert mission is not None
        return lifecycle.start_completion(session, mission, flight_map=flight_map).id


def run_attempts(runtime: Runtime, worker: str = "w") -> list[int]:
    """Claim and run queued completions one attempt at a time until none is queued; the exit
    codes (0 done, 1 the attempt failed)."""
    codes = []
    while True:
        with unit_of_work(runtime.sessions) as session:
            job = queue.claim(session, worker=worker, kinds=("complete",))
            job_id = None if job is None else job.id
        if job_id is None:
            return codes
        codes.append(run_job(runtime.settings, job_id, worker, sessions=runtime.sessions))


def counts(sessions: sessionmaker[Session], mission_id: int) -> tuple[str, int, int]:
    with sessions() as session:
        status = session.scalar(select(Mission.status).where(Mission.id == mission_id))
        tasks = session.scalar(
            select(func.count()).select_from(LabelTask).where(LabelTask.mission_id == mission_id)
        )
        queries = session.scalar(
            select(func.count())
            .select_from(PixelQuery)
            .join(LabelTask, LabelTask.id == PixelQuery.task_id)
            .where(LabelTask.mission_id == mission_id)
        )
    assert status is not None and tasks is not None and queries is not None
    return status, tasks, queries


def test_completion_writes_in_bounded_transactions(
    engine: Engine, runtime: Runtime, mission_id: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(after_flight, "WRITE_CHUNK_ROWS", 400)
    start(runtime, mission_id)
    rows = RowsPerTransaction(engine)
    assert run_attempts(runtime) == [0]
    assert counts(runtime.sessions, mission_id) == ("labelling", FRAMES, FRAMES * ALPHA)
    assert sum(rows.done) >= FRAMES * ALPHA
    # Every transaction stayed small: a chunk of queries plus the job's heartbeat.
    assert max(rows.done) <= 400 + 2, sorted(rows.done)[-5:]
    with runtime.sessions() as session:
        statuses = set(session.scalars(
            select(LabelTask.status).where(LabelTask.mission_id == mission_id)).all())
    assert statuses == {"open"}


def test_a_failed_completion_stores_nothing_and_the_mission_flies_again(
    runtime: Runtime, mission_id: int
) -> None:
    """A stored frame that is not an image fails the same way every time: one attempt (no
    retry of a 4xx kind of error), nothing stored, and the mission says why."""
    with unit_of_work(runtime.sessions) as session:  # the last frame's image is unreadable
        last = session.scalar(select(func.max(Frame.id)).where(Frame.mission_id == mission_id))
        session.execute(update(Frame).where(Frame.id == last).values(image_png=b"not a png"))
    job_id = start(runtime, mission_id)
    assert run_attempts(runtime) == [1]
    assert counts(runtime.sessions, mission_id) == ("flying", 0, 0)
    with runtime.sessions() as session:
        mission, job = session.get(Mission, mission_id), session.get(Job, job_id)
        assert mission is not None and job is not None
        assert (job.status, job.attempts) == ("failed", 1)
        assert mission.error is not None and "is not a PNG image" in mission.error
        assert mission.error.startswith(f"complete job {job_id} failed after 1 attempt: ")
    # It may be completed again: a new job (the image is fixed meanwhile).
    with unit_of_work(runtime.sessions) as session:
        good = session.scalar(select(Frame.image_png).where(Frame.id != last).limit(1))
        session.execute(update(Frame).where(Frame.id == last).values(image_png=good))
    assert start(runtime, mission_id) != job_id
    assert run_attempts(runtime) == [0]
    assert counts(runtime.sessions, mission_id) == ("labelling", FRAMES, FRAMES * ALPHA)
    with runtime.sessions() as session:
        assert session.scalar(select(Mission.error).where(Mission.id == mission_id)) is None


def test_a_completion_whose_process_died_is_asked_again_and_retried(
    runtime: Runtime, mission_id: int
) -> None:
    """An attempt died after inserting part of its rows. A vehicle asking again meanwhile
    gets the same job (it used to get 409 for 300 s); the stale heartbeat puts the job back,
    and the next attempt discards the leftovers and completes."""
    job_id = start(runtime, mission_id)
    with unit_of_work(runtime.sessions) as session:
        claimed = queue.claim(session, worker="dead")
        assert claimed is not None and claimed.id == job_id
        frame_id = session.scalar(select(Frame.id).where(Frame.mission_id == mission_id))
        task = LabelTask(mission_id=mission_id, frame_id=frame_id, kind="sparse",
                         status="pending")
        session.add(task)
        session.flush()
        session.execute(insert(PixelQuery), [
            {"task_id": task.id, "row": r, "col": 0, "answered": False} for r in range(40)])
    assert start(runtime, mission_id) == job_id  # asked again: the same job, no refusal
    assert counts(runtime.sessions, mission_id) == ("completing", 1, 40)
    assert run_attempts(runtime) == []  # the dead attempt still holds it
    with unit_of_work(runtime.sessions) as session:
        session.execute(update(Job).where(Job.id == job_id).values(
            heartbeat_at=utcnow() - dt.timedelta(seconds=120)))
    with unit_of_work(runtime.sessions) as session:
        assert lifecycle.requeue_stale(session, stale_after_s=60) == [job_id]
    assert run_attempts(runtime) == [0]
    assert counts(runtime.sessions, mission_id) == ("labelling", FRAMES, FRAMES * ALPHA)
    with runtime.sessions() as session:
        job = session.get(Job, job_id)
        assert job is not None and (job.status, job.attempts) == ("succeeded", 2)
        assert job.result["tasks"] == FRAMES and job.result["queries"] == FRAMES * ALPHA
        assert session.scalar(select(func.count()).select_from(Job)) == 1  # nothing answered


def test_an_attempt_that_lost_its_job_stops_writing(runtime: Runtime, mission_id: int) -> None:
    """The hold is checked inside each write: an attempt whose job was taken over (another
    attempt runs it now) stores nothing more and touches nothing of the other's."""
    job_id = start(runtime, mission_id)
    with unit_of_work(runtime.sessions) as session:
        assert queue.claim(session, worker="old") is not None
        session.execute(update(Job).where(Job.id == job_id).values(worker="new"))
    assert run_job(runtime.settings, job_id, "old", sessions=runtime.sessions) == 2
    deps = after_flight.CompletionDeps(
        sessions=runtime.sessions,
        live_area=runtime.refresh_area,
        model=runtime.model,
        mc_samples=runtime.profile.mc_samples,
        hold=lambda s: (_ for _ in ()).throw(Conflict("taken over")),
        then=lifecycle.labels_done,
    )
    with pytest.raises(Conflict, match="taken over"):
        after_flight.complete_mission(deps=deps, mission_id=mission_id)
    assert counts(runtime.sessions, mission_id) == ("completing", 0, 0)


def test_a_new_mission_waits_for_the_completion(runtime: Runtime, mission_id: int) -> None:
    from service.core.lookup import get_environment
    from service.core.schemas import MissionCreate
    from service.missions.service import create_mission

    with unit_of_work(runtime.sessions) as session:
        session.execute(update(Mission).where(Mission.id == mission_id)
                        .values(status="completing", completed_at=utcnow()))
    with unit_of_work(runtime.sessions) as session:
        mission = session.get(Mission, mission_id)
        assert mission is not None
        env = get_environment(session, mission.environment_id)
        with pytest.raises(Conflict, match="still flying"):
            create_mission(session=session, env=env,
                           spec=MissionCreate(budget_s=100, altitude_m=14.4, camera_px=48))


def test_a_read_only_session_never_blocks_a_writer(engine: Engine, file_settings: Settings) -> None:
    """A long read (training data, a flight's frames) holds no write lock on SQLite, while an
    ordinary unit of work does: a writer with a 0.1 s busy timeout gets through the first
    and is refused by the second."""
    import sqlite3

    from service.core.db import read_only

    sessions = make_sessionmaker(engine)

    def write() -> None:
        other = sqlite3.connect(str(file_settings.data_dir / "ipp.sqlite3"), timeout=0.1,
                                isolation_level=None)
        try:
            other.execute("BEGIN IMMEDIATE")
            other.execute("UPDATE principal SET name = name")
            other.execute("COMMIT")
        finally:
            other.close()

    with read_only(sessions) as session:
        assert session.scalar(select(func.count()).select_from(Mission)) == 0
        write()  # the reader's snapshot is open, yet the writer is not kept waiting
    with sessions() as session:
        session.scalar(select(func.count()).select_from(Mission))
        with pytest.raises(sqlite3.OperationalError, match="locked"):
            write()


def test_the_repeated_queries_are_a_seeded_draw_of_the_missions_share(
    runtime: Runtime, mission_id: int
) -> None:
    """repeat_share 0.5: about half of each task's queries take two answers, the draw is the
    mission's own (repeat_draws, from its seed) and each task counts its repeated queries."""
    with unit_of_work(runtime.sessions) as session:
        session.execute(update(Mission).where(Mission.id == mission_id).values(repeat_share=0.5))
    start(runtime, mission_id)
    assert run_attempts(runtime) == [0]
    with runtime.sessions() as session:
        mission = session.get(Mission, mission_id)
        assert mission is not None
        needed = session.execute(
            select(LabelTask.id, LabelTask.repeat_count, PixelQuery.votes_needed)
            .join(PixelQuery, PixelQuery.task_id == LabelTask.id)
            .where(LabelTask.mission_id == mission_id)
            .order_by(LabelTask.id, PixelQuery.id)
        ).all()
        expected = after_flight.repeat_draws(
            mission, [(0, np.zeros((ALPHA, 2), np.int64)) for _ in range(FRAMES)]
        )
    assert [n for _t, _c, n in needed] == np.where(np.concatenate(expected), 2, 1).tolist()
    per_task: dict[int, tuple[int, int]] = {}
    for task_id, count, n in needed:
        seen = per_task.get(task_id, (count, 0))
        per_task[task_id] = (count, seen[1] + (n == 2))
    assert len(per_task) == FRAMES and all(c == twice for c, twice in per_task.values())
    share = sum(twice for _c, twice in per_task.values()) / (FRAMES * ALPHA)
    assert 0.45 < share < 0.55


def test_asked_again_after_its_tasks_exist_answers_the_finished_completion(
    runtime: Runtime, mission_id: int
) -> None:
    """A vehicle whose 202 was lost asks again after a quick completion: the same completion
    answers, nothing is queued again (it got 409, and the client gave up)."""
    job_id = start(runtime, mission_id)
    assert run_attempts(runtime) == [0]
    assert counts(runtime.sessions, mission_id)[0] == "labelling"
    assert start(runtime, mission_id) == job_id
    assert counts(runtime.sessions, mission_id) == ("labelling", FRAMES, FRAMES * ALPHA)
    with runtime.sessions() as session:
        assert session.scalar(select(func.count()).select_from(Job)) == 1


def test_a_mission_left_completing_without_its_job_is_completed_when_asked_again(
    runtime: Runtime, mission_id: int
) -> None:
    """A database from before completion was a job: a request that died mid-completion left
    the mission 'completing' with no job, and its whole area could fly no mission again."""
    with unit_of_work(runtime.sessions) as session:
        session.execute(update(Mission).where(Mission.id == mission_id)
                        .values(status="completing", completed_at=utcnow()))
    job_id = start(runtime, mission_id)
    assert run_attempts(runtime) == [0]
    assert counts(runtime.sessions, mission_id) == ("labelling", FRAMES, FRAMES * ALPHA)
    with runtime.sessions() as session:
        job = session.get(Job, job_id)
        assert job is not None and (job.kind, job.status) == ("complete", "succeeded")


def completion_result(runtime: Runtime, mission_id: int) -> dict[str, Any]:
    with runtime.sessions() as session:
        job = session.scalar(select(Job).where(Job.mission_id == mission_id,
                                               Job.kind == "complete"))
        assert job is not None and job.status == "succeeded", job and job.error
        return dict(job.result or {})


def fused_afresh(runtime: Runtime, mission_id: int) -> SemanticMap:
    """The area's maps as a process that holds none makes them: every frame fused from empty."""
    with runtime.sessions() as session:
        mission = session.get(Mission, mission_id)
        assert mission is not None
        env = session.get(Environment, mission.environment_id)
        assert env is not None
        version, model = runtime.model(session, env)
    area = new_area_map(env, version)
    fuse_stored_frames(runtime.sessions, env, area, model, runtime.profile.mc_samples)
    return area.map


def live_area(runtime: Runtime, mission_id: int) -> tuple[Environment, AreaMap, nn.Module]:
    """The mission's area, its live maps in ``runtime`` and the model that fuses into them."""
    with runtime.sessions() as session:
        mission = session.get(Mission, mission_id)
        assert mission is not None
        env = session.get(Environment, mission.environment_id)
        assert env is not None
        area = runtime.area(session, env)
        _version, model = runtime.model(session, env)
    return env, area, model


def snapshots(runtime: Runtime, mission_id: int) -> dict[str, MapSnapshot]:
    with runtime.sessions() as session:
        rows = session.scalars(select(MapSnapshot).where(MapSnapshot.mission_id == mission_id))
        return {snap.kind: snap for snap in rows}


@pytest.mark.parametrize("held", [FRAMES, 1])
def test_the_completion_adopts_the_maps_the_flight_left(
    runtime: Runtime, mission_id: int, held: int
) -> None:
    """Ending the flight stores the service's live maps with the job it queues: the job, in
    a process of its own, fuses only the frames they lack (none once every frame is fused)
    instead of running MC inference over the whole mission again, and its maps are the ones a
    fusion from scratch makes. Its own snapshot replaces the flight's."""
    env, area, model = live_area(runtime, mission_id)
    for _ in range(held):  # the live maps hold the mission's first `held` frames
        fuse_next_batch(runtime.sessions, env, area, model, runtime.profile.mc_samples, batch=1)
    flight_map = runtime.flight_map(mission_id)
    assert flight_map is not None and flight_map.kind == "flight_end"
    start(runtime, mission_id, flight_map)
    assert set(snapshots(runtime, mission_id)) == {"flight_end"}
    assert run_attempts(runtime) == [0]
    assert completion_result(runtime, mission_id)["frames_fused"] == FRAMES - held
    assert counts(runtime.sessions, mission_id) == ("labelling", FRAMES, FRAMES * ALPHA)
    stored = snapshots(runtime, mission_id)
    assert set(stored) == {"mission_end"}
    adopted = SemanticMap.from_npz_bytes(stored["mission_end"].data_npz)
    afresh = fused_afresh(runtime, mission_id)
    assert_same_map(AreaMap(0, None, adopted), AreaMap(0, None, afresh))
    # Evidence is fixed-point: float rounding of a batch against one frame is one unit at most.
    assert np.abs(adopted.evidence.astype(np.int64) - afresh.evidence).max() <= 1


def test_no_flight_map_where_the_service_holds_nothing_newer(
    runtime: Runtime, mission_id: int
) -> None:
    """Maps the service never fused (or holds no newer than what is stored) are not stored
    again; the job fuses the whole mission itself, as before."""
    assert runtime.flight_map(mission_id) is None  # no live maps of the area in this process
    with runtime.sessions() as session:
        mission = session.get(Mission, mission_id)
        assert mission is not None
        env = session.get(Environment, mission.environment_id)
        assert env is not None
        runtime.area(session, env)  # held, but nothing fused into it
    assert runtime.flight_map(mission_id) is None
    start(runtime, mission_id)
    assert run_attempts(runtime) == [0]
    assert completion_result(runtime, mission_id)["frames_fused"] == FRAMES
    runtime.refresh_area(env)  # the mission is no longer flying: nothing to store for it
    assert runtime.flight_map(mission_id) is None


def test_a_mission_keeps_one_flight_map_however_often_its_completion_fails(
    runtime: Runtime, mission_id: int
) -> None:
    """A completion that fails for good puts the mission back to flying with the flight's
    maps stored; ending the flight again (more frames fused) replaces them rather than adding
    a second copy, and an abort then leaves the newest one: the area's maps, once."""
    with unit_of_work(runtime.sessions) as session:  # the last frame's image is unreadable
        last = session.scalar(select(func.max(Frame.id)).where(Frame.mission_id == mission_id))
        session.execute(update(Frame).where(Frame.id == last).values(image_png=b"not a png"))
    env, area, model = live_area(runtime, mission_id)
    for _attempt in range(2):  # each end of the flight holds one frame more
        fuse_next_batch(runtime.sessions, env, area, model, runtime.profile.mc_samples, batch=1)
        flight_map = runtime.flight_map(mission_id)
        assert flight_map is not None
        start(runtime, mission_id, flight_map)
        assert run_attempts(runtime) == [1]
        assert counts(runtime.sessions, mission_id) == ("flying", 0, 0)
    with unit_of_work(runtime.sessions) as session:
        mission = session.get(Mission, mission_id, with_for_update=True)
        assert mission is not None
        abort_mission(session, mission, Principal(role="operator", name="op"))
    with runtime.sessions() as session:
        stored = session.execute(
            select(MapSnapshot.kind, MapSnapshot.last_frame_id).where(
                MapSnapshot.mission_id == mission_id
            )
        ).all()
    assert [tuple(row) for row in stored] == [("flight_end", area.last_frame_id)]
