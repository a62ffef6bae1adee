"""How far labelling has come, per mission and per annotator: sums of the counters kept
with the answers (``labeling_api.counters``): one row per task, and one per mission and
annotator, are read; never a query."""

from __future__ import annotations

from sqlalchemy import ColumnElement, and_, case, func, select, true
from sqlalchemy.orm import InstrumentedAttribute, Session

from labeling_api.schemas import AnnotatorProgress, MissionProgress, Progress
from service.core.lifecycle import TaskStatus
from service.core.models import AnnotatorCount, LabelTask, Mission, PixelQuery, Principal, utcnow


def _count_if(condition: ColumnElement[bool] | InstrumentedAttribute[bool]) -> ColumnElement[int]:
    return func.coalesce(func.sum(case((condition, 1), else_=0)), 0)


def _in_mission(mission_id: int | None) -> ColumnElement[bool]:
    return true() if mission_id is None else LabelTask.mission_id == mission_id


def _missions(session: Session, mission_id: int | None) -> list[MissionProgress]:
    now = utcnow()
    leased = and_(
        LabelTask.status == TaskStatus.OPEN,
        LabelTask.lease_holder_id.is_not(None),
        LabelTask.lease_expires_at > now,
    )
    # label_task's counters: one row per task (a frame), never the queries themselves.
    tasks = session.execute(
        select(
            LabelTask.mission_id,
            Mission.status,
            func.count(LabelTask.id),
            _count_if(LabelTask.status == TaskStatus.DONE),
            _count_if(leased),
            func.coalesce(func.sum(LabelTask.query_count), 0),
            func.coalesce(func.sum(LabelTask.answered_count), 0),
            func.coalesce(func.sum(LabelTask.unsure_count), 0),
        )
        .join(Mission, Mission.id == LabelTask.mission_id)
        .where(_in_mission(mission_id))
        .group_by(LabelTask.mission_id, Mission.status)
        .order_by(LabelTask.mission_id)
    ).all()
    # Tasks made without a query count (by older code) are counted from their queries.
    uncounted: dict[int, int] = {}
    null_tasks = session.execute(
        select(LabelTask.id, LabelTask.mission_id).where(
            LabelTask.query_count.is_(None), _in_mission(mission_id)
        )
    ).all()
    for task_id, mid in null_tasks:
        n = session.scalar(select(func.count(PixelQuery.id)).where(PixelQuery.task_id == task_id))
        uncounted[mid] = uncounted.get(mid, 0) + int(n or 0)
    return [
        MissionProgress(
            mission_id=mid,
            status=status,
            tasks=n_tasks,
            tasks_done=n_done,
            tasks_leased=n_leased,
            queries=int(n_queries) + uncounted.get(mid, 0),
            answered=int(n_answered),
            unsure=int(n_unsure),
        )
        for mid, status, n_tasks, n_done, n_leased, n_queries, n_answered, n_unsure in tasks
    ]


def _annotators(session: Session, mission_id: int | None) -> list[AnnotatorProgress]:
    c = AnnotatorCount
    rows = session.execute(
        select(
            c.principal_id,
            Principal.name,
            func.sum(c.tasks),
            func.sum(c.tasks_done),
            func.sum(c.given),
            func.sum(c.answered),
            func.sum(c.unsure),
            func.sum(c.masks),
        )
        .join(Principal, Principal.id == c.principal_id)
        .where(true() if mission_id is None else c.mission_id == mission_id)
        .group_by(c.principal_id, Principal.name)
        .order_by(c.principal_id)
    ).all()
    return [
        AnnotatorProgress(
            principal_id=who,
            name=name,
            tasks=int(tasks),
            tasks_done=int(done),
            answers_given=int(given),
            answered=int(answered),
            unsure=int(unsure),
            masks=int(masks),
        )
        for who, name, tasks, done, given, answered, unsure, masks in rows
        if tasks or given or masks
    ]


def progress(*, session: Session, mission_id: int | None = None) -> Progress:
    """Per mission: tasks (done, leased now), queries (answered, unsure). Per annotator:
    tasks they contributed to (done), answers given, current answers (unsure), masks."""
    return Progress(
        missions=_missions(session, mission_id), annotators=_annotators(session, mission_id)
    )
