"""Lightning module around the Bayesian ERFNet: the semi-supervised loss (Eq. 3) and metrics.

Batches are dicts of ``image`` float32 [N,3,H,W] in [0,1], ``mask`` int64 [N,H,W] (void where
unlabelled) and ``source`` int64 [N] (``HUMAN`` = 0, ``PSEUDO`` = 1), as produced by
:mod:`service.learning.data`.
"""

from __future__ import annotations

from typing import Any, Final, Literal

import lightning as L
import torch
import torch.nn.functional as F
from torch import nn
from torchmetrics.classification import MulticlassAccuracy, MulticlassJaccardIndex

from service.perception.erfnet import build_model

__all__ = [
    "HUMAN",
    "PSEUDO",
    "SegmentationModule",
    "StepOutput",
    "labelled_predictions",
    "real_class_argmax",
    "semi_supervised_loss",
]

HUMAN: Final[int] = 0
PSEUDO: Final[int] = 1

Stage = Literal["train", "val", "test"]
Batch = dict[str, torch.Tensor]
StepOutput = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


LossMode = Literal["eq3", "joint"]


def semi_supervised_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    source: torch.Tensor,
    void_id: int = 0,
    mode: LossMode = "eq3",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. 3: masked cross entropy, human and pseudo terms each averaged over their own pixels.

    ``logits`` [N,K,H,W], ``target`` [N,H,W] (void = ``void_id``), ``source`` [N] (0 human,
    1 pseudo). The paper's normaliser N·α is the number of labelled pixels of that source in
    the batch; a term is 0 when the batch holds no labelled pixel of its source. ``mode="joint"``
    is the authors' reference instead: one mean over all labelled pixels of the batch (the
    terms are then each source's share of it). Returns ``(loss, human_term, pseudo_term)``.
    """
    if logits.dim() != 4 or target.shape != (logits.shape[0], *logits.shape[2:]):
        raise ValueError(
            f"logits {tuple(logits.shape)} and target {tuple(target.shape)} do not match "
            "[N,K,H,W] / [N,H,W]"
        )
    per_pixel = F.cross_entropy(logits.float(), target, ignore_index=void_id, reduction="none")
    labelled = target != void_id
    if mode not in ("eq3", "joint"):
        raise ValueError(f"loss mode {mode!r} is unknown; expected 'eq3' or 'joint'")
    joint_count = labelled.sum().clamp(min=1)
    terms = []
    for flag in (HUMAN, PSEUDO):
        selected = labelled & (source == flag).view(-1, 1, 1)
        count = selected.sum().clamp(min=1) if mode == "eq3" else joint_count
        # where() rather than multiplication keeps a void pixel's (possibly inf) CE out.
        total = torch.where(selected, per_pixel, torch.zeros_like(per_pixel)).sum()
        terms.append(total / count)
    human, pseudo = terms
    return human + pseudo, human, pseudo


def real_class_argmax(logits: torch.Tensor, void_id: int | None = 0) -> torch.Tensor:
    """Predicted class per pixel ([N,K,H,W] → [N,H,W]), never the void channel.

    ``max(1).indices`` rather than ``argmax(1)``: on CPU it is ~6x faster over channels.
    """
    if void_id is None or logits.shape[1] == 1:
        return logits.max(1).indices
    masked = logits.clone()
    masked[:, void_id] = torch.finfo(masked.dtype).min
    return masked.max(1).indices


def labelled_predictions(
    logits: torch.Tensor, target: torch.Tensor, void_id: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Predictions and targets at the labelled pixels only, flattened ([n], [n]).

    Metrics ignore void pixels anyway; with sparse labels (α ≈ 0.6 % of a frame) this avoids
    an argmax over every pixel of every training batch.
    """
    labelled = target != void_id
    picked = logits.detach().movedim(1, -1)[labelled]  # [n, K], a copy
    if picked.shape[1] > 1:
        picked[:, void_id] = torch.finfo(picked.dtype).min
    return picked.max(1).indices, target[labelled]


def one_cycle_factors(
    lr_max: float, lr_initial: float | None, lr_final: float | None, warmup_share: float | None
) -> tuple[float, float, float]:
    """OneCycleLR's (div_factor, final_div_factor, pct_start) for a schedule lr_initial → lr_max
    → lr_final with ``warmup_share`` of the steps rising (None: torch's 25, 1e4 and 0.3); the
    reference 1e-5 → 0.05 → 1e-4 over 20 of 100 epochs gives (5000, 0.1, 0.2)."""
    div = 25.0
    if lr_initial is not None:
        if not 0 < lr_initial <= lr_max:
            raise ValueError(f"lr_initial {lr_initial} must lie in (0, lr_max={lr_max}]")
        div = lr_max / lr_initial
    final_div = 1e4
    if lr_final is not None:
        if not 0 < lr_final <= lr_max:
            raise ValueError(f"lr_final {lr_final} must lie in (0, lr_max={lr_max}]")
        final_div = lr_max / div / lr_final
    pct = 0.3
    if warmup_share is not None:
        if not 0 < warmup_share < 1:
            raise ValueError(f"warmup_share {warmup_share} must lie in (0, 1)")
        pct = warmup_share
    return div, final_div, pct


class SegmentationModule(L.LightningModule):
    """ERFNet trained with Eq. 3; logs ``{stage}/loss``, ``{stage}/miou``, ``{stage}/acc``.

    ``weight_decay`` is the MC-dropout prior (1 − p) / (2N) computed by the caller
    (:func:`service.learning.train.mc_dropout_weight_decay`); ``lr`` is the one-cycle maximum,
    ``lr_initial`` and ``lr_final`` its start and end (None: torch's lr / 25 and that / 1e4),
    ``warmup_share`` the share of steps spent rising (None: torch's 0.3); ``max_lr_steps``
    overrides the one-cycle length (default: the trainer's estimated steps). ``loss`` picks
    Eq. 3 (``eq3``) or the reference's joint mean (``joint``).
    """

    def __init__(
        self,
        net: nn.Module | None = None,
        *,
        width: Literal["full", "lite", "tiny"] = "full",
        num_classes: int = 7,
        dropout_p: float = 0.5,
        void_id: int = 0,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        max_lr_steps: int | None = None,
        lr_initial: float | None = None,
        lr_final: float | None = None,
        warmup_share: float | None = None,
        loss: LossMode = "eq3",
        val_smoothing: int = 1,
    ) -> None:
        super().__init__()
        if not 0 <= void_id < num_classes:
            raise ValueError(f"void_id has value {void_id}; must lie in [0, {num_classes})")
        self.save_hyperparameters(ignore=["net"])
        self.net: nn.Module = net if net is not None else build_model(width, num_classes, dropout_p)
        self.void_id = void_id
        self.loss_mode: LossMode = loss
        self.val_smoothing = val_smoothing
        self._val_history: list[float] = []
        self.num_classes = num_classes
        self.real_classes = [k for k in range(num_classes) if k != void_id]
        # One metric object per stage: states must never mix train, val and test pixels.
        iou = {
            stage: MulticlassJaccardIndex(
                num_classes,
                average="none",
                ignore_index=void_id,
                zero_division=float("nan"),
                validate_args=False,  # its torch.unique checks cost ~0.1 s per 8 x 200² batch
            )
            for stage in ("train", "val", "test")
        }
        acc = {
            stage: MulticlassAccuracy(
                num_classes, average="micro", ignore_index=void_id, validate_args=False
            )
            for stage in ("train", "val", "test")
        }
        self.train_iou, self.val_iou, self.test_iou = iou["train"], iou["val"], iou["test"]
        self.train_acc, self.val_acc, self.test_acc = acc["train"], acc["val"], acc["test"]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        logits: torch.Tensor = self.net(x)
        return logits

    def model_step(self, batch: Batch) -> StepOutput:
        """Shared by every stage: ``(loss, predictions [n], targets [n])`` at labelled pixels."""
        logits = self(batch["image"])
        loss, _, _ = semi_supervised_loss(
            logits, batch["mask"], batch["source"], self.void_id, self.loss_mode
        )
        preds, target = labelled_predictions(logits, batch["mask"], self.void_id)
        return loss, preds, target

    def _metrics(self, stage: Stage) -> tuple[MulticlassJaccardIndex, MulticlassAccuracy]:
        iou: MulticlassJaccardIndex = getattr(self, f"{stage}_iou")
        acc: MulticlassAccuracy = getattr(self, f"{stage}_acc")
        return iou, acc

    def _shared_step(self, batch: Batch, stage: Stage) -> torch.Tensor:
        loss, preds, target = self.model_step(batch)
        iou, acc = self._metrics(stage)
        iou.update(preds, target)
        acc.update(preds, target)
        self.log(
            f"{stage}/loss",
            loss,
            on_step=stage == "train",
            on_epoch=True,
            batch_size=int(batch["mask"].shape[0]),
            sync_dist=stage != "train",
        )
        return loss

    def _log_epoch_metrics(self, stage: Stage) -> None:
        iou, acc = self._metrics(stage)
        per_class = iou.compute()[self.real_classes]
        # Classes absent from GT and prediction are NaN (zero_division) and left out of the mean.
        miou = torch.nan_to_num(per_class.nanmean(), nan=0.0)
        self.log(f"{stage}/miou", miou)
        if stage == "val" and not self.trainer.sanity_checking:
            # Mean of the last k validations: selecting on one noisy epoch of a few val images
            # picks lucky spikes.
            self._val_history.append(float(miou))
            recent = self._val_history[-self.val_smoothing :]
            self.log("val/miou_smooth", sum(recent) / len(recent))
        self.log(f"{stage}/acc", acc.compute())
        iou.reset()
        acc.reset()

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        return self._shared_step(batch, "train")

    def validation_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        return self._shared_step(batch, "val")

    def test_step(self, batch: Batch, batch_idx: int) -> torch.Tensor:
        return self._shared_step(batch, "test")

    def on_train_epoch_end(self) -> None:
        self._log_epoch_metrics("train")

    def on_validation_epoch_end(self) -> None:
        self._log_epoch_metrics("val")

    def on_test_epoch_end(self) -> None:
        self._log_epoch_metrics("test")

    def configure_optimizers(self) -> Any:
        # fused: one kernel over all parameters, 4.6x faster than the per-tensor loop on CPU
        # for the lite net (benchmarks/training_floor.py); the same update up to rounding.
        fused = all(p.device.type in ("cpu", "cuda") for p in self.parameters())
        optimizer = torch.optim.AdamW(
            self.parameters(),
            lr=self.hparams["lr"],
            weight_decay=self.hparams["weight_decay"],
            fused=fused or None,
        )
        total = self.hparams["max_lr_steps"]
        if total is None:
            estimated = self.trainer.estimated_stepping_batches
            if not 0 < estimated < float("inf"):
                raise ValueError(
                    f"one-cycle LR needs a finite number of steps; the trainer estimates "
                    f"{estimated}. Set max_epochs/max_steps or max_lr_steps."
                )
            total = int(estimated)
        div, final_div, pct = one_cycle_factors(
            self.hparams["lr"],
            self.hparams.get("lr_initial"),
            self.hparams.get("lr_final"),
            self.hparams.get("warmup_share"),
        )
        total = max(1, int(total))
        # torch divides by each phase's length - 1: keep both >= 2 steps (torch's 0.3 below 4).
        pct = min(max(pct, 2.0 / total), 1.0 - 2.0 / total) if total >= 4 else 0.3
        scheduler = torch.optim.lr_scheduler.OneCycleLR(
            optimizer,
            max_lr=self.hparams["lr"],
            total_steps=total,
            div_factor=div,
            final_div_factor=final_div,
            pct_start=pct,
        )
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1},
        }
