"""Answers to pixel queries and dense masks: validated, stored in bulk, tasks completed.

``pixel_query`` holds each query's current answer; ``pixel_answer`` gets one row per new or
changed answer (who, what, when), so a re-sent identical answer writes nothing. A batch is
one SELECT of the queries it names, one executemany UPDATE and one executemany INSERT,
whatever its size. Those are Core statements built once: the ORM's bulk-by-primary-key path
costs about three times as much per batch, and the web page and the oracle annotators send
a batch every 20-50 answers.

A repeated query (``votes_needed`` >= 2) keeps one answer per annotator in ``query_vote``.
Two agreeing answers close it with that answer; two that disagree ask for a third, and three
close it with the majority, or with none (unsure) on a three-way tie. The closed query's
``class_id`` is that majority, which is what training and the export read. Its majority is
worked out per batch with two grouped SELECTs over the batch's queries, never query by
query. An annotator may change an answer of theirs while the query is open; a closed
repeated query takes no new or changed answer (409). Once the lease holder has answered
everything of the task that is open to them, their lease ends and the task waits in the
queue for the next annotator (``released`` in the outcome).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import bindparam, case, func, insert, select, update
from sqlalchemy.orm import Session

from labeling_api.counters import (
    Change,
    count_answers,
    count_mask,
    count_task_done,
    count_votes,
)
from labeling_api.queue import HeldTask, has_work_for, hold_lease
from service.core.errors import Conflict, Unprocessable
from service.core.events import record_event
from service.core.images import decode_label_png
from service.core.models import (
    Base,
    Environment,
    Frame,
    LabelTask,
    Mission,
    PixelQuery,
    Principal,
    utcnow,
)
from service.core.queue import mission_labels_done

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
_votes = Base.metadata.tables["query_vote"]
_ADD_VOTE = insert(_votes)
_CHANGE_VOTE = (
    update(_votes)
    .where(_votes.c.query_id == bindparam("query"), _votes.c.principal_id == bindparam("by"))
    .values(class_id=bindparam("class_"), answered_at=bindparam("at"))
)
_SET_OUTCOME = (
    update(_queries)
    .where(_queries.c.id == bindparam("query"))
    .values(
        answered=bindparam("closed"),
        class_id=bindparam("class_"),
        votes_needed=bindparam("needed"),
        answered_by_id=None,
        answered_at=bindparam("at"),
    )
)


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
    env_id, classes, void_id = session.execute(
        select(Environment.id, Environment.classes, Environment.void_id)
        .join(Mission, Mission.environment_id == Environment.id)
        .where(Mission.id == mission_id)
    ).one()
    return env_id, {int(c["id"]) for c in classes}, void_id


def _complete(session: Session, task: HeldTask, **values: Any) -> None:
    """Mark the task done and, in the same transaction, let the mission move on to training
    once it was its last open task (``mission_labels_done`` queues that run exactly once)."""
    # The mission's lock (FOR NO KEY UPDATE, as ``mission_labels_done`` takes it) comes
    # first: on PostgreSQL every row written above that refers to the mission (the task, the
    # answer counters) holds a KEY SHARE lock on it, which FOR UPDATE would wait for — two
    # annotators finishing tasks together then deadlock. NO KEY UPDATE does not conflict with
    # KEY SHARE, so they queue instead. (SQLite ignores it; its write transaction serialises.)
    session.execute(
        select(Mission.id).where(Mission.id == task.mission_id).with_for_update(key_share=True)
    )
    session.execute(
        update(LabelTask)
        .where(LabelTask.id == task.id)
        .values(
            status="done",
            completed_at=utcnow(),
            lease_holder_id=None,
            lease_expires_at=None,
            **values,
        )
        .execution_options(synchronize_session=False)
    )
    mission = session.get(Mission, task.mission_id)
    assert mission is not None
    mission_labels_done(session, mission)


def record_progress(session: Session, env_id: int, mission_id: int) -> None:
    """``labeling.progress`` of the mission, from the task counters (one row per task)."""
    answered, total, tasks, done = session.execute(
        select(
            func.coalesce(func.sum(LabelTask.answered_count), 0),
            func.coalesce(func.sum(LabelTask.query_count), 0),
            func.count(LabelTask.id),
            func.count(LabelTask.id).filter(LabelTask.status == "done"),
        ).where(LabelTask.mission_id == mission_id)
    ).one()
    record_event(
        session,
        kind="labeling.progress",
        environment_id=env_id,
        mission_id=mission_id,
        answered=int(answered),
        total=int(total),
        tasks=int(tasks),
        tasks_done=int(done),
    )


def _counts(session: Session, task_id: int) -> tuple[int, int]:
    total, answered = session.execute(
        select(
            func.count(PixelQuery.id),
            func.coalesce(func.sum(case((PixelQuery.answered, 1), else_=0)), 0),
        ).where(PixelQuery.task_id == task_id)
    ).one()
    return int(total), int(answered)


@dataclass(frozen=True)
class _Outcome:
    """A repeated query after a batch: closed or not, its majority, the answers it needs."""

    closed: bool
    class_id: int | None
    needed: int


def majority_outcomes(session: Session, query_ids: list[int]) -> dict[int, _Outcome]:
    """Each repeated query's state from its answers: two agreeing (or the two of three that
    agree) close it with that answer; two disagreeing ask for a third; three without a
    majority close it with none. Two grouped SELECTs for the whole batch."""
    if not query_ids:
        return {}
    given: dict[int, int] = dict(
        session.execute(
            select(_votes.c.query_id, func.count())
            .where(_votes.c.query_id.in_(query_ids))
            .group_by(_votes.c.query_id)
        ).all()
    )
    # At most one answer can have two of at most three votes; NULL (unsure) groups as one.
    majority: dict[int, int | None] = dict(
        session.execute(
            select(_votes.c.query_id, _votes.c.class_id)
            .where(_votes.c.query_id.in_(query_ids))
            .group_by(_votes.c.query_id, _votes.c.class_id)
            .having(func.count() >= 2)
        ).all()
    )
    outcomes = {}
    for q in query_ids:
        n = int(given.get(q, 0))
        if q in majority:
            outcomes[q] = _Outcome(True, majority[q], max(n, 2))
        else:
            outcomes[q] = _Outcome(n >= 3, None, 3 if n >= 2 else 2)
    return outcomes


def _submit_votes(
    session: Session,
    *,
    task: HeldTask,
    annotator: Principal,
    rows: list[Any],
    latest: dict[int, int | None],
    now: dt.datetime,
) -> int:
    """Record the caller's answers to repeated queries (``rows``: their current state);
    returns how many were new or changed. 409 for one that is closed already."""
    if not rows:
        return 0
    ids = [r.id for r in rows]
    mine = dict(
        session.execute(
            select(_votes.c.query_id, _votes.c.class_id).where(
                _votes.c.principal_id == annotator.id, _votes.c.query_id.in_(ids)
            )
        ).all()
    )
    new = [q for q in ids if q not in mine]
    changed = [q for q in ids if q in mine and mine[q] != latest[q]]
    closed = {r.id for r in rows if r.answered}
    refused = sorted(q for q in (*new, *changed) if q in closed)
    if refused:
        raise Conflict(
            f"query_id {refused[0]} of label task {task.id} has the answers it needs "
            "(asked of several annotators and decided); it takes no new or changed answer."
        )
    touched = new + changed
    if not touched:
        return 0
    if new:
        session.execute(
            _ADD_VOTE,
            [
                {
                    "query_id": q,
                    "principal_id": annotator.id,
                    "class_id": latest[q],
                    "answered_at": now,
                }
                for q in new
            ],
        )
    if changed:
        session.execute(
            _CHANGE_VOTE,
            [{"query": q, "by": annotator.id, "class_": latest[q], "at": now} for q in changed],
        )
    session.execute(
        _RECORD_ANSWER,
        [
            {"query_id": q, "class_id": latest[q], "principal_id": annotator.id, "answered_at": now}
            for q in touched
        ],
    )
    outcomes = majority_outcomes(session, touched)
    session.execute(
        _SET_OUTCOME,
        [
            {
                "query": q,
                "closed": o.closed,
                "class_": o.class_id if o.closed else None,
                "needed": o.needed,
                "at": now if o.closed else None,
            }
            for q, o in outcomes.items()
        ],
    )
    closing = [o for o in outcomes.values() if o.closed]
    count_votes(
        session,
        task_id=task.id,
        mission_id=task.mission_id,
        annotator_id=annotator.id,
        new_unsure=[latest[q] is None for q in new],
        changed_unsure=[(mine[q] is None, latest[q] is None) for q in changed],
        closed=len(closing),
        closed_unsure=sum(o.class_id is None for o in closing),
    )
    return len(touched)


def _release_when_through(session: Session, task: HeldTask, annotator: Principal) -> bool:
    """End the caller's lease when the task has nothing left for them (so the next
    annotator can take its repeated queries); True if it ended."""
    result = session.execute(
        update(LabelTask)
        .where(
            LabelTask.id == task.id,
            LabelTask.lease_holder_id == annotator.id,
            ~has_work_for(annotator.id),
        )
        .values(lease_holder_id=None, lease_expires_at=None)
        .execution_options(synchronize_session=False)
    )
    return bool(result.rowcount == 1)  # type: ignore[attr-defined]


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
    task is done. 404 unknown task; 409 no live lease; 422 dense task, a class id that is not
    a real class of the area, or a query id that is not the task's."""
    task = hold_lease(session=session, task_id=task_id, annotator=annotator, ttl_s=ttl_s)
    if task.kind != "sparse":
        raise Unprocessable(
            f"Label task {task_id} is {task.kind!r}: send its mask "
            f"(PUT /labeling/tasks/{task_id}/mask), not pixel answers."
        )
    latest = {a.query_id: a.class_id for a in answers}
    env_id, class_ids, void_id = _environment(session, task.mission_id)
    answerable = class_ids - {void_id}
    bad = sorted({c for c in latest.values() if c is not None and c not in answerable})
    if bad:
        raise Unprocessable(
            f"class_id {bad[0]} is not an answer in environment {env_id}: answers are the "
            f"class ids {sorted(answerable)} (void {void_id} is not one), or null for unsure."
        )

    current = session.execute(
        select(
            _queries.c.id,
            _queries.c.answered,
            _queries.c.class_id,
            _queries.c.answered_by_id,
            _queries.c.votes_needed,
        ).where(_queries.c.task_id == task_id, _queries.c.id.in_(latest))
    ).all()
    unknown = sorted(set(latest) - {row.id for row in current})
    if unknown:
        shown = ", ".join(str(q) for q in unknown[:10]) + (" ..." if len(unknown) > 10 else "")
        raise Unprocessable(f"query_id {shown} is not a query of label task {task_id}.")

    repeated = [r for r in current if r.votes_needed > 1]
    # Votes first: a refused one (409) leaves the batch unwritten.
    now = utcnow()  # one time per batch: the annotators' pace is read from batch times
    voted = _submit_votes(
        session, task=task, annotator=annotator, rows=repeated, latest=latest, now=now
    )
    single = [r for r in current if r.votes_needed <= 1] if repeated else current
    changed_rows = [r for r in single if not r.answered or r.class_id != latest[r.id]]
    changed = [row.id for row in changed_rows]
    if changed:
        session.execute(
            _SET_ANSWER,
            [{"query": q, "class_": latest[q], "by": annotator.id, "at": now} for q in changed],
        )
        session.execute(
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
    total, answered = _counts(session, task_id)
    done = answered == total and total > 0
    released = False
    if done:
        _complete(session, task)
        count_task_done(session, task_id=task_id, mission_id=task.mission_id)  # progress
    elif task.repeat_count:
        released = _release_when_through(session, task, annotator)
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
    record_progress(session, env_id, task.mission_id)
    return MaskOutcome(task_id=task_id, width_px=width_px, height_px=height_px)
