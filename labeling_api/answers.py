"""Answers to pixel queries and dense masks: validated, stored in bulk, tasks completed.

``pixel_query`` holds each query's current answer; ``pixel_answer`` gets one row per new or
changed answer (who, what, when), so a re-sent identical answer writes nothing. A batch is
one SELECT of the queries it names, one executemany UPDATE and one executemany INSERT,
whatever its size: the web page and the oracle send 20-50 answers per request.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from sqlalchemy import case, func, insert, select, update
from sqlalchemy.orm import Session

from labeling_api.queue import hold_lease
from service.errors import Unprocessable
from service.images import decode_label_png
from service.jobs.queue import mission_labels_done
from service.models import (
    Environment,
    Frame,
    LabelTask,
    Mission,
    PixelAnswer,
    PixelQuery,
    Principal,
    utcnow,
)


@dataclass(frozen=True)
class Answer:
    query_id: int
    class_id: int | None  # None: the annotator is unsure


@dataclass(frozen=True)
class AnswerOutcome:
    task: LabelTask
    total: int
    answered: int
    recorded: int

    @property
    def open(self) -> int:
        return self.total - self.answered

    @property
    def done(self) -> bool:
        return self.task.status == "done"


def _environment(session: Session, task: LabelTask) -> Environment:
    env = session.scalar(
        select(Environment)
        .join(Mission, Mission.environment_id == Environment.id)
        .where(Mission.id == task.mission_id)
    )
    assert env is not None  # foreign keys
    return env


def _class_ids(env: Environment) -> set[int]:
    return {int(c["id"]) for c in env.classes}


def _complete(
    session: Session,
    task: LabelTask,
    *,
    mask_png: bytes | None = None,
    mask_by_id: int | None = None,
) -> None:
    """Mark the task done and, in the same transaction, let the mission move on to training
    once it was its last open task (``mission_labels_done`` queues that run exactly once)."""
    # Lock the mission row before the task row is written a second time in this transaction:
    # PostgreSQL re-checks the foreign keys of a row that the same transaction already
    # updated (``hold_lease`` did), which takes a KEY SHARE lock on the mission. Two
    # annotators finishing tasks together would each hold that lock and then both wait for
    # the FOR UPDATE in ``mission_labels_done``: a deadlock. Taking FOR UPDATE first makes
    # them queue instead. (SQLite ignores FOR UPDATE; its write transaction serialises.)
    with session.no_autoflush:
        session.execute(select(Mission.id).where(Mission.id == task.mission_id).with_for_update())
    if mask_png is not None:
        task.mask_png = mask_png
        task.mask_by_id = mask_by_id
    task.status = "done"
    task.completed_at = utcnow()
    task.lease_holder_id = None
    task.lease_expires_at = None
    session.flush()
    mission = session.get(Mission, task.mission_id)
    assert mission is not None
    mission_labels_done(session, mission)


def _counts(session: Session, task_id: int) -> tuple[int, int]:
    total, answered = session.execute(
        select(
            func.count(PixelQuery.id),
            func.coalesce(func.sum(case((PixelQuery.answered, 1), else_=0)), 0),
        ).where(PixelQuery.task_id == task_id)
    ).one()
    return int(total), int(answered)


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
    env = _environment(session, task)
    answerable = _class_ids(env) - {env.void_id}
    bad = sorted({c for c in latest.values() if c is not None and c not in answerable})
    if bad:
        raise Unprocessable(
            f"class_id {bad[0]} is not an answer in environment {env.id}: answers are the "
            f"class ids {sorted(answerable)} (void {env.void_id} is not one), or null for unsure."
        )

    current = session.execute(
        select(PixelQuery.id, PixelQuery.answered, PixelQuery.class_id).where(
            PixelQuery.task_id == task_id, PixelQuery.id.in_(latest)
        )
    ).all()
    unknown = sorted(set(latest) - {row.id for row in current})
    if unknown:
        shown = ", ".join(str(q) for q in unknown[:10]) + (" ..." if len(unknown) > 10 else "")
        raise Unprocessable(f"query_id {shown} is not a query of label task {task_id}.")

    changed = [row.id for row in current if not row.answered or row.class_id != latest[row.id]]
    if changed:
        now = utcnow()
        session.execute(
            update(PixelQuery),
            [
                {
                    "id": q,
                    "answered": True,
                    "class_id": latest[q],
                    "answered_by_id": annotator.id,
                    "answered_at": now,
                }
                for q in changed
            ],
        )
        session.execute(
            insert(PixelAnswer),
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
    total, answered = _counts(session, task_id)
    if answered == total and total > 0:
        _complete(session, task)
    return AnswerOutcome(task=task, total=total, answered=answered, recorded=len(changed))


def submit_mask(
    *, session: Session, task_id: int, annotator: Principal, png: bytes, ttl_s: float
) -> tuple[LabelTask, Frame]:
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
    frame = session.get(Frame, task.frame_id)
    assert frame is not None
    mask = decode_label_png(png, "mask")
    height, width = mask.shape
    if (height, width) != (frame.height_px, frame.width_px):
        raise Unprocessable(
            f"mask is {width}x{height} px but frame {frame.id} of label task {task_id} is "
            f"{frame.width_px}x{frame.height_px} px."
        )
    env = _environment(session, task)
    known = _class_ids(env)
    unknown = sorted(set(np.unique(mask).tolist()) - known)
    if unknown:
        raise Unprocessable(
            f"mask holds class ids {unknown} that environment {env.id} does not have "
            f"(its ids are {sorted(known)})."
        )
    _complete(session, task, mask_png=png, mask_by_id=annotator.id)
    return task, frame
