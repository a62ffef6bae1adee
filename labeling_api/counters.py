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

from sqlalchemy import select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from service.core.models import AnnotatorCount, LabelCount, LabelTask


@dataclass(frozen=True)
class Change:
    """One query's answer before (answered, class, by whom) and after (the class)."""

    was_answered: bool
    old_class: int | None
    old_by: int | None
    new_class: int | None


def _upsert(session: Session, model: Any, keys: dict[str, int], add: dict[str, int]) -> Any:
    """INSERT the row or add ``add`` to its columns; returns the row's new values."""
    make = postgresql.insert if session.get_bind().dialect.name == "postgresql" else sqlite.insert
    table = model.__table__.c
    statement = make(model).values(**keys, **add)
    return session.execute(
        statement.on_conflict_do_update(
            index_elements=[table[k] for k in keys],
            set_={k: table[k] + v for k, v in add.items()},
        ).returning(*(table[k] for k in add))
    ).one()


def _add(session: Session, mission_id: int, who: int, **add: int) -> None:
    defaults = dict.fromkeys(("answered", "unsure", "given", "tasks", "tasks_done", "masks"), 0)
    _upsert(
        session,
        AnnotatorCount,
        {"mission_id": mission_id, "principal_id": who},
        {**defaults, **add},
    )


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
    session.execute(
        update(LabelTask)
        .where(LabelTask.id == task_id)
        .values(
            answered_count=LabelTask.answered_count + answered,
            unsure_count=LabelTask.unsure_count + unsure,
        )
        .execution_options(synchronize_session=False)
    )
    for who, (n_answered, n_unsure, n_given) in sorted(per.items()):
        row = _upsert(
            session,
            LabelCount,
            {"task_id": task_id, "principal_id": who},
            {"answered": n_answered, "unsure": n_unsure, "given": n_given},
        )
        # The task counts for an annotator while it holds a current answer of theirs.
        holds, held = row.answered > 0, row.answered - n_answered > 0
        _add(
            session,
            mission_id,
            who,
            answered=n_answered,
            unsure=n_unsure,
            given=n_given,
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
        session.execute(
            update(LabelTask)
            .where(LabelTask.id == task_id)
            .values(
                answered_count=LabelTask.answered_count + closed,
                unsure_count=LabelTask.unsure_count + closed_unsure,
            )
            .execution_options(synchronize_session=False)
        )
    n_new = len(new_unsure)
    n_unsure = sum(new_unsure) + sum(int(now) - int(was) for was, now in changed_unsure)
    n_given = n_new + len(changed_unsure)
    if not n_given:
        return
    row = _upsert(
        session,
        LabelCount,
        {"task_id": task_id, "principal_id": annotator_id},
        {"answered": n_new, "unsure": n_unsure, "given": n_given},
    )
    holds, held = row.answered > 0, row.answered - n_new > 0
    _add(
        session,
        mission_id,
        annotator_id,
        answered=n_new,
        unsure=n_unsure,
        given=n_given,
        tasks=int(holds) - int(held),
    )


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
