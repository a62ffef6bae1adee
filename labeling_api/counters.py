"""Answer counters, kept in the answers' own transaction so progress never reads queries.

``label_task`` counts its answered and unsure queries; ``label_count`` holds, per task and
annotator, the current answers that are theirs (unsure of those) and every answer they gave;
``annotator_count`` sums those per mission and annotator, with the tasks that hold a current
answer or mask of theirs (and how many of those are done), which is what progress reads:
its rows grow with missions x annotators, not with queries or tasks. A changed answer moves
a current answer from its old author to the new one.

A repeated query counts as answered for its task once it is decided (unsure when it was
decided for no class: a tie, or a majority of unsure); each annotator's answer to it counts
as theirs.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Table, bindparam, event, select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from service.core.models import Base, LabelCount


@dataclass(frozen=True)
class Change:
    """One query's answer before (answered, class, by whom) and after (the class)."""

    was_answered: bool
    old_class: int | None
    old_by: int | None
    new_class: int | None


def _upserts(table: Table, keys: tuple[str, ...], adds: tuple[str, ...]) -> dict[str, Any]:
    """Per dialect: INSERT the row (``v_<column>`` parameters) or add the values to its
    ``adds`` columns, returning their new values. Built once: constructing an upsert per call
    cost more than running it."""
    statements: dict[str, Any] = {}
    for dialect, make in (("sqlite", sqlite.insert), ("postgresql", postgresql.insert)):
        statement = make(table).values({c: bindparam(f"v_{c}") for c in (*keys, *adds)})
        statements[dialect] = statement.on_conflict_do_update(
            index_elements=[table.c[k] for k in keys],
            set_={k: table.c[k] + statement.excluded[k] for k in adds},
        ).returning(*(table.c[k] for k in adds))
    return statements


_ANNOTATOR_COLUMNS = ("answered", "unsure", "given", "tasks", "tasks_done", "masks")
_ADD_LABEL_COUNT = _upserts(
    Base.metadata.tables["label_count"],
    ("task_id", "principal_id"),
    ("answered", "unsure", "given"),
)
_ADD_ANNOTATOR_COUNT = _upserts(
    Base.metadata.tables["annotator_count"], ("mission_id", "principal_id"), _ANNOTATOR_COLUMNS
)
_tasks = Base.metadata.tables["label_task"]
_COUNT_TASK = (
    update(_tasks)
    .where(_tasks.c.id == bindparam("task"))
    .values(
        answered_count=_tasks.c.answered_count + bindparam("d_answered"),
        unsure_count=_tasks.c.unsure_count + bindparam("d_unsure"),
    )
)


def _upsert(session: Session, statements: dict[str, Any], **values: int) -> Any:
    """Run the dialect's upsert of ``statements``; returns the row's new values."""
    connection = session.connection()
    return connection.execute(
        statements[connection.dialect.name], {f"v_{k}": v for k, v in values.items()}
    ).one()


def _count_task(session: Session, task_id: int, answered: int, unsure: int) -> None:
    session.connection().execute(
        _COUNT_TASK, {"task": task_id, "d_answered": answered, "d_unsure": unsure}
    )


_PENDING = "annotator_counts"  # session.info key of the deltas not written yet


def _add(session: Session, mission_id: int, who: int, **add: int) -> None:
    """Add to the annotator's mission counters: gathered, and written by
    :func:`write_annotator_counts`."""
    pending: dict[tuple[int, int], dict[str, int]] = session.info.setdefault(_PENDING, {})
    row = pending.setdefault((mission_id, who), dict.fromkeys(_ANNOTATOR_COLUMNS, 0))
    for column, value in add.items():
        row[column] += value


@event.listens_for(Session, "after_soft_rollback")
def _forget_pending(session: Session, _previous: object) -> None:
    """A rolled-back transaction's gathered deltas never reach a later one."""
    session.info.pop(_PENDING, None)


def write_annotator_counts(session: Session) -> None:
    """Write the ``annotator_count`` deltas this transaction gathered, in (mission, annotator)
    order. Call it last in every transaction that counts. One order for every transaction:
    a batch adds to its annotator's row and, when it completes a task, to the row of everyone
    holding an answer in it; written as they came, two such batches on PostgreSQL took the
    same rows in opposite orders and deadlocked."""
    pending: dict[tuple[int, int], dict[str, int]] = session.info.pop(_PENDING, {})
    for (mission_id, who), add in sorted(pending.items()):
        if any(add.values()):
            _upsert(session, _ADD_ANNOTATOR_COUNT, mission_id=mission_id, principal_id=who, **add)


def count_answers(
    session: Session,
    *,
    task_id: int,
    mission_id: int,
    annotator_id: int,
    changes: Iterable[Change],
) -> None:
    """Add ``changes`` (answers the annotator just wrote to the task) to the counters."""
    answered = unsure = 0
    per: dict[int, list[int]] = defaultdict(lambda: [0, 0, 0])  # who -> answered, unsure, given
    for c in changes:
        new_unsure = c.new_class is None
        mine = per[annotator_id]
        mine[0] += 1
        mine[1] += new_unsure
        mine[2] += 1
        unsure += new_unsure
        if c.was_answered:
            old_unsure = c.old_class is None
            unsure -= old_unsure
            if c.old_by is not None:
                per[c.old_by][0] -= 1
                per[c.old_by][1] -= old_unsure
        else:
            answered += 1
    if not per:
        return
    _count_task(session, task_id, answered, unsure)
    for who, (n_answered, n_unsure, n_given) in sorted(per.items()):
        _count_annotator(session, task_id, mission_id, who, n_answered, n_unsure, n_given)


def _count_annotator(
    session: Session,
    task_id: int,
    mission_id: int,
    who: int,
    answered: int,
    unsure: int,
    given: int,
) -> None:
    """Add to one annotator's counters in the task and in the mission."""
    row = _upsert(
        session,
        _ADD_LABEL_COUNT,
        task_id=task_id,
        principal_id=who,
        answered=answered,
        unsure=unsure,
        given=given,
    )
    # The task counts for an annotator while it holds a current answer of theirs.
    holds, held = row.answered > 0, row.answered - answered > 0
    _add(
        session,
        mission_id,
        who,
        answered=answered,
        unsure=unsure,
        given=given,
        tasks=int(holds) - int(held),
    )


def count_votes(
    session: Session,
    *,
    task_id: int,
    mission_id: int,
    annotator_id: int,
    new_unsure: list[bool],
    changed_unsure: list[tuple[bool, bool]],
    closed: int,
    closed_unsure: int,
) -> None:
    """Add the annotator's answers to repeated queries: ``new_unsure`` per new answer whether
    it is unsure, ``changed_unsure`` per changed one (was, is) unsure; ``closed`` queries
    (``closed_unsure`` of them without a class) were decided by them."""
    if closed:
        _count_task(session, task_id, closed, closed_unsure)
    n_new = len(new_unsure)
    n_unsure = sum(new_unsure) + sum(int(now) - int(was) for was, now in changed_unsure)
    n_given = n_new + len(changed_unsure)
    if n_given:
        _count_annotator(session, task_id, mission_id, annotator_id, n_new, n_unsure, n_given)


def count_task_done(session: Session, *, task_id: int, mission_id: int) -> None:
    """A sparse task is done: one more done task for everyone holding an answer in it."""
    holders = session.scalars(
        select(LabelCount.principal_id).where(
            LabelCount.task_id == task_id, LabelCount.answered > 0
        )
    ).all()
    for who in sorted(holders):
        _add(session, mission_id, who, tasks_done=1)


def count_mask(session: Session, *, mission_id: int, annotator_id: int) -> None:
    """A dense task is done with the annotator's mask."""
    _add(session, mission_id, annotator_id, tasks=1, tasks_done=1, masks=1)
