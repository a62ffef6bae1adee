"""How far labelling has come, per mission and per annotator: sums of the counters kept
with the answers (``labeling_api.counters``), so the cost grows with tasks, not queries."""

from __future__ import annotations

from sqlalchemy import ColumnElement, and_, case, func, select, true
from sqlalchemy.orm import InstrumentedAttribute, Session

from labeling_api.schemas import AnnotatorProgress, MissionProgress, Progress
from service.core.models import LabelCount, LabelTask, Mission, PixelQuery, Principal, utcnow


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
    # label_task's counters: one row per task (a frame), never the queries themselves.
    tasks = session.execute(
        select(
            LabelTask.mission_id,
            Mission.status,
            func.count(LabelTask.id),
            _count_if(LabelTask.status == "done"),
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
    counts = LabelCount
    answers: dict[int, tuple[int, int, int, int, int]] = {
        who: (int(n_tasks), int(n_done), int(given), int(answered), int(unsure))
        for who, n_tasks, n_done, given, answered, unsure in session.execute(
            select(
                counts.principal_id,
                _count_if(counts.answered > 0),
                _count_if(and_(counts.answered > 0, LabelTask.status == "done")),
                func.sum(counts.given),
                func.sum(counts.answered),
                func.sum(counts.unsure),
            )
            .join(LabelTask, LabelTask.id == counts.task_id)
            .where(_in_mission(mission_id))
            .group_by(counts.principal_id)
        )
    }
    # Dense tasks take no answers, so a task counts either through answers or a mask.
    masks: dict[int, tuple[int, int]] = {
        who: (int(n), int(n_done))
        for who, n, n_done in session.execute(
            select(
                LabelTask.mask_by_id,
                func.count(LabelTask.id),
                _count_if(LabelTask.status == "done"),
            )
            .where(LabelTask.mask_by_id.is_not(None), _in_mission(mission_id))
            .group_by(LabelTask.mask_by_id)
        )
        if who is not None
    }
    ids = set(answers) | set(masks)
    names: dict[int, str] = {
        pid: name
        for pid, name in session.execute(
            select(Principal.id, Principal.name).where(Principal.id.in_(ids))
        )
    }
    out = []
    for who in sorted(ids):
        n_tasks, n_done, given, n_answered, n_unsure = answers.get(who, (0, 0, 0, 0, 0))
        n_masks, n_masks_done = masks.get(who, (0, 0))
        if not (n_tasks or given or n_masks):
            continue
        out.append(
            AnnotatorProgress(
                principal_id=who,
                name=names.get(who, ""),
                tasks=n_tasks + n_masks,
                tasks_done=n_done + n_masks_done,
                answers_given=given,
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
