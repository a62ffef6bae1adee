"""The mIoU history of an area: one row per evaluation of a re-trained model."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session, aliased

from service.core.models import (
    Environment,
    Evaluation,
    Frame,
    Mission,
    ModelActivation,
    ModelVersion,
    Principal,
)
from service.core.schemas import HistoryRow, ModelActivationOut, from_row


def rows(session: Session, env: Environment) -> list[HistoryRow]:
    counted = session.execute(
        select(Frame.mission_id, func.count(Frame.id))
        .join(Mission, Frame.mission_id == Mission.id)
        .where(Mission.environment_id == env.id, Frame.kind == "waypoint")
        .group_by(Frame.mission_id)
    ).all()
    waypoint_counts = {mission_id: count for mission_id, count in counted}
    result = session.execute(
        select(Evaluation, ModelVersion.version, Mission)
        .join(ModelVersion, Evaluation.model_version_id == ModelVersion.id)
        .outerjoin(Mission, Evaluation.mission_id == Mission.id)
        .where(Evaluation.environment_id == env.id)
        .order_by(Evaluation.id)
    ).all()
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
        )
        for evaluation, version, mission in result
    ]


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
