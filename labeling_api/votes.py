"""Repeated pixel queries (``votes_needed`` >= 2): one answer per annotator in
``query_vote``; two agreeing answers close a query with that answer, two that disagree ask
for a third, three close it with the majority, or with none (unsure) on a three-way tie. The
closed query's ``class_id`` is that majority, which is what training and the export read.
The majority is worked out per batch with two grouped SELECTs, never query by query."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Any

from sqlalchemy import bindparam, func, insert, select, update
from sqlalchemy.orm import Session

from labeling_api.counters import count_votes
from labeling_api.queue import HeldTask, has_work_for
from service.core.errors import Conflict
from service.core.models import Base, LabelTask, Principal

_queries = Base.metadata.tables["pixel_query"]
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


def submit_votes(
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


def release_when_through(session: Session, task: HeldTask, annotator: Principal) -> bool:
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
