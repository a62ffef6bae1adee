"""What each job kind does: train (fit → evaluate → promote), rebuild_maps, pretrain, complete.

Each function runs in a worker's job process; the database is touched in short
transactions, and every result is written in one transaction at the end, so a crash at
any point leaves the previous model current and loses no label, frame or metric.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from service.core.db import read_only, unit_of_work
from service.core.events import record_event
from service.core.lifecycle import MissionStatus, move_mission
from service.core.models import Environment, Job, Mission, ModelVersion
from service.core.queue import enqueue
from service.core.settings import Settings
from service.jobs.completion import run_complete
from service.jobs.pretraining import run_pretrain
from service.jobs.training_data import evaluation_images, human_images, pseudo_images
from service.jobs.versions import (
    JobRun,
    LabelsUsed,
    evaluate_and_promote,
    init_checkpoint,
)
from service.labels.after_flight import pseudo_chunks
from service.labels.pseudo import pseudo_spec, render_pseudo_labels, store_pseudo_labels
from service.learning.data import resize_labelled
from service.learning.train import TrainConfig, fit
from service.maps.area import REBUILD, fuse_stored_frames, new_area_map, snapshot
from service.perception.registry import initial_model, load_checkpoint
from service.profiles import Profile

log = logging.getLogger(__name__)


def training_seed(job_id: int, mission_seed: int) -> int:
    """The re-training's seed (weights' dropout, batches, augmentation): from the job and the
    mission's seed, so repeats of a campaign (other mission seeds, same job ids in a fresh
    database) also differ in training, the largest source of their spread."""
    return int(np.random.SeedSequence([job_id, mission_seed]).generate_state(1)[0] >> 1)


def train_config(
    settings: Settings,
    profile: Profile,
    env: Environment,
    seed: int,
    log_dir: Path,
    **overrides: Any,
) -> TrainConfig:
    devices: int | str = settings.train_devices
    if isinstance(devices, str) and devices.isdigit():
        devices = int(devices)
    values: dict[str, Any] = {
        "width": profile.model_width,
        "num_classes": len(env.classes),
        "dropout_p": profile.dropout_p,
        "void_id": env.void_id,
        "batch_size": profile.batch_size,
        "max_epochs": profile.max_epochs,
        "min_epochs": profile.min_epochs,
        "patience": max(1, profile.patience),
        "lr": profile.lr,
        "lr_initial": profile.lr_initial,
        "lr_final": profile.lr_final,
        "warmup_epochs": profile.warmup_epochs,
        "epoch": profile.epoch_over,
        "loss": profile.loss,
        "val_smoothing": profile.val_smoothing,
        "accelerator": settings.train_accelerator,
        "devices": devices,
        "strategy": settings.train_strategy,
        "precision": settings.train_precision,
        "seed": seed,
        "log_dir": log_dir,
    }
    values.update(overrides)
    return TrainConfig.model_validate(values)


# --- the job kinds ------------------------------------------------------------------------


def run_train(run: JobRun) -> dict[str, Any]:
    """Fit on every human label and the current pseudo labels, evaluate on the test images,
    promote the new version and queue the map rebuild — all results in one transaction."""
    settings, profile, sessions, job, progress = run
    with read_only(sessions) as session:
        env = session.get(Environment, job.environment_id)
        assert env is not None
        humans, human_pixels = human_images(session, env)
        pseudos, pseudo_pixels = pseudo_images(session, env)
        val = evaluation_images(session, env.id, "val")
        test = evaluation_images(session, env.id, "test")
        init = init_checkpoint(session, settings, env)
        parent_id = env.current_model_id
        mission_seed = (
            session.scalar(select(Mission.seed).where(Mission.id == job.mission_id))
            if job.mission_id is not None
            else None
        )
    if not humans and not pseudos:
        raise ValueError(f"environment {env.id} has no labelled pixels to train on yet")
    if profile.image_width_px is not None:  # the reference trains and tests at 344 px wide
        width = profile.image_width_px
        humans, pseudos, val, test = (
            [resize_labelled(image, width) for image in images]
            for images in (humans, pseudos, val, test)
        )
    out_dir = settings.runs_dir / f"job-{job.id}-attempt-{job.attempts}"
    seed = training_seed(job.id, mission_seed or 0)
    config = train_config(settings, profile, env, seed=seed, log_dir=out_dir / "logs")
    progress({"stage": "fitting", "human_images": len(humans), "pseudo_images": len(pseudos)})

    def on_epoch(epoch: int, val_miou: float | None) -> None:
        progress(
            {
                "stage": "fitting",
                "epoch": epoch,
                "val_miou": val_miou,
                "max_epochs": config.max_epochs,
            }
        )

    result = fit(
        config=config,
        train=[*humans, *pseudos],
        val=val,
        init_checkpoint=init,
        out_dir=out_dir,
        progress=on_epoch,
    )
    progress({"stage": "evaluating", "epochs": result.epochs_run})

    def queue_rebuild(session: Session, row: ModelVersion) -> None:
        enqueue(
            session,
            kind="rebuild_maps",
            environment_id=env.id,
            mission_id=job.mission_id,
            payload={"model_version_id": row.id},
        )

    labels = LabelsUsed(human_pixels, pseudo_pixels, len(humans), len(pseudos))
    promoted = evaluate_and_promote(
        run,
        env,
        result.checkpoint_path,
        test=test,
        val_miou=result.best_val_miou,
        parent_id=parent_id,
        labels=labels,
        then=queue_rebuild,
    )
    scores = promoted.scores
    return {
        "model_version": promoted.version,
        "model_version_id": promoted.model_version_id,
        "best_val_miou": result.best_val_miou,
        "epochs": result.epochs_run,
        "test_miou": scores.miou if scores else None,
        "test_accuracy": scores.accuracy if scores else None,
        "human_pixels": human_pixels,
        "pseudo_pixels": pseudo_pixels,
    }


def _superseded(session: Session, env_id: int, model_id: int | None) -> int | None:
    """The area's current model where it is no longer ``model_id`` (a later promotion or
    activation queued a rebuild of its own), else None. Takes the area's row in share mode
    (PostgreSQL), so no activation commits between this check and the caller's writes."""
    current = session.scalar(
        select(Environment.current_model_id)
        .where(Environment.id == env_id)
        .with_for_update(read=True)
    )
    return current if current != model_id else None


def run_rebuild_maps(run: JobRun) -> dict[str, Any]:
    """Recompute the maps from every stored frame with the model version the job was queued
    for (the informed prior for the next mission), re-render the pseudo labels from them, and
    finish the mission. A rebuild whose version is no longer the area's current model is
    superseded by the rebuild queued with the newer one: it stops, at its start or before
    any write, and never stores maps or pseudo labels over a newer version's."""
    _, profile, sessions, job, progress = run
    with read_only(sessions) as session:
        env = session.get(Environment, job.environment_id)
        assert env is not None
        queued_for = (job.payload or {}).get("model_version_id")
        model_id = int(queued_for) if queued_for is not None else env.current_model_id
        version = session.get(ModelVersion, model_id) if model_id is not None else None
        mission = (
            session.get(Mission, job.mission_id)
            if job.mission_id
            else session.scalar(
                select(Mission).where(Mission.environment_id == env.id).order_by(Mission.id.desc())
            )
        )
        newer = _superseded(session, env.id, model_id)
    # A rebuild after a training finishes the mission it trained on (a hand-queued run's:
    # the newest); one queued by an operator's activation must not end a training under way.
    after_training = not (job.payload or {}).get("activation_id")
    if newer is not None:
        return _skip_superseded(sessions, job, mission, model_id, newer, after_training)
    model = (
        load_checkpoint(version.checkpoint_path)
        if version is not None
        else initial_model(profile.model_width, len(env.classes), profile.dropout_p)
    )
    area = new_area_map(env, model_id)
    fused = fuse_stored_frames(
        sessions,
        env,
        area,
        model,
        profile.mc_samples,
        progress=lambda n: progress({"stage": "fusing", "frames": n}),
    )
    pseudo = render_pseudo_labels(sessions, env, area, pseudo_spec(mission)) if mission else []
    if mission is not None:
        # Bounded write transactions (no long hold of SQLite's write lock); a crash part-way
        # leaves extra rows that are harmless: training reads each frame's newest labels.
        for chunk in pseudo_chunks(pseudo):
            with unit_of_work(sessions) as session:
                newer = _superseded(session, env.id, model_id)
                if newer is not None:
                    break
                # Lock the mission before inserting rows that refer to it: on PostgreSQL
                # those inserts take a shared lock on it, and two rebuilds upgrading theirs
                # deadlock.
                session.get(Mission, mission.id, with_for_update=True)
                store_pseudo_labels(
                    session,
                    chunk,
                    model_version_id=model_id,
                    after_mission_id=mission.id,
                    strategy=mission.pseudo_strategy,
                )
        else:  # every chunk stored: the maps, unless superseded meanwhile
            with unit_of_work(sessions) as session:
                newer = _superseded(session, env.id, model_id)
                if newer is None:
                    # Locked before the snapshot refers to it (see the chunks above).
                    session.get(Mission, mission.id, with_for_update=True)
                    session.add(snapshot(area, mission_id=mission.id, kind=REBUILD))
                    record_event(
                        session,
                        kind="maps.rebuilt",
                        environment_id=env.id,
                        job_id=job.id,
                        model_version_id=model_id,
                        mission_id=mission.id,
                        frames=fused,
                    )
                    _finish_mission(session, mission.id, after_training)
        if newer is not None:
            return _skip_superseded(sessions, job, mission, model_id, newer, after_training)
    return {"frames": fused, "pseudo_frames": len(pseudo), "model_version_id": model_id}


def _finish_mission(session: Session, mission_id: int, after_training: bool) -> None:
    """The mission a rebuild after its training was for is done (locked, still 'training')."""
    live = session.get(Mission, mission_id, with_for_update=True)
    if after_training and live is not None and live.status == MissionStatus.TRAINING:
        move_mission(session, live, MissionStatus.DONE)


def _skip_superseded(
    sessions: sessionmaker[Session],
    job: Job,
    mission: Mission | None,
    model_id: int | None,
    newer: int,
    after_training: bool,
) -> dict[str, Any]:
    """End a superseded rebuild: nothing of its maps is stored; the mission it would have
    finished is finished (the newer version's rebuild makes its maps)."""
    with unit_of_work(sessions) as session:
        record_event(
            session,
            kind="maps.superseded",
            environment_id=job.environment_id,
            job_id=job.id,
            model_version_id=model_id,
            current_model_version_id=newer,
        )
        if mission is not None:
            _finish_mission(session, mission.id, after_training)
    return {"superseded": True, "model_version_id": model_id, "current_model_version_id": newer}


HANDLERS = {
    "train": run_train,
    "rebuild_maps": run_rebuild_maps,
    "pretrain": run_pretrain,
    "complete": run_complete,
}
