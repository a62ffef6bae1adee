"""The mIoU history of an area: one row per evaluation of a re-trained model."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.core.models import Environment, Evaluation, Frame, Mission, ModelVersion
from service.core.schemas import HistoryRow, from_row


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
