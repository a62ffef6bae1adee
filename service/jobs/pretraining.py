"""Model version 0 of an area: pretrained on a synthetic source-style world (standing in
for the paper's Cityscapes weights), or a random initialisation; cached by configuration."""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from service.core.db import unit_of_work
from service.core.models import Environment, Job
from service.core.settings import Settings
from service.jobs.training_data import evaluation_images
from service.jobs.versions import Progress, evaluation_row, store_model_version
from service.learning.train import TrainConfig, evaluate, fit
from service.perception.registry import initial_model, save_checkpoint
from service.profiles import Profile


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
                evaluation_row(
                    scores,
                    environment_id=env.id,
                    mission_id=None,
                    model_version_id=row.id,
                    job_id=job.id,
                )
            )
    return {
        "model_version": row.version,
        "model_version_id": row.id,
        "init": init,
        "checkpoint": str(checkpoint),
        "test_miou": scores.miou if scores else None,
    }
