"""Answers to pixel queries and dense masks: validated, stored in bulk, tasks completed.

``pixel_query`` holds each query's current answer; ``pixel_answer`` gets one row per new or
changed answer (who, what, when), so a re-sent identical answer writes nothing. A batch is
one SELECT of the queries it names, one executemany UPDATE and one executemany INSERT,
whatever its size. Those are Core statements built once: the ORM's bulk-by-primary-key path
costs about three times as much per batch, and the web page and the oracle annotators send
a batch every 20-50 answers.

A repeated query's answers go to :mod:`labeling_api.votes` (one per annotator, the majority
decides). An annotator may change an answer of theirs while the query is open; a closed
repeated query takes no new or changed answer (409). Once the lease holder has answered
everything of the task that is open to them, their lease ends and the task waits in the
queue for the next annotator (``released`` in the outcome).

The annotator who finished a task may still change their own answers in it (the page's
Undo across a task boundary) for as long as its lease would have lasted, while its mission
is labelling: no training has read them yet (the mission's last task moves it on at once).

Re-sending a batch is harmless: a client whose response was lost (a dropped connection, a
restarted server) sends it again, and a batch that holds only what the caller's answers
already are is acknowledged (``recorded`` 0) even when the task is done or the lease has
ended since; anything new in it still needs a live lease.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import bindparam, func, insert, select, update
from sqlalchemy.orm import Session

from labeling_api.counters import (
    Change,
    count_answers,
    count_mask,
    count_task_done,
    write_annotator_counts,
)
from labeling_api.queue import HeldTask, hold_lease, task_counts
from labeling_api.votes import release_when_through, submit_votes
from service.core.errors import Conflict, Unprocessable
from service.core.events import insert_event
from service.core.images import decode_label_png
from service.core.lifecycle import TaskStatus
from service.core.models import (
    Base,
    Frame,
    LabelTask,
    Mission,
    Principal,
    utcnow,
)
from service.missions.lifecycle import labels_done

_queries = Base.metadata.tables["pixel_query"]
_SET_ANSWER = (
    update(_queries)
    .where(_queries.c.id == bindparam("query"))
    .values(
        answered=True,
        class_id=bindparam("class_"),
        answered_by_id=bindparam("by"),
        answered_at=bindparam("at"),
    )
)
_RECORD_ANSWER = insert(Base.metadata.tables["pixel_answer"])
_tasks = Base.metadata.tables["label_task"]
_CURRENT = select(
    _queries.c.id,
    _queries.c.answered,
    _queries.c.class_id,
    _queries.c.answered_by_id,
    _queries.c.votes_needed,
).where(
    _queries.c.task_id == bindparam("task"), _queries.c.id.in_(bindparam("ids", expanding=True))
)
_environments = Base.metadata.tables["environment"]
_missions = Base.metadata.tables["mission"]
_ENVIRONMENT = (
    select(_environments.c.id, _environments.c.classes, _environments.c.void_id)
    .join(_missions, _missions.c.environment_id == _environments.c.id)
    .where(_missions.c.id == bindparam("mission"))
)
_PROGRESS = select(
    func.coalesce(func.sum(_tasks.c.answered_count), 0),
    func.coalesce(func.sum(_tasks.c.query_count), 0),
    func.count(_tasks.c.id),
    func.count(_tasks.c.id).filter(_tasks.c.status == TaskStatus.DONE),
).where(_tasks.c.mission_id == bindparam("mission"))


@dataclass(frozen=True)
class Answer:
    query_id: int
    class_id: int | None  # None: the annotator is unsure


@dataclass(frozen=True)
class AnswerOutcome:
    task_id: int
    total: int
    answered: int
    recorded: int
    done: bool
    lease_expires_at: dt.datetime | None  # None once the task is done (or released)
    released: bool = False  # the caller's part is done; the rest waits for other annotators

    @property
    def open(self) -> int:
        return self.total - self.answered


@dataclass(frozen=True)
class MaskOutcome:
    task_id: int
    width_px: int
    height_px: int


def _environment(session: Session, mission_id: int) -> tuple[int, set[int], int]:
    """(environment id, its class ids, its void id) for the mission."""
    env_id, classes, void_id = (
        session.connection().execute(_ENVIRONMENT, {"mission": mission_id}).one()
    )
    return env_id, {int(c["id"]) for c in classes}, void_id


def _lock_mission(session: Session, mission_id: int) -> None:
    """Take the mission's row lock (FOR NO KEY UPDATE, as ``labels_done`` takes it),
    before the transaction's first ``annotator_count`` write (they come last, in one order:
    ``write_annotator_counts``). NO KEY UPDATE does not conflict with the KEY SHARE locks that
    rows referring to the mission take (the task and answers written before it); FOR UPDATE
    would wait for them, and two annotators finishing tasks together then deadlock. (SQLite
    ignores it; its write transaction serialises.)"""
    session.execute(
        select(Mission.id).where(Mission.id == mission_id).with_for_update(key_share=True)
    )


def _complete(session: Session, task: HeldTask, **values: Any) -> None:
    """Mark the task done and, in the same transaction, let the mission move on to training
    once it was its last open task (``labels_done`` queues that run exactly once)."""
    _lock_mission(session, task.mission_id)
    session.execute(
        update(LabelTask)
        .where(LabelTask.id == task.id)
        .values(
            status=TaskStatus.DONE,
            completed_at=utcnow(),
            lease_holder_id=None,
            lease_expires_at=None,
            **values,
        )
        .execution_options(synchronize_session=False)
    )
    mission = session.get(Mission, task.mission_id)
    assert mission is not None
    labels_done(session, mission)


def record_progress(session: Session, env_id: int, mission_id: int) -> None:
    """``labeling.progress`` of the mission, from the task counters (one row per task)."""
    answered, total, tasks, done = (
        session.connection().execute(_PROGRESS, {"mission": mission_id}).one()
    )
    insert_event(
        session,
        kind="labeling.progress",
        environment_id=env_id,
        mission_id=mission_id,
        answered=int(answered),
        total=int(total),
        tasks=int(tasks),
        tasks_done=int(done),
    )


_votes = Base.metadata.tables["query_vote"]
_TASK_STATUS = select(_tasks.c.status).where(_tasks.c.id == bindparam("task"))


def _already_answered(
    session: Session, task_id: int, annotator: Principal, latest: dict[int, int | None]
) -> AnswerOutcome | None:
    """The outcome of a re-sent batch: every answer in it is what the caller's answer to
    that query of ``task_id`` already is (a repeated query's by their vote). None when
    anything in it is new or changed, or a query is not the task's."""
    if not latest:
        return None
    connection = session.connection()
    rows = connection.execute(_CURRENT, {"task": task_id, "ids": list(latest)}).all()
    if len(rows) != len(latest):
        return None
    repeated = [r.id for r in rows if r.votes_needed > 1]
    votes = dict(
        connection.execute(
            select(_votes.c.query_id, _votes.c.class_id).where(
                _votes.c.principal_id == annotator.id, _votes.c.query_id.in_(repeated)
            )
        ).all()
        if repeated
        else []
    )
    for r in rows:
        if r.votes_needed > 1:
            same = r.id in votes and votes[r.id] == latest[r.id]
        else:
            same = r.answered and r.answered_by_id == annotator.id and r.class_id == latest[r.id]
        if not same:
            return None
    total, answered = task_counts(session, task_id)
    status = connection.execute(_TASK_STATUS, {"task": task_id}).scalar_one()
    return AnswerOutcome(
        task_id=task_id,
        total=total,
        answered=answered,
        recorded=0,
        done=status == TaskStatus.DONE,
        lease_expires_at=None,
    )


def hold_for_correction(
    session: Session,
    task_id: int,
    annotator: Principal,
    latest: dict[int, int | None],
    window_s: float,
) -> HeldTask | None:
    """A done sparse task whose answers in ``latest`` the caller may still change: all theirs
    (single-vote queries), done within ``window_s``, its mission still labelling. None when
    the task is not done (the lease refusal stands); 409 naming why when it is done but the
    change comes too late."""
    task = session.scalars(
        select(LabelTask).where(LabelTask.id == task_id).with_for_update()
    ).one_or_none()
    if task is None or task.status != TaskStatus.DONE or task.kind != "sparse" or not latest:
        return None
    _lock_mission(session, task.mission_id)
    mission = session.get(Mission, task.mission_id)
    assert mission is not None
    rows = session.connection().execute(_CURRENT, {"task": task_id, "ids": list(latest)}).all()
    theirs = len(rows) == len(latest) and all(
        r.votes_needed <= 1 and r.answered and r.answered_by_id == annotator.id for r in rows
    )
    done_at = task.completed_at
    since = (utcnow() - _aware(done_at)).total_seconds() if done_at else window_s + 1
    why = None
    if not theirs:
        why = "only your own answers to its single-vote queries can be changed"
    elif mission.status != "labelling":
        why = f"its mission {mission.id} is {mission.status} (its labels are being used)"
    elif since > window_s:
        why = f"it was done {since:.0f} s ago; answers can be changed for {window_s:.0f} s"
    if why is not None:
        raise Conflict(f"Label task {task_id} is done and its answers can't be changed: {why}.")
    return HeldTask(
        id=task.id,
        mission_id=task.mission_id,
        frame_id=task.frame_id,
        kind=task.kind,
        lease_expires_at=utcnow(),
        repeat_count=task.repeat_count,
    )


def _aware(at: dt.datetime) -> dt.datetime:
    """SQLite hands back naive datetimes (stored as UTC)."""
    return at if at.tzinfo is not None else at.replace(tzinfo=dt.UTC)


def submit_answers(
    *,
    session: Session,
    task_id: int,
    annotator: Principal,
    answers: Iterable[Answer],
    ttl_s: float,
) -> AnswerOutcome:
    """Record answers to the queries of a sparse task the caller holds (the lease renewed).
    A query named twice in one batch takes its last answer. When no query is left open, the
    task is done. 404 unknown task; 409 no live lease (unless the batch is one the server
    has already, or a change to a task the caller just finished: see the module); 422 dense
    task, a class id that is not a real class of the area, or a query id not the task's."""
    latest = {a.query_id: a.class_id for a in answers}
    correcting = False  # a done task's answers, changed by the one who gave them
    try:
        task = hold_lease(session=session, task_id=task_id, annotator=annotator, ttl_s=ttl_s)
    except Conflict:
        resent = _already_answered(session, task_id, annotator, latest)
        if resent is not None:
            return resent
        held = hold_for_correction(session, task_id, annotator, latest, window_s=ttl_s)
        if held is None:
            raise
        task, correcting = held, True
    if task.kind != "sparse":
        raise Unprocessable(
            f"Label task {task_id} is {task.kind!r}: send its mask "
            f"(PUT /labeling/tasks/{task_id}/mask), not pixel answers."
        )
    env_id, class_ids, void_id = _environment(session, task.mission_id)
    answerable = class_ids - {void_id}
    bad = sorted({c for c in latest.values() if c is not None and c not in answerable})
    if bad:
        raise Unprocessable(
            f"class_id {bad[0]} is not an answer in environment {env_id}: answers are the "
            f"class ids {sorted(answerable)} (void {void_id} is not one), or null for unsure."
        )

    connection = session.connection()
    current = connection.execute(_CURRENT, {"task": task_id, "ids": list(latest)}).all()
    unknown = sorted(set(latest) - {row.id for row in current})
    if unknown:
        shown = ", ".join(str(q) for q in unknown[:10]) + (" ..." if len(unknown) > 10 else "")
        raise Unprocessable(f"query_id {shown} is not a query of label task {task_id}.")

    repeated = [r for r in current if r.votes_needed > 1]
    # Votes first: a refused one (409) leaves the batch unwritten.
    now = utcnow()  # one time per batch: the annotators' pace is read from batch times
    voted = submit_votes(
        session, task=task, annotator=annotator, rows=repeated, latest=latest, now=now
    )
    single = [r for r in current if r.votes_needed <= 1] if repeated else current
    changed_rows = [r for r in single if not r.answered or r.class_id != latest[r.id]]
    changed = [row.id for row in changed_rows]
    if changed:
        connection.execute(
            _SET_ANSWER,
            [{"query": q, "class_": latest[q], "by": annotator.id, "at": now} for q in changed],
        )
        connection.execute(
            _RECORD_ANSWER,
            [
                {
                    "query_id": q,
                    "class_id": latest[q],
                    "principal_id": annotator.id,
                    "answered_at": now,
                }
                for q in changed
            ],
        )
        # The progress counters, in the same transaction (labeling_api.counters).
        count_answers(
            session,
            task_id=task_id,
            mission_id=task.mission_id,
            annotator_id=annotator.id,
            changes=[
                Change(r.answered, r.class_id, r.answered_by_id, latest[r.id]) for r in changed_rows
            ],
        )
    total, answered = task_counts(session, task_id)
    done = answered == total and total > 0
    released = False
    if done and not correcting:
        _complete(session, task)
        count_task_done(session, task_id=task_id, mission_id=task.mission_id)  # progress
    elif task.repeat_count:
        released = release_when_through(session, task, annotator)
    write_annotator_counts(session)  # last, in one order (see there)
    if changed or voted or done:
        record_progress(session, env_id, task.mission_id)
    return AnswerOutcome(
        task_id=task_id,
        total=total,
        answered=answered,
        recorded=len(changed) + voted,
        done=done,
        lease_expires_at=None if done or released else task.lease_expires_at,
        released=released,
    )


def submit_mask(
    *, session: Session, task_id: int, annotator: Principal, png: bytes, ttl_s: float
) -> MaskOutcome:
    """Store the dense mask (a single-channel PNG of class ids, the frame's size) of a dense
    task the caller holds; the task is done. Void is allowed in the mask: it marks pixels
    left unlabelled, which training masks out. 404/409 as for answers; 422 for a sparse
    task, an unreadable PNG, the wrong size or class ids the area does not have."""
    task = hold_lease(session=session, task_id=task_id, annotator=annotator, ttl_s=ttl_s)
    if task.kind != "dense":
        raise Unprocessable(
            f"Label task {task_id} is {task.kind!r}: answer its pixel queries "
            f"(POST /labeling/tasks/{task_id}/answers), not a mask."
        )
    width_px, height_px = session.execute(
        select(Frame.width_px, Frame.height_px).where(Frame.id == task.frame_id)
    ).one()
    mask = decode_label_png(
        png, "mask", max_pixels=width_px * height_px, size=(width_px, height_px)
    )
    height, width = mask.shape
    if (height, width) != (height_px, width_px):
        raise Unprocessable(
            f"mask is {width}x{height} px but frame {task.frame_id} of label task {task_id} "
            f"is {width_px}x{height_px} px."
        )
    env_id, class_ids, _void = _environment(session, task.mission_id)
    unknown = sorted(set(np.unique(mask).tolist()) - class_ids)
    if unknown:
        raise Unprocessable(
            f"mask holds class ids {unknown} that environment {env_id} does not have "
            f"(its ids are {sorted(class_ids)})."
        )
    _complete(session, task, mask_png=png, mask_by_id=annotator.id)
    count_mask(session, mission_id=task.mission_id, annotator_id=annotator.id)  # progress
    write_annotator_counts(session)
    record_progress(session, env_id, task.mission_id)
    return MaskOutcome(task_id=task_id, width_px=width_px, height_px=height_px)
