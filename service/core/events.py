"""Live events: rows of the ``event`` table, written in the transaction of the change they
report (an event exists exactly when its change was committed) and read in id order by
``GET /events`` and ``ipp watch``.

Kinds (dotted, stable) and their data (ids included, so a client can fetch more):

    frame.stored       mission_id, frame_id, seq, frame_kind (waypoint | in_between)
    frame.fused        mission_id, frame_ids, map_version (the model version id, or None)
    waypoint.planned   mission_id, pose {x, y, z}, eta_s, budget_left_s  | mission_id, done
    mission.status     mission_id, status
    tasks.created      mission_id, tasks, queries
    labeling.progress  mission_id, answered, total, tasks, tasks_done
    job.queued         job_id, job_kind (+ mission_id, attempt on a retry)
    job.started        job_id, job_kind, attempt
    job.epoch          job_id, epoch, epochs, val_miou
    job.finished       job_id, job_kind          (succeeded)
    job.failed         job_id, job_kind, error
    job.cancelled      job_id, job_kind, error
    model.promoted     model_version_id, version, val_miou
    maps.rebuilt       job_id, model_version_id
    maps.superseded    job_id, model_version_id, current_model_version_id (nothing stored)
    model.activated    model_version_id, version, previous_model_version_id, reason, job_id

Ids come from the table's autoincrement key. On SQLite writers are serialised, so ids become
visible in order. On PostgreSQL a transaction that took id 10 may commit after the one that
took id 11; a reader therefore passes a gap in the ids only when it is final: no other
transaction holds a write lock on the table (so each missing id was rolled back), or the
row after the gap is ``GAP_GRACE_S`` old. A client resuming from the last id it saw loses
nothing.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Any

from sqlalchemy import insert, select, text
from sqlalchemy.orm import Session

from service.core.models import Base, Event, Job, Mission, utcnow

KINDS = (
    "frame.stored",
    "frame.fused",
    "waypoint.planned",
    "mission.status",
    "tasks.created",
    "labeling.progress",
    "job.queued",
    "job.started",
    "job.epoch",
    "job.finished",
    "job.failed",
    "job.cancelled",
    "model.promoted",
    "maps.rebuilt",
    "maps.superseded",
    "model.activated",
)
# A job's final status and the event that reports it.
JOB_FINAL = {"succeeded": "job.finished", "failed": "job.failed", "cancelled": "job.cancelled"}
GAP_GRACE_S = 3.0
# Rows read per query while scanning for a filtered page.
SCAN_ROWS = 500


def record_event(session: Session, *, kind: str, environment_id: int | None, **data: Any) -> None:
    """Add an event to the caller's transaction (no flush, no commit of its own)."""
    if kind not in KINDS:
        raise ValueError(f"unknown event kind {kind!r}; the kinds are {', '.join(KINDS)}")
    session.add(Event(environment_id=environment_id, kind=kind, created_at=utcnow(), data=data))


_INSERT_EVENT = insert(Base.metadata.tables["event"])


def insert_event(session: Session, *, kind: str, environment_id: int | None, **data: Any) -> None:
    """:func:`record_event` as one Core INSERT, run now rather than at the flush: for the hot
    paths (an answers batch), where building and flushing an ORM object costs more than the
    row. Events added before it are flushed first, so ids keep the order they were recorded."""
    if kind not in KINDS:
        raise ValueError(f"unknown event kind {kind!r}; the kinds are {', '.join(KINDS)}")
    if session.new:
        session.flush()
    session.connection().execute(
        _INSERT_EVENT,
        {"environment_id": environment_id, "kind": kind, "created_at": utcnow(), "data": data},
    )


def record_mission_status(session: Session, mission: Mission) -> None:
    """``mission.status`` with the mission's current status."""
    record_event(
        session,
        kind="mission.status",
        environment_id=mission.environment_id,
        mission_id=mission.id,
        status=mission.status,
    )


def waypoints_done_recorded(session: Session, mission: Mission) -> bool:
    """Whether the mission's ``waypoint.planned`` ``done`` was recorded already (a vehicle
    asking again after the end gets the same answer, not another event)."""
    newest = session.scalar(
        select(Event)
        .where(Event.environment_id == mission.environment_id, Event.kind == "waypoint.planned")
        .order_by(Event.id.desc())
        .limit(1)
    )
    return (
        newest is not None
        and newest.data.get("mission_id") == mission.id
        and bool(newest.data.get("done"))
    )


def record_job(session: Session, kind: str, job: Job, **data: Any) -> None:
    """A ``job.*`` event of ``job`` (its id and kind are added)."""
    record_event(
        session,
        kind=kind,
        environment_id=job.environment_id,
        job_id=job.id,
        job_kind=job.kind,
        **data,
    )


def record_job_by_id(session: Session, kind: str, job_id: int, **data: Any) -> None:
    """As :func:`record_job` for a job updated by a statement (its row is read here)."""
    row = session.execute(select(Job.environment_id, Job.kind).where(Job.id == job_id)).one()
    record_event(
        session,
        kind=kind,
        environment_id=row.environment_id,
        job_id=job_id,
        job_kind=row.kind,
        **data,
    )


def event_json(event: Event) -> dict[str, Any]:
    """What a client gets for one event (the SSE data line, the JSON page's items)."""
    return {
        "id": event.id,
        "kind": event.kind,
        "environment_id": event.environment_id,
        "created_at": event.created_at.isoformat(),
        "data": event.data,
    }


@dataclass(frozen=True)
class EventPage:
    """Events after a cursor, and the cursor to go on from: ``last_id`` is the last id
    scanned (at least the last event's id; with a filter, rows of other areas count too)."""

    events: list[Event]
    last_id: int


def last_event_id(session: Session) -> int:
    """The newest event's id (0 when there is none)."""
    return int(session.scalar(select(Event.id).order_by(Event.id.desc()).limit(1)) or 0)


def _settled_up_to(session: Session) -> int | None:
    """An id up to which every missing id is final (rolled back), or None when unknown.

    PostgreSQL: when no other transaction holds a write lock on the table (one that inserted
    an event holds it until it ends), every id allocated so far is committed or gone, so the
    gaps below the newest visible id are final. SQLite has one writer and reuses a rolled-back
    rowid, so its ids have no gaps: the answer is None there (the grace rule never bites)."""
    if session.get_bind().dialect.name != "postgresql":
        return None
    quiet, newest = session.execute(
        text(
            "SELECT NOT EXISTS (SELECT 1 FROM pg_locks WHERE locktype = 'relation' "
            "AND relation = 'event'::regclass AND mode = 'RowExclusiveLock' "
            "AND pid <> pg_backend_pid()), (SELECT max(id) FROM event)"
        )
    ).one()
    return int(newest or 0) if quiet else None


def events_after(
    session: Session,
    after_id: int,
    environment_id: int | None = None,
    limit: int = 100,
    *,
    now: dt.datetime | None = None,
) -> EventPage:
    """Up to ``limit`` events with an id above ``after_id`` (of one area, if given), in id
    order, stopping before a gap in the ids that may still fill (see the module docstring)."""
    now = now or utcnow()
    settled = _settled_up_to(session)  # asked before the rows are read (see its docstring)
    cursor, found = after_id, list[Event]()
    while len(found) < limit:
        rows = session.scalars(
            select(Event).where(Event.id > cursor).order_by(Event.id).limit(SCAN_ROWS)
        ).all()
        stopped = False
        for row in rows:
            gap = row.id != cursor + 1
            final = settled is not None and row.id - 1 <= settled
            if gap and not final and (now - row.created_at).total_seconds() < GAP_GRACE_S:
                stopped = True  # a transaction with a lower id may not have committed yet
                break
            cursor = row.id
            if environment_id is None or row.environment_id == environment_id:
                found.append(row)
                if len(found) == limit:
                    break
        if stopped or len(rows) < SCAN_ROWS:
            break
    return EventPage(found, cursor)
