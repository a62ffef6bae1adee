"""An area's model versions and the record of which was current when: list them, and make
a stored version current again (roll back, or forward), which rebuilds the maps with it."""

from __future__ import annotations

from fastapi import APIRouter

from service.api.deps import AnyRole, IdPath, Operator, ReadSessionDep, RuntimeDep, SessionDep
from service.api.pages import PAGE_RESPONSES, PageDep
from service.core.errors import ERROR_RESPONSES, QUEUE_FULL
from service.core.lookup import get_environment
from service.core.schemas import ModelActivationOut, ModelVersionOut
from service.jobs.versions import activate_version, version_rows
from service.learning.history import activation_rows

router = APIRouter(tags=["models"], responses=ERROR_RESPONSES)


@router.get("/environments/{env_id}/model-versions", responses=PAGE_RESPONSES)
def list_model_versions(
    env_id: IdPath, paging: PageDep, session: ReadSessionDep, _who: AnyRole
) -> list[ModelVersionOut]:
    """The area's model versions, oldest first; `current` marks the one served now, and
    `promoted_because` says why each became current when it was made (every training's
    model is promoted, whatever its val mIoU)."""
    env = get_environment(session, env_id)
    return paging.of(version_rows(session, env, offset=paging.offset, limit=paging.limit + 1))


@router.post(
    "/environments/{env_id}/model-versions/{model_version_id}/activate", responses=QUEUE_FULL
)
def activate_model_version(
    env_id: IdPath,
    model_version_id: IdPath,
    session: SessionDep,
    runtime: RuntimeDep,
    who: Operator,
) -> ModelActivationOut:
    """Make a stored version the area's current model: an earlier one rolls back, a later
    one rolls forward. The maps are rebuilt with it (a `rebuild_maps` job, its id in
    `job_id`) and the change is recorded (`GET .../model-activations`, `ipp history`).
    404: no such version; 422: a version of another area; 409: it is current already (the
    request changes nothing), or its checkpoint file is gone."""
    env = get_environment(session, env_id, for_update=True)
    activation = activate_version(
        session,
        env,
        model_version_id,
        principal_id=who.id,
    )
    (row,) = activation_rows(session, env.id, activation_id=activation.id)
    return row


@router.get("/environments/{env_id}/model-activations", responses=PAGE_RESPONSES)
def list_model_activations(
    env_id: IdPath, paging: PageDep, session: ReadSessionDep, _who: AnyRole
) -> list[ModelActivationOut]:
    """Which version became current when and why (promoted / rollback / activate), by
    whom, oldest first."""
    env = get_environment(session, env_id)
    rows = activation_rows(session, env.id, offset=paging.offset, limit=paging.limit + 1)
    return paging.of(rows)
