"""What each job kind does: train (fit → evaluate → promote), rebuild_maps, pretrain.

Each function runs in a worker's job process; the database is touched in short
transactions, and every result is written in one transaction at the end, so a crash at
any point leaves the previous model current and loses no label, frame or metric.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from service.area_maps import fuse_stored_frames, new_area_map, snapshot
from service.db import unit_of_work
from service.images import decode_label_png, decode_rgb_png
from service.labels import pseudo_spec, render_pseudo_labels, store_pseudo_labels
from service.learning.data import LabelledImage
from service.learning.train import EvalResult, TrainConfig, evaluate, fit
from service.models import (
    Environment,
    Evaluation,
    EvaluationImage,
    Frame,
    Job,
    LabelTask,
    Mission,
    ModelVersion,
    PixelQuery,
    PseudoLabel,
)
from service.perception.registry import initial_model, load_checkpoint, save_checkpoint
from service.profiles import Profile
from service.settings import Settings

log = logging.getLogger(__name__)

Progress = Callable[[dict[str, Any]], None]


class JobCancelled(Exception):
    """Raised from a progress callback when the job was cancelled."""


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
        "accelerator": settings.train_accelerator,
        "devices": devices,
        "strategy": settings.train_strategy,
        "precision": settings.train_precision,
        "seed": seed,
        "log_dir": log_dir,
    }
    values.update(overrides)
    return TrainConfig.model_validate(values)


# --- training data from the database ------------------------------------------------------


def human_images(session: Session, env: Environment) -> tuple[list[LabelledImage], int]:
    """Every finished labelling task of the area as a sparse (or dense) mask, void elsewhere."""
    tasks = session.execute(
        select(LabelTask.id, LabelTask.kind, LabelTask.mask_png, Frame.image_png)
        .join(Frame, LabelTask.frame_id == Frame.id)
        .join(Mission, LabelTask.mission_id == Mission.id)
        .where(Mission.environment_id == env.id, LabelTask.status == "done")
        .order_by(LabelTask.id)
    ).all()
    images, pixels = [], 0
    for task_id, kind, mask_png, image_png in tasks:
        rgb = decode_rgb_png(image_png)
        if kind == "dense":
            if mask_png is None:
                continue
            mask = decode_label_png(mask_png)
        else:
            answers = session.execute(
                select(PixelQuery.row, PixelQuery.col, PixelQuery.class_id).where(
                    PixelQuery.task_id == task_id, PixelQuery.class_id.is_not(None)
                )
            ).all()
            mask = np.full(rgb.shape[:2], env.void_id, np.uint8)
            if answers:
                a = np.asarray(answers, np.int64)
                mask[a[:, 0], a[:, 1]] = a[:, 2]
        labelled = int(np.count_nonzero(mask != env.void_id))
        if labelled:
            images.append(LabelledImage(rgb=rgb, mask=mask, source="human"))
            pixels += labelled
    return images, pixels


def pseudo_images(session: Session, env: Environment) -> tuple[list[LabelledImage], int]:
    """The newest pseudo labels of every in-between frame of the area."""
    newest = (
        select(func.max(PseudoLabel.id))
        .join(Frame, PseudoLabel.frame_id == Frame.id)
        .join(Mission, Frame.mission_id == Mission.id)
        .where(Mission.environment_id == env.id)
        .group_by(PseudoLabel.frame_id)
    )
    rows = session.execute(
        select(PseudoLabel.pixels, Frame.image_png)
        .join(Frame, PseudoLabel.frame_id == Frame.id)
        .where(PseudoLabel.id.in_(newest), PseudoLabel.count > 0)
        .order_by(PseudoLabel.frame_id)
    ).all()
    images, pixels = [], 0
    for labelled, image_png in rows:
        rgb = decode_rgb_png(image_png)
        mask = np.full(rgb.shape[:2], env.void_id, np.uint8)
        a = np.asarray(labelled, np.int64).reshape(-1, 3)
        a = a[a[:, 2] != env.void_id]
        mask[a[:, 0], a[:, 1]] = a[:, 2]
        images.append(LabelledImage(rgb=rgb, mask=mask, source="pseudo"))
        pixels += len(a)
    return images, pixels


def evaluation_images(session: Session, env_id: int, split: str) -> list[LabelledImage]:
    rows = session.execute(
        select(EvaluationImage.image_png, EvaluationImage.labels_png)
        .where(EvaluationImage.environment_id == env_id, EvaluationImage.split == split)
        .order_by(EvaluationImage.id)
    ).all()
    return [
        LabelledImage(rgb=decode_rgb_png(i), mask=decode_label_png(m), source="human")
        for i, m in rows
    ]


# --- model versions -----------------------------------------------------------------------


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


def _init_checkpoint(session: Session, settings: Settings, env: Environment) -> Path | None:
    model_id = (
        env.pretrained_model_id
        if settings.retrain_from == "pretrained"
        else (env.current_model_id or env.pretrained_model_id)
    )
    if model_id is None:
        return None
    version = session.get(ModelVersion, model_id)
    return Path(version.checkpoint_path) if version is not None else None


# --- the job kinds ------------------------------------------------------------------------


def run_train(
    settings: Settings,
    profile: Profile,
    sessions: sessionmaker[Session],
    job: Job,
    progress: Progress,
) -> dict[str, Any]:
    """Fit on every human label and the current pseudo labels, evaluate on the test images,
    promote the new version and queue the map rebuild — all results in one transaction."""
    with sessions() as session:
        env = session.get(Environment, job.environment_id)
        assert env is not None
        humans, human_pixels = human_images(session, env)
        pseudos, pseudo_pixels = pseudo_images(session, env)
        val = evaluation_images(session, env.id, "val")
        test = evaluation_images(session, env.id, "test")
        init = _init_checkpoint(session, settings, env)
        parent_id = env.current_model_id
    if not humans and not pseudos:
        raise ValueError(f"environment {env.id} has no labelled pixels to train on yet")
    out_dir = settings.runs_dir / f"job-{job.id}-attempt-{job.attempts}"
    config = train_config(settings, profile, env, seed=job.id, log_dir=out_dir / "logs")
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
    scores: EvalResult | None = None
    if test:
        scores = evaluate(
            checkpoint_or_module=result.checkpoint_path,
            images=test,
            num_classes=len(env.classes),
            void_id=env.void_id,
            batch_size=profile.batch_size,
        )
    with unit_of_work(sessions) as session:
        env = session.get(Environment, job.environment_id, with_for_update=True)
        assert env is not None
        row = store_model_version(
            session,
            settings,
            env,
            result.checkpoint_path,
            width=profile.model_width,
            job_id=job.id,
            val_miou=result.best_val_miou,
            parent_id=parent_id,
        )
        env.current_model_id = row.id
        if scores is not None:
            session.add(
                Evaluation(
                    environment_id=env.id,
                    mission_id=job.mission_id,
                    model_version_id=row.id,
                    job_id=job.id,
                    miou=scores.miou,
                    accuracy=scores.accuracy,
                    per_class_iou={str(k): v for k, v in scores.per_class_iou.items()},
                    human_pixels=human_pixels,
                    pseudo_pixels=pseudo_pixels,
                    human_images=len(humans),
                    pseudo_images=len(pseudos),
                )
            )
        from service.jobs.queue import enqueue

        enqueue(
            session,
            kind="rebuild_maps",
            environment_id=env.id,
            mission_id=job.mission_id,
            payload={"model_version_id": row.id},
            max_attempts=settings.job_max_attempts,
        )
    return {
        "model_version": row.version,
        "model_version_id": row.id,
        "best_val_miou": result.best_val_miou,
        "epochs": result.epochs_run,
        "test_miou": scores.miou if scores else None,
        "test_accuracy": scores.accuracy if scores else None,
        "human_pixels": human_pixels,
        "pseudo_pixels": pseudo_pixels,
    }


def run_rebuild_maps(
    settings: Settings,
    profile: Profile,
    sessions: sessionmaker[Session],
    job: Job,
    progress: Progress,
) -> dict[str, Any]:
    """Recompute the maps from every stored frame with the new model (the informed prior for
    the next mission), re-render the pseudo labels from them, and finish the mission."""
    with sessions() as session:
        env = session.get(Environment, job.environment_id)
        assert env is not None
        model_id = env.current_model_id
        version = session.get(ModelVersion, model_id) if model_id is not None else None
        mission = (
            session.get(Mission, job.mission_id)
            if job.mission_id
            else session.scalar(
                select(Mission).where(Mission.environment_id == env.id).order_by(Mission.id.desc())
            )
        )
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
    with unit_of_work(sessions) as session:
        if mission is not None:
            session.add(snapshot(area, mission_id=mission.id, kind="rebuild"))
            store_pseudo_labels(
                session,
                pseudo,
                model_version_id=model_id,
                after_mission_id=mission.id,
                strategy=mission.pseudo_strategy,
            )
            live = session.get(Mission, mission.id, with_for_update=True)
            if live is not None and live.status == "training":
                live.status = "done"
    return {"frames": fused, "pseudo_frames": len(pseudo)}


def pretrain_cache_key(profile: Profile, num_classes: int, init: str) -> str:
    fields = {
        k: getattr(profile, k)
        for k in (
            "world_size_px",
            "resolution_m",
            "source_seed",
            "camera_px",
            "model_width",
            "dropout_p",
            "pretrain_steps",
            "pretrain_lr",
            "batch_size",
        )
    }
    fields.update(num_classes=num_classes, init=init, v=1)
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


def pretrained_checkpoint(
    settings: Settings, profile: Profile, num_classes: int, init: str, progress: Progress
) -> Path:
    """A checkpoint trained densely on a synthetic source-style world (or a random init),
    cached by its configuration so a demo pretrains once."""
    cached = (
        settings.cache_dir.expanduser() / f"pretrained-{profile.name}-{init}-"
        f"{pretrain_cache_key(profile, num_classes, init)}.ckpt"
    )
    if cached.exists():
        return cached
    cached.parent.mkdir(parents=True, exist_ok=True)
    partial = cached.with_suffix(".partial")
    if init == "random":
        save_checkpoint(
            initial_model(
                profile.model_width, num_classes, profile.dropout_p, seed=profile.source_seed
            ),
            partial,
        )
    else:
        from service.learning.source import source_training_set

        train, val = source_training_set(profile)
        out_dir = settings.runs_dir / f"pretrain-{profile.name}"
        config = TrainConfig(
            width=profile.model_width,
            num_classes=num_classes,
            dropout_p=profile.dropout_p,
            batch_size=profile.batch_size,
            # Whole epochs (so each ends with a validation) adding up to pretrain_steps.
            max_epochs=max(
                1, math.ceil(profile.pretrain_steps / math.ceil(len(train) / profile.batch_size))
            ),
            patience=10_000,
            lr=profile.pretrain_lr,
            seed=profile.source_seed,
            accelerator=settings.train_accelerator,
            precision=settings.train_precision,
            log_dir=out_dir / "logs",
        )
        result = fit(
            config=config,
            train=train,
            val=val,
            init_checkpoint=None,
            out_dir=out_dir,
            progress=lambda e, m: progress({"stage": "pretraining", "epoch": e, "val_miou": m}),
        )
        shutil.copyfile(result.checkpoint_path, partial)
    partial.replace(cached)  # atomic: a crash never leaves a half-written cache entry
    return cached


def run_pretrain(
    settings: Settings,
    profile: Profile,
    sessions: sessionmaker[Session],
    job: Job,
    progress: Progress,
) -> dict[str, Any]:
    """Model version 0 of an area: pretrained on the source world (or random init)."""
    init = str(job.payload.get("init", "source"))
    with sessions() as session:
        env = session.get(Environment, job.environment_id)
        assert env is not None
        num_classes = len(env.classes)
        test = evaluation_images(session, env.id, "test")
    checkpoint = pretrained_checkpoint(settings, profile, num_classes, init, progress)
    # The starting point of the history: what the model scores before any mission.
    scores = None
    if test:
        progress({"stage": "evaluating"})
        scores = evaluate(
            checkpoint_or_module=checkpoint,
            images=test,
            num_classes=num_classes,
            void_id=env.void_id,
            batch_size=profile.batch_size,
        )
    with unit_of_work(sessions) as session:
        env = session.get(Environment, job.environment_id, with_for_update=True)
        assert env is not None
        row = store_model_version(
            session,
            settings,
            env,
            checkpoint,
            width=profile.model_width,
            job_id=job.id,
            val_miou=None,
            parent_id=None,
        )
        env.pretrained_model_id = row.id
        env.current_model_id = row.id
        if scores is not None:
            session.add(
                Evaluation(
                    environment_id=env.id,
                    mission_id=None,
                    model_version_id=row.id,
                    job_id=job.id,
                    miou=scores.miou,
                    accuracy=scores.accuracy,
                    per_class_iou={str(k): v for k, v in scores.per_class_iou.items()},
                    human_pixels=0,
                    pseudo_pixels=0,
                    human_images=0,
                    pseudo_images=0,
                )
            )
    return {
        "model_version": row.version,
        "model_version_id": row.id,
        "init": init,
        "checkpoint": str(checkpoint),
        "test_miou": scores.miou if scores else None,
    }


HANDLERS = {"train": run_train, "rebuild_maps": run_rebuild_maps, "pretrain": run_pretrain}
