"""The mIoU history of an area: one row per evaluation of a re-trained model."""

from __future__ import annotations

import datetime as dt

from sqlalchemy import func, select
from sqlalchemy.orm import Session, aliased

from service.core.lifecycle import JobStatus
from service.core.models import (
    Environment,
    Evaluation,
    Event,
    Frame,
    Job,
    LabelTask,
    Mission,
    ModelActivation,
    ModelVersion,
    Principal,
)
from service.core.schemas import EpochOut, HistoryRow, ModelActivationOut, WaitTimes, from_row


def rows(session: Session, env: Environment) -> list[HistoryRow]:
    counted = session.execute(
        select(Frame.mission_id, func.count(Frame.id))
        .join(Mission, Frame.mission_id == Mission.id)
        .where(Mission.environment_id == env.id, Frame.kind == "waypoint")
        .group_by(Frame.mission_id)
    ).all()
    waypoint_counts = {mission_id: count for mission_id, count in counted}
    result = session.execute(
        select(Evaluation, ModelVersion.version, ModelVersion.created_at, Mission)
        .join(ModelVersion, Evaluation.model_version_id == ModelVersion.id)
        .outerjoin(Mission, Evaluation.mission_id == Mission.id)
        .where(Evaluation.environment_id == env.id)
        .order_by(Evaluation.id)
    ).all()
    waits = _waits(session, env, [(e, promoted) for e, _v, promoted, _m in result])
    return [
        from_row(
            HistoryRow,
            evaluation,
            mission_index=mission.index if mission else None,
            model_version=version,
            waypoint_frames=waypoint_counts.get(evaluation.mission_id, 0)
            if evaluation.mission_id
            else 0,
            mission_started_at=mission.created_at if mission else None,
            mission_completed_at=mission.completed_at if mission else None,
            evaluated_at=evaluation.created_at,
            wait=waits.get(evaluation.id),
        )
        for evaluation, version, _promoted, mission in result
    ]


def _waits(
    session: Session, env: Environment, evaluations: list[tuple[Evaluation, dt.datetime]]
) -> dict[int, WaitTimes]:
    """Per evaluation of a mission's model: the wait from the mission's last answer (its
    last task done) to its training job queued, started, past its first epoch, promoted, and
    the maps rebuilt with it."""
    labels_done = dict(
        session.execute(
            select(LabelTask.mission_id, func.max(LabelTask.completed_at))
            .join(Mission, LabelTask.mission_id == Mission.id)
            .where(Mission.environment_id == env.id)
            .group_by(LabelTask.mission_id)
        ).all()
    )
    job_ids = [e.job_id for e, _ in evaluations if e.job_id is not None]
    jobs = (
        {j.id: j for j in session.scalars(select(Job).where(Job.id.in_(job_ids))).all()}
        if job_ids
        else {}
    )
    first_epochs: dict[int, dt.datetime] = {}
    if jobs:
        # Only the epochs after the oldest of these jobs was queued, up to the last one's first.
        oldest = min(j.created_at for j in jobs.values())
        for event in session.scalars(
            select(Event)
            .where(
                Event.environment_id == env.id,
                Event.kind == "job.epoch",
                Event.created_at >= oldest,
            )
            .order_by(Event.id)
        ):
            job_id = event.data.get("job_id")
            if job_id in jobs and job_id not in first_epochs:
                first_epochs[job_id] = event.created_at
                if len(first_epochs) == len(jobs):
                    break
    rebuilt = _maps_rebuilt(session, env, min(j.created_at for j in jobs.values())) if jobs else {}
    out = {}
    for evaluation, promoted in evaluations:
        done = labels_done.get(evaluation.mission_id) if evaluation.mission_id else None
        if done is None:
            continue
        job = jobs.get(evaluation.job_id) if evaluation.job_id is not None else None

        def since(at: dt.datetime | None, done: dt.datetime = done) -> float | None:
            return None if at is None else round(_utc(at).timestamp() - _utc(done).timestamp(), 3)

        out[evaluation.id] = WaitTimes(
            labels_done_at=done,
            queued_s=since(job.created_at) if job else None,
            started_s=since(job.started_at) if job else None,
            first_epoch_s=since(first_epochs.get(job.id)) if job else None,
            promoted_s=since(promoted),
            maps_rebuilt_s=since(rebuilt.get(evaluation.model_version_id)),
        )
    return out


def _maps_rebuilt(session: Session, env: Environment, since: dt.datetime) -> dict[int, dt.datetime]:
    """Per model version: when the area's maps were first rebuilt with it (its rebuild job
    succeeded; the next mission plans on those maps). Only rebuilds queued from ``since``."""
    out: dict[int, dt.datetime] = {}
    for rebuild in session.scalars(
        select(Job)
        .where(
            Job.environment_id == env.id,
            Job.kind == "rebuild_maps",
            Job.status == JobStatus.SUCCEEDED,
            Job.created_at >= since,
        )
        .order_by(Job.id)
    ):
        version = rebuild.payload.get("model_version_id")
        if isinstance(version, int) and version not in out and rebuild.finished_at is not None:
            out[version] = rebuild.finished_at
    return out


def epoch_curve(session: Session, job: Job) -> list[EpochOut]:
    """The val mIoU after each epoch of a training run, from its ``job.epoch`` events
    (epochs from 1). A retried run starts its epochs again: only its last attempt's count."""
    query = (
        select(Event)
        .where(
            Event.environment_id == job.environment_id,
            Event.kind == "job.epoch",
            Event.created_at >= job.created_at,
        )
        .order_by(Event.id)
    )
    if job.finished_at is not None:
        query = query.where(Event.created_at <= job.finished_at)
    curve: dict[int, float | None] = {}
    for event in session.scalars(query):
        epoch = event.data.get("epoch")
        if event.data.get("job_id") != job.id or not isinstance(epoch, int):
            continue
        if curve and epoch <= max(curve):
            curve = {}  # the next attempt, from its first epoch
        curve[epoch] = event.data.get("val_miou")
    return [EpochOut(epoch=epoch + 1, val_miou=value) for epoch, value in curve.items()]


def _utc(at: dt.datetime) -> dt.datetime:
    """SQLite hands back naive datetimes (stored as UTC)."""
    return at if at.tzinfo is not None else at.replace(tzinfo=dt.UTC)


def activation_rows(
    session: Session,
    env_id: int,
    *,
    offset: int = 0,
    limit: int | None = None,
    activation_id: int | None = None,
) -> list[ModelActivationOut]:
    """The area's activations, oldest first (promotions after training included)."""
    current, previous = aliased(ModelVersion), aliased(ModelVersion)
    query = (
        select(ModelActivation, current.version, previous.version, Principal.name)
        .join(current, ModelActivation.model_version_id == current.id)
        .outerjoin(previous, ModelActivation.previous_model_version_id == previous.id)
        .outerjoin(Principal, ModelActivation.principal_id == Principal.id)
        .where(ModelActivation.environment_id == env_id)
        .order_by(ModelActivation.id)
        .offset(offset)
    )
    if limit is not None:
        query = query.limit(limit)
    if activation_id is not None:
        query = query.where(ModelActivation.id == activation_id)
    return [
        from_row(
            ModelActivationOut,
            row,
            version=version,
            previous_version=previous_version,
            principal=name,
        )
        for row, version, previous_version, name in session.execute(query).all()
    ]
