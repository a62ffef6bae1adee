"""Fit, pretrain and evaluate: labelled images in, best checkpoint and metrics out.

``fit`` runs a Lightning ``Trainer`` (best checkpoint and early stopping on ``val/miou``);
``evaluate`` is a plain deterministic loop (eval mode, no MC dropout) over a confusion matrix.
A multi-device strategy re-executes the calling script (DDP), so run ``fit`` with several
devices from its own process, never inside the web server.
"""

from __future__ import annotations

import importlib.util
import logging
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import lightning as L
import numpy as np
import numpy.typing as npt
import torch
from lightning.pytorch.callbacks import Callback, EarlyStopping, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger, Logger, TensorBoardLogger
from pydantic import BaseModel, ConfigDict, Field
from torch import nn
from torchmetrics.classification import MulticlassConfusionMatrix

from service.learning.data import LabelledImage, SegmentationDataModule, SegmentationDataset
from service.learning.module import SegmentationModule, real_class_argmax

__all__ = [
    "EvalResult",
    "FitResult",
    "TrainConfig",
    "evaluate",
    "fit",
    "mc_dropout_weight_decay",
    "metrics_from_confusion",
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
    patience: int = Field(10, ge=1, description="validation epochs without mIoU gain")
    lr: float = Field(1e-3, gt=0.0, description="maximum of the one-cycle schedule")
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
    limit_train_batches: int | float | None = None
    limit_val_batches: int | float | None = None
    log_dir: Path | None = Field(None, description="loggers' root; default out_dir / 'logs'")


@dataclass(frozen=True)
class FitResult:
    checkpoint_path: Path
    best_val_miou: float | None  # None when there was no validation set
    epochs_run: int


@dataclass(frozen=True)
class EvalResult:
    miou: float
    accuracy: float
    per_class_iou: dict[int, float]  # real classes present in GT or prediction only
    confusion: npt.NDArray[np.int64]  # [K, K], rows = ground truth, cols = prediction


def mc_dropout_weight_decay(dropout_p: float, n_train: int) -> float:
    """Weight decay of the MC-dropout prior: (1 − p) / (2N) with N training images."""
    if n_train < 1:
        raise ValueError(f"n_train has value {n_train}; must be >= 1")
    return (1.0 - dropout_p) / (2.0 * n_train)


class _ProgressCallback(Callback):
    """Reports ``(epoch, val_miou)`` after every validation (epoch 0-based, as logged)."""

    def __init__(self, progress: Progress) -> None:
        self.progress = progress

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        value = trainer.callback_metrics.get("val/miou")
        self.progress(trainer.current_epoch, None if value is None else float(value))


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
    config: TrainConfig, out_dir: Path, has_val: bool, progress: Progress | None
) -> tuple[ModelCheckpoint, list[Callback]]:
    """Keep the best ``val/miou`` weights (the last ones without validation images) and stop
    early on a plateau."""
    checkpoint = ModelCheckpoint(
        dirpath=out_dir / "checkpoints",
        filename="best-epoch{epoch:03d}" if has_val else "last-epoch{epoch:03d}",
        auto_insert_metric_name=False,
        monitor="val/miou" if has_val else None,
        mode="max",
        save_top_k=1,
        save_weights_only=False,
    )
    callbacks: list[Callback] = [checkpoint]
    if has_val:
        callbacks.append(EarlyStopping(monitor="val/miou", mode="max", patience=config.patience))
    if progress is not None:
        callbacks.append(_ProgressCallback(progress))
    return checkpoint, callbacks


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
    weight_decay = config.weight_decay
    if weight_decay is None:
        weight_decay = mc_dropout_weight_decay(config.dropout_p, len(train))
    module = SegmentationModule(
        width=config.width,
        num_classes=config.num_classes,
        dropout_p=config.dropout_p,
        void_id=config.void_id,
        lr=config.lr,
        weight_decay=weight_decay,
    )
    if init_checkpoint is not None:
        _load_net_weights(module, Path(init_checkpoint))
    data = SegmentationDataModule(
        train,
        val,
        batch_size=config.batch_size,
        num_workers=config.num_workers,
        n_pseudo=config.n_pseudo,
        seed=config.seed,
    )
    has_val = len(val) > 0
    checkpoint, callbacks = _callbacks(config, out_dir, has_val, progress)
    n_batches = len(data.train_dataloader())
    trainer = L.Trainer(
        accelerator=config.accelerator,
        devices=config.devices,
        strategy=config.strategy,
        precision=config.precision,  # type: ignore[arg-type]
        max_epochs=config.max_epochs,
        min_epochs=min(config.min_epochs, config.max_epochs),
        max_steps=config.max_steps,
        limit_train_batches=config.limit_train_batches,
        limit_val_batches=config.limit_val_batches if has_val else 0,
        logger=_loggers(config.log_dir or out_dir / "logs"),
        callbacks=callbacks,
        default_root_dir=out_dir,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        log_every_n_steps=max(1, min(50, n_batches)),
        use_distributed_sampler=False,  # MixedBatchSampler shards itself
    )
    trainer.fit(module, datamodule=data)
    if not checkpoint.best_model_path:
        raise RuntimeError(f"training in {out_dir} finished without saving a checkpoint")
    score = checkpoint.best_model_score
    return FitResult(
        checkpoint_path=Path(checkpoint.best_model_path),
        best_val_miou=float(score) if has_val and score is not None else None,
        epochs_run=trainer.current_epoch,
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


def _confusion_from_model(
    net: nn.Module,
    images: Sequence[LabelledImage],
    num_classes: int,
    void_id: int,
    batch_size: int,
    device: torch.device,
) -> npt.NDArray[np.int64]:
    confusion = MulticlassConfusionMatrix(
        num_classes, ignore_index=void_id, validate_args=False
    ).to(device)
    by_size: dict[tuple[int, int], list[LabelledImage]] = defaultdict(list)
    for image in images:
        by_size[image.size].append(image)  # dense test images and frames may differ in size
    for group in by_size.values():
        dataset = SegmentationDataset(group)
        for start in range(0, len(group), batch_size):
            samples = [dataset[i] for i in range(start, min(start + batch_size, len(group)))]
            x = torch.stack([s["image"] for s in samples]).to(device)
            target = torch.stack([s["mask"] for s in samples]).to(device)
            confusion.update(real_class_argmax(net(x), void_id), target)
    result: npt.NDArray[np.int64] = confusion.compute().cpu().numpy().astype(np.int64)
    return result


def evaluate(
    *,
    checkpoint_or_module: Path | str | nn.Module,
    images: Sequence[LabelledImage],
    num_classes: int,
    void_id: int = 0,
    batch_size: int = 8,
    device: str | torch.device | None = None,
) -> EvalResult:
    """Deterministic evaluation (eval mode: dropout off) over all pixels of ``images``.

    IoU per real class = TP / (TP + FP + FN) from the confusion matrix of all labelled pixels
    (void ignored); mIoU averages the real classes present in GT or prediction; accuracy =
    correct / labelled. ``checkpoint_or_module`` is a SegmentationModule checkpoint path, a
    SegmentationModule or a bare network. ``device`` defaults to the model's own device (CPU
    for a checkpoint).
    """
    if not images:
        raise ValueError("evaluate needs at least one image")
    model: nn.Module
    if isinstance(checkpoint_or_module, str | Path):
        model = SegmentationModule.load_from_checkpoint(
            Path(checkpoint_or_module), map_location="cpu"
        )
    else:
        model = checkpoint_or_module
    net = model.net if isinstance(model, SegmentationModule) else model
    first = next(iter(net.parameters()), None)
    target_device = (
        torch.device(device)
        if device is not None
        else (first.device if first is not None else torch.device("cpu"))
    )
    was_training = net.training
    original_device = first.device if first is not None else target_device
    net.eval().to(target_device)
    try:
        with torch.inference_mode():
            confusion = _confusion_from_model(
                net, images, num_classes, void_id, batch_size, target_device
            )
    finally:
        net.train(was_training)
        net.to(original_device)
    return metrics_from_confusion(confusion, void_id)


def metrics_from_confusion(confusion: npt.NDArray[np.int64], void_id: int = 0) -> EvalResult:
    """IoU = TP / (TP + FP + FN) per real class present, their mean, and pixel accuracy."""
    labelled = int(confusion.sum())
    if labelled == 0:
        raise ValueError("no labelled (non-void) pixels to evaluate")
    tp = np.diag(confusion).astype(np.float64)
    fp = confusion.sum(0) - tp
    fn = confusion.sum(1) - tp
    union = tp + fp + fn
    per_class = {
        k: float(tp[k] / union[k])
        for k in range(confusion.shape[0])
        if k != void_id and union[k] > 0
    }
    miou = float(np.mean(list(per_class.values()))) if per_class else 0.0
    return EvalResult(
        miou=miou,
        accuracy=float(tp.sum() / labelled),
        per_class_iou=per_class,
        confusion=confusion,
    )
