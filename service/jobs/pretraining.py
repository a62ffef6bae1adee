"""Model version 0 of an area: pretrained on a labelled dataset (the paper's Cityscapes
weights; any folder of RGB and label PNGs, see service.learning.datasets), or a random
initialisation; cached by the dataset's content and the training configuration. A dataset
with a class table of its own pretrains on its classes, and the area's model gets a head
re-initialised for the area's classes but where a dataset class maps to one
(service.learning.transfer)."""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import time
from pathlib import Path
from typing import Any

from service.core.errors import Unprocessable
from service.core.models import Environment
from service.core.settings import Settings
from service.jobs.training_data import evaluation_images
from service.jobs.versions import JobRun, LabelsUsed, Progress, evaluate_and_promote
from service.learning.datasets import (
    DatasetError,
    LabelledDataset,
    read_class_table,
    read_dataset,
)
from service.learning.train import TrainConfig, fit
from service.learning.transfer import HeadTransfer, map_classes, transfer_head
from service.perception.registry import initial_model, load_checkpoint, save_checkpoint
from service.profiles import Profile

INITS = ("dataset", "random")


def uploaded_dataset_dir(settings: Settings, env_id: int) -> Path:
    """Where ``POST /environments/{id}/pretraining-images`` stores an area's dataset, in the
    layout :func:`read_dataset` reads (``train|val/images|labels/NAME.png``)."""
    return settings.data_dir / "pretraining" / f"env-{env_id}"


def pretrain_cache_key(
    profile: Profile,
    num_classes: int,
    init: str,
    dataset_hash: str | None,
    class_table: str | None = None,
) -> str:
    fields: dict[str, Any] = {
        k: getattr(profile, k)
        for k in (
            "source_seed",
            "model_width",
            "dropout_p",
            "pretrain_steps",
            "pretrain_lr",
            "batch_size",
            "pretrain_eval_every",
            "pretrain_patience",
            "pretrain_min_steps",
            "val_smoothing",
        )
    }
    # v: the fit itself changed (4: the steps bound it whatever the dataset size).
    fields.update(num_classes=num_classes, init=init, dataset=dataset_hash, v=4)
    if class_table is not None:  # the dataset's own taxonomy (absent: the keys stay as they were)
        fields["class_table"] = class_table
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


def pretrain_config(
    settings: Settings,
    profile: Profile,
    num_classes: int,
    n_train: int,
    out_dir: Path,
    void_id: int = 0,
) -> TrainConfig:
    """The pretraining fit: at most ``pretrain_steps`` optimizer steps whatever the dataset's
    size (the one-cycle schedule spans them), validating every ``pretrain_eval_every`` steps,
    or once an epoch (0) — where the steps end inside the first epoch, at their last step."""
    batches_per_epoch = math.ceil(n_train / profile.batch_size)
    steps = profile.pretrain_steps
    every = profile.pretrain_eval_every or (steps if steps < batches_per_epoch else None)
    return TrainConfig(
        width=profile.model_width,
        num_classes=num_classes,
        void_id=void_id,
        dropout_p=profile.dropout_p,
        batch_size=profile.batch_size,
        max_epochs=max(1, math.ceil(steps / batches_per_epoch)),
        max_steps=steps,
        val_every_steps=min(every, steps) if every else None,
        progress_every_steps=5,  # the step rate for the demo's estimate, between validations
        # Patience in validations on the val crops' (smoothed) mIoU: the plateau stops it.
        patience=profile.pretrain_patience,
        min_steps=profile.pretrain_min_steps,
        val_smoothing=profile.val_smoothing,
        lr=profile.pretrain_lr,
        seed=profile.source_seed,
        accelerator=settings.train_accelerator,
        precision=settings.train_precision,
        log_dir=out_dir / "logs",
    )


def _fit_dataset(
    settings: Settings,
    profile: Profile,
    num_classes: int,
    data: LabelledDataset,
    out_dir: Path,
    progress: Progress,
    void_id: int = 0,
) -> Path:
    batches_per_epoch = math.ceil(len(data.train) / profile.batch_size)
    config = pretrain_config(settings, profile, num_classes, len(data.train), out_dir, void_id)
    every = config.val_every_steps
    started = time.monotonic()
    max_steps = config.max_steps

    max_epochs = math.ceil(max_steps / batches_per_epoch)

    def report(at: int, val_miou: float | None) -> None:
        step = at if every else (at + 1) * batches_per_epoch
        progress(
            {
                "stage": "pretraining",
                "step": step,
                "max_steps": max_steps,
                # the epoch of its last step, from 0 (step 450 of 450 is in the last one)
                "epoch": max(step - 1, 0) // batches_per_epoch,
                "max_epochs": max_epochs,
                "val_miou": val_miou,
                "elapsed_s": round(time.monotonic() - started, 2),
            }
        )

    progress({"stage": "pretraining", "step": 0, "max_steps": max_steps, "elapsed_s": 0.0})
    result = fit(
        config=config,
        train=data.train,
        val=data.val,
        init_checkpoint=None,
        out_dir=out_dir,
        progress=report,
    )
    return result.checkpoint_path


def pretrained_checkpoint(
    settings: Settings,
    profile: Profile,
    env: Environment,
    init: str,
    dataset: Path | None,
    progress: Progress,
) -> tuple[Path, HeadTransfer | None]:
    """A checkpoint for the area trained densely on ``dataset`` (or a random init), cached by
    the dataset's content and the configuration so the same data pretrains once; with the
    head transfer where the dataset has a class table of its own."""
    area_ids = {int(c["id"]) for c in env.classes}
    data, table, transfer = None, None, None
    if init == "dataset":
        if dataset is None:
            raise Unprocessable("pretraining with init 'dataset' needs a dataset folder")
        try:
            table = read_class_table(dataset)
            # Before the fit: a table that names a class the area lacks fails at once.
            transfer = map_classes(table, env.classes, env.void_id) if table else None
            data = read_dataset(dataset, table.label_ids if table else area_ids)
        except DatasetError as exc:
            raise Unprocessable(str(exc)) from exc
    num_classes = table.num_classes if table else len(env.classes)
    key = pretrain_cache_key(
        profile,
        num_classes,
        init,
        data.content_hash if data else None,
        table.fingerprint() if table else None,
    )
    cached = settings.cache_dir.expanduser() / f"pretrained-{profile.name}-{init}-{key}.ckpt"
    if not cached.exists():
        cached.parent.mkdir(parents=True, exist_ok=True)
        partial = cached.with_suffix(".partial")
        if data is None:
            model = initial_model(
                profile.model_width, num_classes, profile.dropout_p, seed=profile.source_seed
            )
            save_checkpoint(model, partial)
        else:
            # One run folder per cache entry: another dataset never finds its checkpoints.
            out_dir = settings.runs_dir / f"pretrain-{profile.name}-{key}"
            void_id = table.void_id if table else 0
            trained = _fit_dataset(settings, profile, num_classes, data, out_dir, progress, void_id)
            shutil.copyfile(trained, partial)
        partial.replace(cached)  # atomic: a crash never leaves a half-written cache entry
    if transfer is None:
        return cached, None
    return _for_the_area(profile, env, cached, transfer), transfer


def _for_the_area(
    profile: Profile, env: Environment, pretrained: Path, transfer: HeadTransfer
) -> Path:
    """The pretrained network with a head for the area's classes, cached beside it by the
    area's classes and which dataset class each head row comes from."""
    made_of = json.dumps([env.classes, sorted(transfer.rows.items())], sort_keys=True)
    adapted = pretrained.with_name(
        f"{pretrained.stem}-area-{hashlib.sha256(made_of.encode()).hexdigest()[:12]}.ckpt"
    )
    if adapted.exists():
        return adapted
    target = initial_model(
        profile.model_width, len(env.classes), profile.dropout_p, seed=profile.source_seed
    )
    transfer_head(load_checkpoint(pretrained), target, transfer.rows)
    partial = adapted.with_suffix(".partial")
    save_checkpoint(target, partial)
    partial.replace(adapted)
    return adapted


def run_pretrain(run: JobRun) -> dict[str, Any]:
    """Model version 0 of an area: pretrained on a dataset (or random init). The payload
    names ``init`` and, for a dataset, its folder (default: the area's uploaded one)."""
    settings, profile, sessions, job, progress = run
    init = str(job.payload.get("init", "dataset"))
    if init not in INITS:
        raise Unprocessable(f"pretraining init {init!r} is not one of {list(INITS)}")
    folder = job.payload.get("dataset")
    dataset = Path(folder) if folder else uploaded_dataset_dir(settings, job.environment_id)
    with sessions() as session:
        env = session.get(Environment, job.environment_id)
        assert env is not None
        test = evaluation_images(session, env.id, "test")
        session.expunge(env)
    checkpoint, transfer = pretrained_checkpoint(settings, profile, env, init, dataset, progress)
    # The starting point of the history: what the model scores before any mission.
    progress({"stage": "evaluating"})
    promoted = evaluate_and_promote(
        run,
        env,
        checkpoint,
        test=test,
        val_miou=None,
        parent_id=None,
        labels=LabelsUsed(),
        pretrained=True,
    )
    return {
        "model_version": promoted.version,
        "model_version_id": promoted.model_version_id,
        "init": init,
        "dataset": str(dataset) if init == "dataset" else None,
        "checkpoint": str(checkpoint),
        "test_miou": promoted.scores.miou if promoted.scores else None,
        # The dataset's own taxonomy: which head rows came from it, which are new.
        "classes": transfer.as_json() if transfer else None,
    }
