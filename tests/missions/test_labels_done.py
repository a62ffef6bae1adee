"""The last answer of a mission queues its training even while another training of the area
is queued or running: that one's rebuild finishes only its own mission, so without a run of
its own the later mission stayed 'training' for ever (found in review: mission 2 flown and
labelled while mission 1 trains)."""

from __future__ import annotations

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.core import queue
from service.core.models import Environment, Job
from service.missions import lifecycle as mission_lifecycle
from tests.support.seed import new_mission


def _area(session: Session) -> int:
    env = Environment(name="a", width_m=28.8, height_m=28.8, resolution_m=0.15,
                      classes=[{"id": 0, "name": "void"}, {"id": 1, "name": "x"}], void_id=0)
    session.add(env)
    session.flush()
    return env.id


@pytest.mark.parametrize("other", ["queued for mission 1", "running for mission 1",
                                   "running, queued by hand"])
def test_a_mission_labelled_while_another_training_is_active_gets_its_own(
    db_session: Session, other: str
) -> None:
    env_id = _area(db_session)
    first = new_mission(db_session, env_id, index=1, status="training")
    job = queue.enqueue(db_session, kind="train", environment_id=env_id,
                        mission_id=None if "by hand" in other else first.id)
    if "running" in other:
        assert queue.claim(db_session, worker="w") is not None
    second = new_mission(db_session, env_id, index=2, status="labelling")

    queued = mission_lifecycle.labels_done(db_session, second)

    assert second.status == "training"
    assert queued is not None and queued.id != job.id
    assert (queued.kind, queued.mission_id, queued.status) == ("train", second.id, "queued")
    assert mission_lifecycle.labels_done(db_session, second) is None  # exactly once


def test_a_hand_queued_training_not_started_yet_takes_the_labels_and_the_mission(
    db_session: Session,
) -> None:
    # It reads every label when it starts, and its rebuild finishes the newest mission.
    env_id = _area(db_session)
    hand = queue.enqueue(db_session, kind="train", environment_id=env_id, mission_id=None)
    mission = new_mission(db_session, env_id, index=1, status="labelling")

    assert mission_lifecycle.labels_done(db_session, mission) is None
    assert mission.status == "training"
    trains = db_session.scalars(select(Job.id).where(Job.kind == "train")).all()
    assert trains == [hand.id]
