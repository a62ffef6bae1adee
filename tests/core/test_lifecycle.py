"""Every move a mission's status can make, allowed and forbidden, through the one function
that makes them: an allowed move sets the status and records its event, a forbidden one
raises and changes nothing. And every move of a job's status, through the queue's functions
that make them: a forbidden one is refused and leaves the job as it was."""

from __future__ import annotations

import itertools

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.core import queue
from service.core.errors import Conflict
from service.core.lifecycle import (
    JOB_MOVES,
    MISSION_MOVES,
    IllegalTransition,
    JobStatus,
    MissionStatus,
    check_job_move,
    move_mission,
)
from service.core.models import Event, Job, Mission
from tests.support.seed import new_mission, seed_labelled_area

ALLOWED = {
    ("flying", "completing"),
    ("flying", "aborted"),
    ("completing", "labelling"),
    ("completing", "flying"),
    ("labelling", "training"),
    ("training", "done"),
    ("training", "failed"),
}
PAIRS = list(itertools.product(MissionStatus, MissionStatus))


def test_the_table_is_the_lifecycle_written_down() -> None:
    table = {(str(a), str(b)) for a, tos in MISSION_MOVES.items() for b in tos}
    assert table == ALLOWED
    assert set(MISSION_MOVES) == set(MissionStatus)  # every status has its row
    finals = {s for s, tos in MISSION_MOVES.items() if not tos}
    assert finals == {MissionStatus.DONE, MissionStatus.FAILED, MissionStatus.ABORTED}


@pytest.mark.parametrize(("frm", "to"), PAIRS, ids=[f"{a}->{b}" for a, b in PAIRS])
def test_each_move_is_made_or_refused(db_session: Session, frm: MissionStatus,
                                      to: MissionStatus) -> None:
    seeded = seed_labelled_area(db_session, frames=1, queries=5)
    mission = new_mission(db_session, seeded.env_id, index=2, status=frm.value)
    events_before = db_session.scalar(select(Event.id).order_by(Event.id.desc()).limit(1)) or 0

    def new_events() -> list[dict[str, object]]:
        rows = db_session.scalars(select(Event).where(Event.id > events_before)).all()
        return [{"kind": e.kind, **e.data} for e in rows]

    if (frm.value, to.value) in ALLOWED:
        move_mission(db_session, mission, to, error="why" if to is MissionStatus.FAILED else None)
        db_session.flush()
        assert db_session.get(Mission, mission.id).status == to.value  # type: ignore[union-attr]
        assert new_events() == [
            {"kind": "mission.status", "mission_id": mission.id, "status": to.value}
        ]
    else:
        with pytest.raises(IllegalTransition, match=f"from '{frm}' to '{to}'"):
            move_mission(db_session, mission, to)
        assert mission.status == frm.value
        assert new_events() == []


JOB_ALLOWED = {
    ("queued", "running"),
    ("queued", "cancelled"),
    ("running", "succeeded"),
    ("running", "failed"),
    ("running", "cancelled"),
    ("running", "queued"),
}
JOB_PAIRS = list(itertools.product(JobStatus, JobStatus))


def test_the_job_table_is_the_job_lifecycle_written_down() -> None:
    table = {(str(a), str(b)) for a, tos in JOB_MOVES.items() for b in tos}
    assert table == JOB_ALLOWED
    assert set(JOB_MOVES) == set(JobStatus)
    for frm, to in JOB_PAIRS:
        if (frm.value, to.value) in JOB_ALLOWED:
            check_job_move(1, frm, to)
        else:
            with pytest.raises(IllegalTransition, match=f"job 1 cannot go from '{frm}' to '{to}'"):
                check_job_move(1, frm, to)
    with pytest.raises(IllegalTransition) as refused:
        check_job_move(1, JobStatus.QUEUED, JobStatus.SUCCEEDED)
    assert str(refused.value).endswith("(from 'queued': cancelled, running)")  # words, not reprs


def _move_job(session: Session, job: Job, to: JobStatus) -> None:
    """Ask the queue for ``to`` as the service does: a worker claims, finishes or requeues
    the job it runs; an operator cancels (a running job is then finished by its worker)."""
    if to is JobStatus.RUNNING:
        queue.claim(session, worker="w")
    elif to is JobStatus.QUEUED:
        queue.requeue(session, job.id, "w", error="attempt failed")
    elif to is JobStatus.CANCELLED:
        queue.cancel(session, job)
        session.flush()
        if job.cancel_requested:
            queue.finish(session, job.id, "w", status=to, error="cancelled")
    else:
        queue.finish(session, job.id, "w", status=to)


@pytest.mark.parametrize(("frm", "to"), JOB_PAIRS, ids=[f"{a}->{b}" for a, b in JOB_PAIRS])
def test_each_job_move_is_made_or_refused(db_session: Session, frm: JobStatus,
                                          to: JobStatus) -> None:
    seeded = seed_labelled_area(db_session, frames=1, queries=5)
    for other in db_session.scalars(select(Job)).all():  # only this job can be claimed
        other.status = JobStatus.SUCCEEDED
    job = queue.enqueue(db_session, kind="train", environment_id=seeded.env_id)
    job.status, job.worker = frm, ("w" if frm is not JobStatus.QUEUED else None)
    db_session.flush()

    try:
        _move_job(db_session, job, to)
    except Conflict:  # cancelling a finished job: 409 to the operator
        assert (frm.value, to.value) not in JOB_ALLOWED
    db_session.flush()
    db_session.refresh(job)
    if (frm.value, to.value) in JOB_ALLOWED:
        assert job.status == to.value
    else:
        assert job.status == frm.value
