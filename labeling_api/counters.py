"""Answer counters, kept in the answers' own transaction so progress never reads queries.

``label_task`` counts its answered and unsure queries; ``label_count`` holds, per task and
annotator, the current answers that are theirs (and how many of those are unsure) and every
answer they gave. A changed answer moves a current answer from its old author to the new one.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass

from sqlalchemy import update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from service.core.models import LabelCount, LabelTask


@dataclass(frozen=True)
class Change:
    """One query's answer before (answered, class, by whom) and after (the class)."""

    was_answered: bool
    old_class: int | None
    old_by: int | None
    new_class: int | None


def count_answers(
    session: Session, *, task_id: int, annotator_id: int, changes: Iterable[Change]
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
    dialect = session.get_bind().dialect.name
    make_insert = postgresql.insert if dialect == "postgresql" else sqlite.insert
    for who, (n_answered, n_unsure, n_given) in sorted(per.items()):
        statement = make_insert(LabelCount).values(
            task_id=task_id, principal_id=who, answered=n_answered, unsure=n_unsure, given=n_given
        )
        table = LabelCount.__table__.c
        session.execute(
            statement.on_conflict_do_update(
                index_elements=[table.task_id, table.principal_id],
                set_={
                    "answered": table.answered + n_answered,
                    "unsure": table.unsure + n_unsure,
                    "given": table.given + n_given,
                },
            )
        )
