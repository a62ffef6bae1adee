"""How far labelling has come, per mission and per annotator (aggregates only, no rows)."""

from __future__ import annotations

from sqlalchemy import ColumnElement, and_, case, func, select, true
from sqlalchemy.orm import InstrumentedAttribute, Session

from labeling_api.schemas import AnnotatorProgress, MissionProgress, Progress
from service.core.models import LabelTask, Mission, PixelAnswer, PixelQuery, Principal, utcnow


def _count_if(condition: ColumnElement[bool] | InstrumentedAttribute[bool]) -> ColumnElement[int]:
    return func.coalesce(func.sum(case((condition, 1), else_=0)), 0)


def _in_mission(mission_id: int | None) -> ColumnElement[bool]:
    return true() if mission_id is None else LabelTask.mission_id == mission_id


def _missions(session: Session, mission_id: int | None) -> list[MissionProgress]:
    now = utcnow()
    leased = and_(
        LabelTask.status == "open",
        LabelTask.lease_holder_id.is_not(None),
        LabelTask.lease_expires_at > now,
    )
    tasks = session.execute(
        select(
            LabelTask.mission_id,
            Mission.status,
            func.count(LabelTask.id),
            _count_if(LabelTask.status == "done"),
            _count_if(leased),
        )
        .join(Mission, Mission.id == LabelTask.mission_id)
        .where(_in_mission(mission_id))
        .group_by(LabelTask.mission_id, Mission.status)
        .order_by(LabelTask.mission_id)
    )
    queries: dict[int, tuple[int, int, int]] = {
        mid: (n, answered, unsure)
        for mid, n, answered, unsure in session.execute(
            select(
                LabelTask.mission_id,
                func.count(PixelQuery.id),
                _count_if(PixelQuery.answered),
                _count_if(and_(PixelQuery.answered, PixelQuery.class_id.is_(None))),
            )
            .join(LabelTask, LabelTask.id == PixelQuery.task_id)
            .where(_in_mission(mission_id))
            .group_by(LabelTask.mission_id)
        )
    }
    out = []
    for mid, status, n_tasks, n_done, n_leased in tasks:
        n_queries, n_answered, n_unsure = queries.get(mid, (0, 0, 0))
        out.append(
            MissionProgress(
                mission_id=mid,
                status=status,
                tasks=n_tasks,
                tasks_done=n_done,
                tasks_leased=n_leased,
                queries=n_queries,
                answered=n_answered,
                unsure=n_unsure,
            )
        )
    return out


def _annotators(session: Session, mission_id: int | None) -> list[AnnotatorProgress]:
    answered_by = PixelQuery.answered_by_id
    current: dict[int, tuple[int, int]] = {
        who: (n, unsure)
        for who, n, unsure in session.execute(
            select(answered_by, func.count(PixelQuery.id), _count_if(PixelQuery.class_id.is_(None)))
            .join(LabelTask, LabelTask.id == PixelQuery.task_id)
            .where(PixelQuery.answered, answered_by.is_not(None), _in_mission(mission_id))
            .group_by(answered_by)
        )
        if who is not None
    }
    given: dict[int, int] = {
        who: n
        for who, n in session.execute(
            select(PixelAnswer.principal_id, func.count(PixelAnswer.id))
            .join(PixelQuery, PixelQuery.id == PixelAnswer.query_id)
            .join(LabelTask, LabelTask.id == PixelQuery.task_id)
            .where(_in_mission(mission_id))
            .group_by(PixelAnswer.principal_id)
        )
    }
    # A task counts for everyone with a current answer in it, and for its mask's author;
    # UNION (not UNION ALL) leaves one row per (annotator, task).
    contributions = (
        select(answered_by.label("who"), LabelTask.id.label("task_id"))
        .join(LabelTask, LabelTask.id == PixelQuery.task_id)
        .where(PixelQuery.answered, answered_by.is_not(None), _in_mission(mission_id))
        .union(
            select(LabelTask.mask_by_id.label("who"), LabelTask.id.label("task_id")).where(
                LabelTask.mask_by_id.is_not(None), _in_mission(mission_id)
            )
        )
        .subquery()
    )
    tasks: dict[int, tuple[int, int, int]] = {
        who: (n, n_done, n_masks)
        for who, n, n_done, n_masks in session.execute(
            select(
                contributions.c.who,
                func.count(contributions.c.task_id),
                _count_if(LabelTask.status == "done"),
                _count_if(LabelTask.mask_by_id == contributions.c.who),
            )
            .join(LabelTask, LabelTask.id == contributions.c.task_id)
            .group_by(contributions.c.who)
        )
        if who is not None
    }
    ids = set(current) | set(given) | set(tasks)
    names: dict[int, str] = {
        pid: name
        for pid, name in session.execute(
            select(Principal.id, Principal.name).where(Principal.id.in_(ids))
        )
    }
    out = []
    for who in sorted(ids):
        n_answered, n_unsure = current.get(who, (0, 0))
        n_tasks, n_done, n_masks = tasks.get(who, (0, 0, 0))
        out.append(
            AnnotatorProgress(
                principal_id=who,
                name=names.get(who, ""),
                tasks=n_tasks,
                tasks_done=n_done,
                answers_given=given.get(who, 0),
                answered=n_answered,
                unsure=n_unsure,
                masks=n_masks,
            )
        )
    return out


def progress(*, session: Session, mission_id: int | None = None) -> Progress:
    """Per mission: tasks (done, leased now), queries (answered, unsure). Per annotator:
    tasks they contributed to (done), answers given, current answers (unsure), masks."""
    return Progress(
        missions=_missions(session, mission_id), annotators=_annotators(session, mission_id)
    )
