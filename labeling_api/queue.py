"""The labelling queue: leases on tasks, handed out oldest first, one holder at a time.

A task with repeated queries (``repeat_count`` > 0) is leased only to an annotator it has
work for: an open query that takes one answer, or a repeated one they have not answered.
Once they have answered all of those their lease ends (``answers.submit_answers``), and the
task goes back to the queue for the next annotator; the same annotator never answers one
query twice.

A lease is two columns of ``label_task`` (holder, expiry). Every change to them is a
conditional UPDATE whose WHERE clause restates what the caller saw, so two annotators racing
for one task cannot both win: on SQLite the write transaction (``BEGIN IMMEDIATE``)
serialises them; on PostgreSQL the loser's UPDATE waits on the row lock, re-checks the
condition and touches nothing. PostgreSQL also picks candidates with ``FOR UPDATE SKIP
LOCKED`` so concurrent callers walk past each other instead of queueing on one row.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

from sqlalchemy import (
    ColumnElement,
    and_,
    bindparam,
    case,
    exists,
    false,
    func,
    or_,
    select,
    update,
)
from sqlalchemy.orm import Session

from labeling_api.schemas import ClassOut, LeasedTask, QueryOut
from service.core.errors import Conflict, NotFound
from service.core.lifecycle import TaskStatus
from service.core.models import (
    Base,
    Environment,
    Frame,
    LabelTask,
    Mission,
    PixelQuery,
    Principal,
    QueryVote,
    utcnow,
)

# How often a caller tries another candidate after losing a race for one (PostgreSQL only;
# each lost race means someone else got a task, so the queue is still moving).
LEASE_ATTEMPTS = 50


def _is_free(now: dt.datetime) -> ColumnElement[bool]:
    return or_(
        LabelTask.lease_holder_id.is_(None),
        LabelTask.lease_expires_at.is_(None),
        LabelTask.lease_expires_at <= now,
    )


def _is_held_by(principal_id: int, now: dt.datetime) -> ColumnElement[bool]:
    return and_(
        LabelTask.lease_holder_id == principal_id,
        LabelTask.lease_expires_at > now,
        LabelTask.status == TaskStatus.OPEN,
    )


def _open_for(principal_id: int) -> ColumnElement[bool]:
    """The query is open and ``principal_id`` may answer it: one answer is all it takes, or
    it is repeated and they have not answered it."""
    voted = exists().where(
        QueryVote.query_id == PixelQuery.id, QueryVote.principal_id == principal_id
    )
    return and_(PixelQuery.answered == false(), or_(PixelQuery.votes_needed <= 1, ~voted))


def has_work_for(principal_id: int) -> ColumnElement[bool]:
    """The task has something for ``principal_id``: always, unless it repeats queries."""
    work = exists().where(PixelQuery.task_id == LabelTask.id, _open_for(principal_id))
    return or_(LabelTask.repeat_count == 0, work)


def _set_lease(
    session: Session, task_id: int, condition: ColumnElement[bool], values: dict[str, object]
) -> bool:
    result = session.execute(
        update(LabelTask)
        .where(LabelTask.id == task_id, condition)
        .values(**values)
        .execution_options(synchronize_session=False)
    )
    return bool(result.rowcount == 1)  # type: ignore[attr-defined]


def lease_next_task(*, session: Session, annotator: Principal, ttl_s: float) -> LabelTask | None:
    """The task the annotator holds (lease renewed), else the oldest open task nobody holds
    (or whose lease ran out), now leased to them; None when nothing is open. One annotator
    holds one lease: concurrent lease requests of one annotator take turns on their principal
    row's lock (PostgreSQL; SQLite's write transaction serialises them anyway), so each later
    one finds the lease the first one took."""
    if session.get_bind().dialect.name == "postgresql":
        # NO KEY UPDATE: rows that refer to the principal (answers) take KEY SHARE, no wait.
        session.execute(
            select(Principal.id).where(Principal.id == annotator.id).with_for_update(key_share=True)
        )
    now = utcnow()
    expires = now + dt.timedelta(seconds=ttl_s)
    held = session.scalar(
        select(LabelTask.id)
        .where(_is_held_by(annotator.id, now), has_work_for(annotator.id))
        .order_by(LabelTask.created_at, LabelTask.id)
        .limit(1)
    )
    if held is not None and _set_lease(
        session, held, _is_held_by(annotator.id, now), {"lease_expires_at": expires}
    ):
        return session.get(LabelTask, held, populate_existing=True)

    candidates = (
        select(LabelTask.id)
        .where(LabelTask.status == TaskStatus.OPEN, _is_free(now), has_work_for(annotator.id))
        .order_by(LabelTask.created_at, LabelTask.id)
        .limit(1)
    )
    if session.get_bind().dialect.name == "postgresql":
        candidates = candidates.with_for_update(skip_locked=True)
    for _ in range(LEASE_ATTEMPTS):
        task_id = session.scalar(candidates)
        if task_id is None:
            return None
        if _set_lease(
            session,
            task_id,
            and_(LabelTask.status == TaskStatus.OPEN, _is_free(now)),
            {"lease_holder_id": annotator.id, "lease_expires_at": expires},
        ):
            return session.get(LabelTask, task_id, populate_existing=True)
    raise Conflict(f"Lost the race for an open task {LEASE_ATTEMPTS} times in a row; try again.")


def _refusal(task: LabelTask | None, task_id: int, annotator: Principal, now: dt.datetime) -> None:
    """Raise the error that says why ``annotator`` does not hold ``task``."""
    if task is None:
        raise NotFound(f"Label task {task_id} does not exist.")
    if task.status == TaskStatus.DONE:
        raise Conflict(f"Label task {task_id} is done already; it takes no more labels.")
    expires = task.lease_expires_at
    live = expires is not None and expires > now
    if task.lease_holder_id == annotator.id and expires is not None and not live:
        raise Conflict(
            f"Your lease on label task {task_id} expired at {expires.isoformat()}; "
            "lease it again (POST /labeling/tasks/lease)."
        )
    if task.lease_holder_id is not None and task.lease_holder_id != annotator.id and live:
        assert expires is not None
        raise Conflict(
            f"Label task {task_id} is leased to another annotator until {expires.isoformat()}."
        )
    raise Conflict(
        f"You hold no lease on label task {task_id}; lease it first (POST /labeling/tasks/lease)."
    )


@dataclass(frozen=True)
class HeldTask:
    """What a writer needs to know about a task it holds (read by the renewing UPDATE)."""

    id: int
    mission_id: int
    frame_id: int
    kind: str
    lease_expires_at: dt.datetime
    repeat_count: int = 0


_tasks = Base.metadata.tables["label_task"]
# Built once (the hot path of every answers batch): _is_held_by, with parameters.
_RENEW = (
    update(_tasks)
    .where(
        _tasks.c.id == bindparam("task"),
        _tasks.c.lease_holder_id == bindparam("holder"),
        _tasks.c.lease_expires_at > bindparam("now"),
        _tasks.c.status == TaskStatus.OPEN,
    )
    .values(lease_expires_at=bindparam("expires"))
    .returning(_tasks.c.mission_id, _tasks.c.frame_id, _tasks.c.kind, _tasks.c.repeat_count)
)


def hold_lease(*, session: Session, task_id: int, annotator: Principal, ttl_s: float) -> HeldTask:
    """Renew the caller's lease on ``task_id``; 404 for an unknown task, 409 when the caller
    does not hold an unexpired lease on it (or it is done). The UPDATE also takes the task's
    row lock on PostgreSQL, so the writes to one task happen one transaction at a time."""
    now = utcnow()
    expires = now + dt.timedelta(seconds=ttl_s)
    # One statement on the hot path: renew and read back (RETURNING: SQLite >= 3.35, PG).
    row = (
        session.connection()
        .execute(_RENEW, {"task": task_id, "holder": annotator.id, "now": now, "expires": expires})
        .first()
    )
    if row is None:
        _refusal(session.get(LabelTask, task_id), task_id, annotator, now)
        raise AssertionError("unreachable")  # _refusal always raises
    return HeldTask(
        id=task_id,
        mission_id=row.mission_id,
        frame_id=row.frame_id,
        kind=row.kind,
        lease_expires_at=expires,
        repeat_count=row.repeat_count,
    )


def release_task(*, session: Session, task_id: int, annotator: Principal) -> bool:
    """Give the task back to the queue, answers kept. False when the caller held no live
    lease (nothing to do); 409 when someone else holds it, 404 for an unknown task."""
    now = utcnow()
    if _set_lease(
        session,
        task_id,
        _is_held_by(annotator.id, now),
        {"lease_holder_id": None, "lease_expires_at": None},
    ):
        return True
    task = session.get(LabelTask, task_id)
    if task is None:
        raise NotFound(f"Label task {task_id} does not exist.")
    expires = task.lease_expires_at
    if (
        task.status == TaskStatus.OPEN
        and task.lease_holder_id not in (None, annotator.id)
        and expires is not None
        and expires > now
    ):
        raise Conflict(
            f"Label task {task_id} is leased to another annotator until {expires.isoformat()}; "
            "only the holder may release it."
        )
    return False


# The task's counters (labeling_api.counters), kept with the answers: no count of queries.
_TASK_COUNTS = select(_tasks.c.query_count, _tasks.c.answered_count).where(
    _tasks.c.id == bindparam("task")
)


def task_counts(session: Session, task_id: int) -> tuple[int, int]:
    """(queries, answered queries) of the task, from its counters; counted from its queries
    for a task made without a query count (by older code)."""
    counted = session.connection().execute(_TASK_COUNTS, {"task": task_id}).one()
    if counted.query_count is not None:
        return int(counted.query_count), int(counted.answered_count)
    total, answered = session.execute(
        select(
            func.count(PixelQuery.id),
            func.coalesce(func.sum(case((PixelQuery.answered, 1), else_=0)), 0),
        ).where(PixelQuery.task_id == task_id)
    ).one()
    return int(total), int(answered)


def task_view(session: Session, task: LabelTask, *, limit: int | None = None) -> LeasedTask:
    """The leased task as the annotator sees it: its oldest ``limit`` open queries (all
    when None) that the lease holder may answer, classes, image URL."""
    context = session.execute(
        select(Frame.width_px, Frame.height_px, Environment.classes, Environment.void_id)
        .select_from(LabelTask)
        .join(Frame, Frame.id == LabelTask.frame_id)
        .join(Mission, Mission.id == LabelTask.mission_id)
        .join(Environment, Environment.id == Mission.environment_id)
        .where(LabelTask.id == task.id)
    ).one()
    assert task.lease_expires_at is not None
    total, answered = task_counts(session, task.id)
    is_open: ColumnElement[bool] = PixelQuery.answered == false()
    if task.repeat_count and task.lease_holder_id is not None:
        is_open = _open_for(task.lease_holder_id)
    open_queries = session.execute(
        select(PixelQuery.id, PixelQuery.row, PixelQuery.col)
        .where(PixelQuery.task_id == task.id, is_open)
        .order_by(PixelQuery.id)
        .limit(limit)
    ).all()
    return LeasedTask(
        id=task.id,
        mission_id=task.mission_id,
        frame_id=task.frame_id,
        kind=task.kind,
        total=int(total),
        answered=int(answered),
        queries=[QueryOut(id=q.id, row=q.row, col=q.col) for q in open_queries],
        image_url=f"/labeling/tasks/{task.id}/image",
        width_px=context.width_px,
        height_px=context.height_px,
        classes=[ClassOut.model_validate(c) for c in context.classes],
        void_id=context.void_id,
        lease_expires_at=task.lease_expires_at,
    )


def task_image(*, session: Session, task_id: int) -> bytes:
    row = session.execute(
        select(Frame.image_png)
        .join(LabelTask, LabelTask.frame_id == Frame.id)
        .where(LabelTask.id == task_id)
    ).first()
    if row is None:
        raise NotFound(f"Label task {task_id} does not exist.")
    return bytes(row.image_png)
