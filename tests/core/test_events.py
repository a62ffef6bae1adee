"""The event table: an event is written in its change's transaction (rolled back with it),
read in id order per area, and a reader never passes a gap in the ids that may still fill
(PostgreSQL can commit id 11 before id 10). Both backends."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import Engine, delete, insert, select
from sqlalchemy.orm import Session, sessionmaker

from service.core import queue
from service.core.events import (
    GAP_GRACE_S,
    KINDS,
    event_json,
    events_after,
    last_event_id,
    record_event,
)
from service.core.models import Environment, Event, utcnow


def area(session: Session, name: str) -> int:
    env = Environment(name=name, width_m=10.0, height_m=10.0, resolution_m=1.0,
                      classes=[{"id": 0, "name": "void", "color": [0, 0, 0]}])
    session.add(env)
    session.flush()
    return env.id


def test_an_event_commits_and_rolls_back_with_its_change(
    db_sessions: sessionmaker[Session],
) -> None:
    with db_sessions() as session:
        env_id = area(session, "a")
        session.commit()
    with db_sessions() as session:
        queue.enqueue(session, kind="train", environment_id=env_id)
        session.rollback()
    with db_sessions() as session:
        assert session.scalars(select(Event)).all() == []
        job = queue.enqueue(session, kind="train", environment_id=env_id, mission_id=None)
        session.commit()
    with db_sessions() as session:
        (event,) = session.scalars(select(Event)).all()
        assert (event.kind, event.environment_id) == ("job.queued", env_id)
        assert event.data == {"job_id": job.id, "job_kind": "train", "mission_id": None}
        body = event_json(event)
        assert body["id"] == event.id and body["kind"] == "job.queued"
        assert dt.datetime.fromisoformat(body["created_at"]).tzinfo is not None


def test_unknown_kinds_are_refused(db_session: Session) -> None:
    with pytest.raises(ValueError, match="unknown event kind 'frame.eaten'"):
        record_event(db_session, kind="frame.eaten", environment_id=None)
    assert len(KINDS) == len(set(KINDS))


def test_pages_per_area_in_id_order_with_a_cursor(db_sessions: sessionmaker[Session]) -> None:
    with db_sessions() as session:
        a, b = area(session, "a"), area(session, "b")
        session.commit()
    for i in range(7):
        with db_sessions() as session:
            record_event(session, kind="job.epoch", environment_id=a if i % 2 else b,
                         job_id=1, epoch=i, epochs=7, val_miou=0.5)
            session.commit()
    with db_sessions() as session:
        # Reading GAP_GRACE_S later: PostgreSQL's sequence carries ids other tests rolled back.
        later = utcnow() + dt.timedelta(seconds=GAP_GRACE_S)
        everything = events_after(session, 0, None, 100, now=later)
        ids = [e.id for e in everything.events]
        assert len(ids) == 7 and ids == sorted(ids) and everything.last_id == ids[-1]
        of_a = events_after(session, 0, a, 100, now=later)
        assert [e.data["epoch"] for e in of_a.events] == [1, 3, 5]
        assert of_a.last_id == ids[-1]  # scanned past b's last one: resume from there
        first = events_after(session, 0, a, 2, now=later)
        assert [e.data["epoch"] for e in first.events] == [1, 3]
        rest = events_after(session, first.last_id, a, 2)
        assert [e.data["epoch"] for e in rest.events] == [5]
        assert events_after(session, ids[-1], None, 10).events == []
        assert last_event_id(session) == ids[-1]


def test_a_reader_waits_at_a_fresh_gap_and_passes_an_old_one(db_session: Session) -> None:
    """The grace rule (on PostgreSQL it is the fallback while another writer is in flight;
    the test below has the real thing)."""
    if db_session.get_bind().dialect.name == "postgresql":
        pytest.skip("PostgreSQL passes a gap no writer holds: see the in-flight test")
    env_id = area(db_session, "a")
    now = utcnow()
    # Ids 1 and 3 visible, 2 not (yet): another transaction may still commit it.
    for id_ in (1, 3):
        db_session.add(Event(id=id_, environment_id=env_id, kind="job.epoch",
                             created_at=now, data={"epoch": id_}))
    db_session.flush()
    page = events_after(db_session, 0, None, 10, now=now)
    assert [e.id for e in page.events] == [1] and page.last_id == 1
    assert [e.id for e in events_after(db_session, 1, env_id, 10, now=now).events] == []
    # Once the row after the gap is GAP_GRACE_S old, the gap is a rolled-back transaction's.
    later = now + dt.timedelta(seconds=GAP_GRACE_S + 0.1)
    assert [e.id for e in events_after(db_session, 1, None, 10, now=later).events] == [3]
    # When id 2 does commit in time, it is delivered in order.
    db_session.add(Event(id=2, environment_id=env_id, kind="job.epoch", created_at=now,
                         data={"epoch": 2}))
    db_session.flush()
    assert [e.id for e in events_after(db_session, 1, None, 10, now=now).events] == [2, 3]


def test_postgres_never_passes_an_id_still_in_flight_and_passes_a_rolled_back_one(
    db_engine: Engine,
) -> None:
    """Two writers on PostgreSQL: the one that took the lower id commits last. A reader stops
    before that id while it is in flight, then gets both in order; a rolled-back id is passed
    at once (no writer holds the table). Its rows are committed, and deleted at the end."""
    if db_engine.dialect.name != "postgresql":
        pytest.skip("SQLite has one writer: its ids commit in order")
    engine = db_engine
    insert_one = insert(Event).returning(Event.id)
    row = {"environment_id": None, "kind": "job.epoch", "data": {}}
    try:
        def read(after: int) -> list[int]:
            with Session(engine) as session:
                return [e.id for e in events_after(session, after, None, 10).events]

        with engine.connect() as slow, engine.connect() as fast:
            slow.begin()
            low = slow.execute(insert_one, {**row, "created_at": utcnow()}).scalar_one()
            with fast.begin():
                high = fast.execute(insert_one, {**row, "created_at": utcnow()}).scalar_one()
            assert high > low
            assert read(low - 1) == []  # id `low` may still commit: wait at the gap
            slow.commit()
            assert read(low - 1) == [low, high]
            slow.begin()
            gone = slow.execute(insert_one, {**row, "created_at": utcnow()}).scalar_one()
            slow.rollback()
            with fast.begin():
                last = fast.execute(insert_one, {**row, "created_at": utcnow()}).scalar_one()
            assert last > gone
            assert read(high) == [last]  # `gone` was rolled back: passed at once
    finally:
        with engine.begin() as conn:
            conn.execute(delete(Event).where(Event.environment_id.is_(None)))


def test_the_queue_tells_each_job_transition(
    db_session: Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("IPP_JOB_MAX_ATTEMPTS", "2")
    env_id = area(db_session, "a")
    stale = queue.enqueue(db_session, kind="train", environment_id=env_id)
    for attempt in (1, 2):
        claimed = queue.claim(db_session, worker=f"w{attempt}")
        assert claimed is not None
        claimed.heartbeat_at = claimed.heartbeat_at - dt.timedelta(seconds=120)
        db_session.flush()
        queue.requeue_stale(db_session, stale_after_s=60)
    waiting = queue.enqueue(db_session, kind="rebuild_maps", environment_id=env_id)
    queue.cancel(db_session, waiting)
    done = queue.enqueue(db_session, kind="pretrain", environment_id=env_id)
    assert queue.claim(db_session, worker="w3") is not None
    assert queue.finish(db_session, done.id, "w3", status="succeeded", result={})
    assert not queue.finish(db_session, done.id, "w3", status="failed")  # not held: no event
    db_session.flush()
    later = utcnow() + dt.timedelta(seconds=GAP_GRACE_S)
    told = [(e.kind, e.data.get("job_id"), e.data.get("attempt"), e.data.get("retry"))
            for e in events_after(db_session, 0, env_id, 100, now=later).events]
    s, w, d = stale.id, waiting.id, done.id
    assert told == [
        ("job.queued", s, None, None), ("job.started", s, 1, None), ("job.queued", s, None, True),
        ("job.started", s, 2, None), ("job.failed", s, None, None),
        ("job.queued", w, None, None), ("job.cancelled", w, None, None),
        ("job.queued", d, None, None), ("job.started", d, 1, None), ("job.finished", d, None, None),
    ]
