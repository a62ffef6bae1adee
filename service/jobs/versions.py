"""Model versions: numbered per area, checkpoints copied under the data dir."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from sqlalchemy import func, select
from sqlalchemy.orm import Session, aliased, sessionmaker

from service.core.db import retry_transaction
from service.core.errors import Conflict, NotFound, Unprocessable
from service.core.events import record_event
from service.core.models import (
    Environment,
    Evaluation,
    Job,
    Mission,
    ModelActivation,
    ModelVersion,
)
from service.core.queue import enqueue
from service.core.schemas import ModelVersionOut, from_row
from service.core.settings import Settings
from service.learning.data import LabelledImage
from service.learning.evaluation import EvalResult, evaluate
from service.profiles import Profile

Progress = Callable[[dict[str, Any]], None]


class JobCancelled(Exception):
    """Raised from a progress callback (or a completion's hold) when the job was cancelled or
    is no longer this attempt's."""


class JobRun(NamedTuple):
    """What every job handler is given: the service's settings, the run profile, the
    database, its job row (detached) and the progress callback (raises when cancelled)."""

    settings: Settings
    profile: Profile
    sessions: sessionmaker[Session]
    job: Job
    progress: Progress


def store_model_version(
    session: Session,
    settings: Settings,
    env: Environment,
    checkpoint: Path,
    *,
    width: str,
    job_id: int | None,
    val_miou: float | None,
    parent_id: int | None,
) -> ModelVersion:
    version = (
        session.scalar(
            select(func.max(ModelVersion.version)).where(ModelVersion.environment_id == env.id)
        )
        or 0
    ) + (0 if env.pretrained_model_id is None and env.current_model_id is None else 1)
    target = settings.checkpoints_dir / f"env{env.id}-v{version}-{checkpoint.stem}.ckpt"
    target.parent.mkdir(parents=True, exist_ok=True)
    if checkpoint.resolve() != target.resolve():
        shutil.copyfile(checkpoint, target)
    row = ModelVersion(
        environment_id=env.id,
        version=version,
        parent_id=parent_id,
        checkpoint_path=str(target),
        width=width,
        job_id=job_id,
        val_miou=val_miou,
    )
    session.add(row)
    session.flush()
    return row


def promotion(job: Job | None, mission_index: int | None) -> tuple[str, str]:
    """Why a version became current when it was made, as (rule, sentence). The rule is
    :func:`evaluate_and_promote`'s: a training's model is always promoted, never gated on
    its val mIoU, since it is the only model that has seen the newest labels (so a version
    may be current with a lower val mIoU than its parent)."""
    if job is None:
        return "stored", "stored without a job"
    if job.kind == "pretrain":
        init = job.payload.get("init", "dataset")
        made = "pretrained on a labelled dataset" if init == "dataset" else "random init"
        return "pretrained", f"{made}: the area's starting model"
    after = f"after mission {mission_index}" if mission_index is not None else "by hand"
    return "newest_labels", (
        f"trained {after} on every label so far; a training's model always replaces the "
        "current one, whatever its val mIoU, as the only one that has seen the newest labels"
    )


def version_rows(
    session: Session, env: Environment, *, offset: int = 0, limit: int | None = None
) -> list[ModelVersionOut]:
    """The area's versions, oldest first, each with its parent's number and why it was
    promoted."""
    parent = aliased(ModelVersion)
    query = (
        select(ModelVersion, parent.version, Job, Mission.index)
        .outerjoin(parent, ModelVersion.parent_id == parent.id)
        .outerjoin(Job, ModelVersion.job_id == Job.id)
        .outerjoin(Mission, Job.mission_id == Mission.id)
        .where(ModelVersion.environment_id == env.id)
        .order_by(ModelVersion.id)
        .offset(offset)
    )
    if limit is not None:
        query = query.limit(limit)
    out = []
    for row, parent_version, job, mission_index in session.execute(query).all():
        rule, because = promotion(job, mission_index)
        out.append(
            from_row(
                ModelVersionOut,
                row,
                current=row.id == env.current_model_id,
                parent_version=parent_version,
                promotion_rule=rule,
                promoted_because=because,
            )
        )
    return out


def activate_version(
    session: Session,
    env: Environment,
    model_version_id: int,
    *,
    principal_id: int,
) -> ModelActivation:
    """Make a stored version of ``env`` (locked by the caller) its current model: an
    earlier one is a rollback, a later one is ``activate``. Queues the ``rebuild_maps`` job
    the promotion after a training queues, so the maps (and the pseudo labels the next
    training reads) are made with it; the activation row is written in the same transaction.
    404: unknown id; 422: a version of another area; 409: it is current already, or its
    checkpoint is gone (the runtime could not load it)."""
    version = session.get(ModelVersion, model_version_id)
    if version is None:
        raise NotFound(f"Model version {model_version_id} does not exist.")
    if version.environment_id != env.id:
        raise Unprocessable(
            f"Model version {model_version_id} belongs to environment "
            f"{version.environment_id}, not to environment {env.id}."
        )
    if env.current_model_id == version.id:
        raise Conflict(
            f"Model version {model_version_id} (v{version.version}) is the current model "
            f"of environment {env.id} already."
        )
    if not Path(version.checkpoint_path).is_file():
        raise Conflict(
            f"The checkpoint of model version {model_version_id} (v{version.version}) is "
            f"missing ({version.checkpoint_path}); it can't be served."
        )
    previous = session.get(ModelVersion, env.current_model_id) if env.current_model_id else None
    reason = (
        "rollback" if previous is not None and version.version < previous.version else "activate"
    )
    activation = ModelActivation(
        environment_id=env.id,
        model_version_id=version.id,
        previous_model_version_id=env.current_model_id,
        reason=reason,
        principal_id=principal_id,
    )
    session.add(activation)
    session.flush()
    rebuild = enqueue(
        session,
        kind="rebuild_maps",
        environment_id=env.id,
        mission_id=None,
        payload={"model_version_id": version.id, "activation_id": activation.id},
        requested=True,
    )
    activation.job_id = rebuild.id
    env.current_model_id = version.id
    record_event(
        session,
        kind="model.activated",
        environment_id=env.id,
        model_version_id=version.id,
        version=version.version,
        previous_model_version_id=activation.previous_model_version_id,
        reason=reason,
        job_id=rebuild.id,
    )
    session.flush()
    return activation


def init_checkpoint(session: Session, settings: Settings, env: Environment) -> Path | None:
    model_id = (
        env.pretrained_model_id
        if settings.retrain_from == "pretrained"
        else (env.current_model_id or env.pretrained_model_id)
    )
    if model_id is None:
        return None
    version = session.get(ModelVersion, model_id)
    return Path(version.checkpoint_path) if version is not None else None


def evaluation_row(
    scores: EvalResult,
    *,
    environment_id: int,
    mission_id: int | None,
    model_version_id: int,
    job_id: int,
    human_pixels: int = 0,
    pseudo_pixels: int = 0,
    human_images: int = 0,
    pseudo_images: int = 0,
) -> Evaluation:
    """One history entry: the test scores of a model version and the labels it used."""
    return Evaluation(
        environment_id=environment_id,
        mission_id=mission_id,
        model_version_id=model_version_id,
        job_id=job_id,
        miou=scores.miou,
        accuracy=scores.accuracy,
        per_class_iou={str(k): v for k, v in scores.per_class_iou.items()},
        human_pixels=human_pixels,
        pseudo_pixels=pseudo_pixels,
        human_images=human_images,
        pseudo_images=pseudo_images,
        miou_ci_low=scores.miou_ci[0] if scores.miou_ci else None,
        miou_ci_high=scores.miou_ci[1] if scores.miou_ci else None,
        test_images=(
            len(scores.per_image_confusion) if scores.per_image_confusion is not None else None
        ),
    )


@dataclass(frozen=True)
class LabelsUsed:
    """What a model version was trained on, for its history entry."""

    human_pixels: int = 0
    pseudo_pixels: int = 0
    human_images: int = 0
    pseudo_images: int = 0


@dataclass(frozen=True)
class Promoted:
    version: int
    model_version_id: int
    scores: EvalResult | None


def evaluate_and_promote(
    run: JobRun,
    env: Environment,
    checkpoint: Path,
    *,
    test: list[LabelledImage],
    val_miou: float | None,
    parent_id: int | None,
    labels: LabelsUsed,
    pretrained: bool = False,
    then: Callable[[Session, ModelVersion], None] | None = None,
) -> Promoted:
    """Evaluate a checkpoint on the test images, store it as the area's next model version,
    make it current (and the pretrained one, for version 0) and record its scores — all in
    one transaction, with ``then`` for the caller's own rows, so a crash changes nothing."""
    settings, profile, sessions, job, _ = run
    scores = None
    if test:
        scores = evaluate(
            checkpoint_or_module=checkpoint,
            images=test,
            num_classes=len(env.classes),
            void_id=env.void_id,
            batch_size=profile.batch_size,
            mc_samples=profile.test_mc_samples,
        )

    def promote(session: Session) -> Promoted:
        locked = session.get(Environment, env.id, with_for_update=True)
        assert locked is not None
        row = store_model_version(
            session,
            settings,
            locked,
            checkpoint,
            width=profile.model_width,
            job_id=job.id,
            val_miou=val_miou,
            parent_id=parent_id,
        )
        session.add(
            ModelActivation(
                environment_id=locked.id,
                model_version_id=row.id,
                previous_model_version_id=locked.current_model_id,
                reason="promoted",
                job_id=job.id,
            )
        )
        locked.current_model_id = row.id
        if pretrained:
            locked.pretrained_model_id = row.id
        if scores is not None:
            session.add(
                evaluation_row(
                    scores,
                    environment_id=locked.id,
                    mission_id=job.mission_id,
                    model_version_id=row.id,
                    job_id=job.id,
                    **vars(labels),
                )
            )
        record_event(
            session,
            kind="model.promoted",
            environment_id=locked.id,
            model_version_id=row.id,
            version=row.version,
            val_miou=val_miou,
            job_id=job.id,
        )
        if then is not None:
            then(session, row)
        return Promoted(row.version, row.id, scores)

    # Retried on a busy database: a failed attempt stored nothing (one transaction).
    return retry_transaction(sessions, promote, what=f"promoting the model of job {job.id}")
