"""Fit and pretrain: labelled images in, the best checkpoint out.

``fit`` runs a Lightning ``Trainer`` (best checkpoint and early stopping on ``val/miou``);
evaluation lives in :mod:`service.learning.evaluation`.
A multi-device strategy re-executes the calling script (DDP), so run ``fit`` with several
devices from its own process, never inside the web server.
"""

from __future__ import annotations

import importlib.util
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback, EarlyStopping, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger, Logger, TensorBoardLogger
from pydantic import BaseModel, ConfigDict, Field

from service.learning.data import (
    EpochMode,
    LabelledImage,
    SegmentationDataModule,
)
from service.learning.module import LossMode, SegmentationModule

__all__ = [
    "FitResult",
    "TrainConfig",
    "fit",
    "mc_dropout_weight_decay",
    "pretrain",
]

log = logging.getLogger(__name__)

Progress = Callable[[int, float | None], None]


class TrainConfig(BaseModel):
    """Everything a (re-)training run needs; the Trainer's device settings pass through as is."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    width: Literal["full", "lite", "tiny"] = "full"
    num_classes: int = Field(7, ge=2)
    dropout_p: float = Field(0.5, ge=0.0, lt=1.0)
    void_id: int = Field(0, ge=0)
    batch_size: int = Field(8, ge=1)
    n_pseudo: int | None = Field(None, ge=1, description="pseudo images per mixed batch")
    max_epochs: int = Field(50, ge=1)
    min_epochs: int = Field(1, ge=0)
    patience: int = Field(
        10, ge=1, description="validation epochs without mIoU gain, counted after the warm-up"
    )
    lr: float = Field(1e-3, gt=0.0, description="maximum of the one-cycle schedule")
    lr_initial: float | None = Field(None, gt=0.0, description="one-cycle start (None: lr/25)")
    lr_final: float | None = Field(None, gt=0.0, description="one-cycle end (None: start/1e4)")
    warmup_epochs: int | None = Field(
        None, ge=1, description="one-cycle rise; None: 30 % of max_epochs (torch's default)"
    )
    epoch: EpochMode = Field("human", description="an epoch over the human or the longer loader")
    loss: LossMode = Field("eq3", description="Eq. 3 (human mean + pseudo mean) or one joint mean")
    val_smoothing: int = Field(
        1, ge=1, description="select and stop on the mean val mIoU of the last k validations"
    )
    weight_decay: float | None = Field(
        None, ge=0.0, description="None: the MC-dropout prior (1 - p) / (2N)"
    )
    accelerator: str = "auto"
    devices: int | str | list[int] = "auto"
    strategy: str = "auto"
    precision: str = "32-true"
    seed: int = 0
    num_workers: int = Field(0, ge=0)
    max_steps: int = Field(-1, ge=-1, description="-1: no step limit")
    val_every_steps: int | None = Field(
        None, ge=1, description="validate every N steps (across epochs); None: every epoch"
    )
    min_steps: int = Field(0, ge=0, description="early stopping never fires before this step")
    progress_every_steps: int | None = Field(
        None, ge=1, description="with val_every_steps: also report every N steps (last val mIoU)"
    )
    limit_train_batches: int | float | None = None
    limit_val_batches: int | float | None = None
    log_dir: Path | None = Field(None, description="loggers' root; default out_dir / 'logs'")


@dataclass(frozen=True)
class FitResult:
    checkpoint_path: Path
    best_val_miou: float | None  # None when there was no validation set
    epochs_run: int
    steps_run: int = 0  # optimizer steps


def mc_dropout_weight_decay(dropout_p: float, n_train: int) -> float:
    """Weight decay of the MC-dropout prior: (1 − p) / (2N) with N training images."""
    if n_train < 1:
        raise ValueError(f"n_train has value {n_train}; must be >= 1")
    return (1.0 - dropout_p) / (2.0 * n_train)


class _ProgressCallback(Callback):
    """Reports ``(epoch, val_miou)`` after every validation (epoch 0-based, as logged), or
    ``(step, val_miou)`` (optimizer steps done) when validating every N steps."""

    def __init__(
        self,
        progress: Progress,
        *,
        val_every_steps: int | None = None,
        every_steps: int | None = None,
    ) -> None:
        self.progress = progress
        self.by_step = val_every_steps is not None
        self.val_every_steps = val_every_steps
        self.every_steps = every_steps if self.by_step else None
        self.last: float | None = None

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any, **kwargs: Any
    ) -> None:
        step = trainer.global_step
        if self.every_steps is None or not trainer.is_global_zero or step % self.every_steps:
            return
        if self.val_every_steps and step % self.val_every_steps == 0:
            return  # the validation that follows reports this step
        self.progress(step, self.last)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        value = trainer.callback_metrics.get("val/miou")
        self.last = None if value is None else float(value)
        at = trainer.global_step if self.by_step else trainer.current_epoch
        self.progress(at, self.last)


def warmup_epochs(config: TrainConfig) -> int:
    """Epochs of the one-cycle rise: the configured ones, else torch's 30 % of max_epochs."""
    if config.warmup_epochs is not None:
        return min(config.warmup_epochs, config.max_epochs)
    return math.ceil(0.3 * config.max_epochs)


class EarlyStoppingAfterWarmup(EarlyStopping):
    """Early stopping that neither counts nor fires before the learning-rate warm-up ends: a
    rising one-cycle rate makes validation worse before it makes it better."""

    def __init__(self, *, warmup_epochs: int, min_steps: int = 0, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.warmup_epochs = warmup_epochs
        self.min_steps = min_steps

    def _run_early_stopping_check(self, trainer: L.Trainer) -> None:
        if trainer.current_epoch + 1 <= self.warmup_epochs:  # epochs 0 .. warmup - 1
            return
        if trainer.global_step < self.min_steps:
            return
        super()._run_early_stopping_check(trainer)


def _load_net_weights(module: SegmentationModule, checkpoint: Path) -> None:
    """Copy the network weights of a SegmentationModule checkpoint (optimizer state dropped)."""
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)["state_dict"]
    net_state = {k.removeprefix("net."): v for k, v in state.items() if k.startswith("net.")}
    try:
        module.net.load_state_dict(net_state)
    except RuntimeError as error:
        raise ValueError(
            f"checkpoint {checkpoint} does not fit ERFNet width={module.hparams['width']!r}, "
            f"num_classes={module.hparams['num_classes']}: {error}"
        ) from error


def _loggers(log_dir: Path) -> list[Logger]:
    loggers: list[Logger] = [CSVLogger(log_dir, name="csv")]
    if importlib.util.find_spec("tensorboard") or importlib.util.find_spec("tensorboardX"):
        loggers.append(TensorBoardLogger(log_dir, name="tensorboard"))
    return loggers


def _callbacks(
    config: TrainConfig, out_dir: Path, has_val: bool, warmup: int, progress: Progress | None
) -> tuple[ModelCheckpoint, list[Callback]]:
    """Keep the best (optionally smoothed) ``val/miou`` weights (the last ones without
    validation images) and stop early on a plateau, never before the warm-up ends."""
    monitor = "val/miou" if config.val_smoothing == 1 else "val/miou_smooth"
    checkpoint = ModelCheckpoint(
        dirpath=out_dir / "checkpoints",
        filename="best-epoch{epoch:03d}" if has_val else "last-epoch{epoch:03d}",
        auto_insert_metric_name=False,
        monitor=monitor if has_val else None,
        mode="max",
        save_top_k=1,
        save_weights_only=False,
    )
    callbacks: list[Callback] = [checkpoint]
    if has_val:
        callbacks.append(
            EarlyStoppingAfterWarmup(
                warmup_epochs=warmup,
                min_steps=config.min_steps,
                monitor=monitor,
                mode="max",
                patience=config.patience,
            )
        )
    if progress is not None:
        callbacks.append(
            _ProgressCallback(
                progress,
                val_every_steps=config.val_every_steps if has_val else None,
                every_steps=config.progress_every_steps,
            )
        )
    return checkpoint, callbacks


def build_module(
    config: TrainConfig, *, n_train: int, max_lr_steps: int | None = None
) -> SegmentationModule:
    """The module a fit trains: the configured ERFNet, Eq. 3 loss and one-cycle schedule (over
    ``max_lr_steps``, default the trainer's estimate), weight decay the MC-dropout prior of
    ``n_train`` images unless configured."""
    weight_decay = config.weight_decay
    if weight_decay is None:
        weight_decay = mc_dropout_weight_decay(config.dropout_p, n_train)
    warmup = warmup_epochs(config)
    return SegmentationModule(
        width=config.width,
        num_classes=config.num_classes,
        dropout_p=config.dropout_p,
        void_id=config.void_id,
        lr=config.lr,
        weight_decay=weight_decay,
        lr_initial=config.lr_initial,
        lr_final=config.lr_final,
        warmup_share=min(warmup / config.max_epochs, 0.99),
        loss=config.loss,
        val_smoothing=config.val_smoothing,
        max_lr_steps=max_lr_steps,
    )


def build_data(
    config: TrainConfig, train: Sequence[LabelledImage], val: Sequence[LabelledImage] = ()
) -> SegmentationDataModule:
    """The data module a fit draws from: mixed human/pseudo batches, dihedral augmentation."""
    return SegmentationDataModule(
        train,
        val,
        batch_size=config.batch_size,
        num_workers=config.num_workers,
        n_pseudo=config.n_pseudo,
        seed=config.seed,
        epoch=config.epoch,
    )


def trainer_flags(config: TrainConfig, *, n_batches: int, has_val: bool) -> dict[str, Any]:
    """Every ``Trainer`` argument of a fit but its loggers, callbacks and directory (what
    ``benchmarks/lightning_overhead.py`` times against a plain loop): the configured devices
    and limits; no progress bar, model summary or sanity validation; validation every N steps
    across epoch boundaries (pretraining's plateau check) or else after each epoch."""
    val_schedule: dict[str, Any] = (
        {"val_check_interval": config.val_every_steps, "check_val_every_n_epoch": None}
        if config.val_every_steps is not None and has_val
        else {}
    )
    return {
        "accelerator": config.accelerator,
        "devices": config.devices,
        "strategy": config.strategy,
        "precision": config.precision,
        "max_epochs": config.max_epochs,
        "min_epochs": min(config.min_epochs, config.max_epochs),
        "max_steps": config.max_steps,
        "limit_train_batches": config.limit_train_batches,
        "limit_val_batches": config.limit_val_batches if has_val else 0,
        "enable_progress_bar": False,
        "enable_model_summary": False,
        "num_sanity_val_steps": 0,
        "log_every_n_steps": max(1, min(50, n_batches)),
        "use_distributed_sampler": False,  # MixedBatchSampler shards itself
        **val_schedule,
    }


def fit(
    *,
    config: TrainConfig,
    train: Sequence[LabelledImage],
    val: Sequence[LabelledImage],
    init_checkpoint: Path | None,
    out_dir: Path,
    progress: Progress | None = None,
) -> FitResult:
    """Train on ``train`` (human and pseudo images mixed), keep the best ``val/miou`` weights.

    With ``init_checkpoint`` the network starts from its weights (the pretrained model, as in
    the paper); otherwise from random initialisation. Without validation images the last
    weights are saved and ``best_val_miou`` is None.
    """
    if not train:
        raise ValueError("fit needs at least one training image")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    L.seed_everything(config.seed, workers=True, verbose=False)
    module = build_module(config, n_train=len(train))
    if init_checkpoint is not None:
        _load_net_weights(module, Path(init_checkpoint))
    data = build_data(config, train, val)
    has_val = len(val) > 0
    checkpoint, callbacks = _callbacks(config, out_dir, has_val, warmup_epochs(config), progress)
    n_batches = len(data.train_dataloader())
    trainer = L.Trainer(
        **trainer_flags(config, n_batches=n_batches, has_val=has_val),
        logger=_loggers(config.log_dir or out_dir / "logs"),
        callbacks=callbacks,
        default_root_dir=out_dir,
    )
    trainer.fit(module, datamodule=data)
    if not checkpoint.best_model_path:
        raise RuntimeError(f"training in {out_dir} finished without saving a checkpoint")
    score = checkpoint.best_model_score
    return FitResult(
        checkpoint_path=Path(checkpoint.best_model_path),
        best_val_miou=float(score) if has_val and score is not None else None,
        epochs_run=trainer.current_epoch,
        steps_run=trainer.global_step,
    )


def pretrain(
    *,
    config: TrainConfig,
    images: Sequence[LabelledImage],
    val: Sequence[LabelledImage],
    out_dir: Path,
    progress: Progress | None = None,
) -> FitResult:
    """Dense training from random initialisation (source-world crops stand in for Cityscapes)."""
    return fit(
        config=config,
        train=images,
        val=val,
        init_checkpoint=None,
        out_dir=out_dir,
        progress=progress,
    )
