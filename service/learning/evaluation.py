"""Evaluation (docs/design.md §6): a confusion matrix over every test pixel, IoU per real class,
mIoU over the classes present, and a bootstrap interval of the mIoU over the test images."""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from service.learning.data import LabelledImage, SegmentationDataset
from service.learning.module import SegmentationModule, real_class_argmax
from service.perception.mc_dropout import mc_predict
from service.perception.registry import load_checkpoint

__all__ = ["EvalResult", "bootstrap_miou_ci", "evaluate", "metrics_from_confusion"]


@dataclass(frozen=True)
class EvalResult:
    miou: float
    accuracy: float
    per_class_iou: dict[int, float]  # real classes present in GT or prediction only
    confusion: npt.NDArray[np.int64]  # [K, K], rows = ground truth, cols = prediction
    per_image_confusion: npt.NDArray[np.int64] | None = None  # [N, K, K], images in input order
    miou_ci: tuple[float, float] | None = None  # bootstrap interval over the images


def _miou_of(confusions: npt.NDArray[np.float64], void_id: int) -> npt.NDArray[np.float64]:
    """mIoU of each [.., K, K] confusion matrix, as metrics_from_confusion computes it."""
    tp = np.diagonal(confusions, axis1=-2, axis2=-1)
    union = confusions.sum(-1) + confusions.sum(-2) - tp
    real = np.arange(confusions.shape[-1]) != void_id
    present = (union > 0) & real
    iou = np.where(present, tp / np.where(union > 0, union, 1.0), 0.0)
    n = present.sum(-1)
    return np.where(n > 0, iou.sum(-1) / np.maximum(n, 1), 0.0)


def bootstrap_miou_ci(
    per_image_confusion: npt.NDArray[np.integer],
    *,
    void_id: int = 0,
    resamples: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mIoU over test images: resample the images with
    replacement, pool their confusion matrices, take the mIoU; the (1 ± level) / 2 quantiles."""
    conf = np.asarray(per_image_confusion, np.float64)
    if conf.ndim != 3 or conf.shape[1] != conf.shape[2] or conf.shape[0] == 0:
        raise ValueError(f"per_image_confusion has shape {conf.shape}; expected [N>0, K, K]")
    if not 0 < level < 1 or resamples < 1:
        raise ValueError(f"level {level} must lie in (0, 1) and resamples {resamples} be >= 1")
    n, k = conf.shape[0], conf.shape[1]
    rng = np.random.default_rng(seed)
    # How often each image is drawn in each resample: [B, N] multinomial counts.
    counts = rng.multinomial(n, np.full(n, 1.0 / n), size=resamples).astype(np.float64)
    pooled = (counts @ conf.reshape(n, k * k)).reshape(resamples, k, k)
    mious = _miou_of(pooled, void_id)
    lo, hi = np.quantile(mious, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def _confusion_from_model(
    net: nn.Module,
    images: Sequence[LabelledImage],
    num_classes: int,
    void_id: int,
    batch_size: int,
    device: torch.device,
    mc_samples: int = 0,
) -> npt.NDArray[np.int64]:
    """Per-image confusion matrices [N, K, K] (void ground truth ignored), in input order."""
    out = np.zeros((len(images), num_classes, num_classes), np.int64)
    by_size: dict[tuple[int, int], list[int]] = defaultdict(list)
    for i, image in enumerate(images):
        by_size[image.size].append(i)  # dense test images and frames may differ in size
    dataset = SegmentationDataset(images)
    for group in by_size.values():
        for start in range(0, len(group), batch_size):
            idx = group[start : start + batch_size]
            samples = [dataset[i] for i in idx]
            x = torch.stack([s["image"] for s in samples]).to(device)
            target = torch.stack([s["mask"] for s in samples]).to(device)
            if mc_samples > 0:  # the MC mean over T dropout samples (the reference's test)
                probs = mc_predict(net, x, mc_samples, bf16=False, seed=start).probs
                pred = real_class_argmax(probs, void_id)
            else:
                pred = real_class_argmax(net(x), void_id)
            for j, i in enumerate(idx):
                keep = target[j] != void_id
                flat = target[j][keep] * num_classes + pred[j][keep]
                counts = torch.bincount(flat, minlength=num_classes * num_classes)
                out[i] = counts.cpu().numpy().reshape(num_classes, num_classes)
    return out


def evaluate(
    *,
    checkpoint_or_module: Path | str | nn.Module,
    images: Sequence[LabelledImage],
    num_classes: int,
    void_id: int = 0,
    batch_size: int = 8,
    device: str | torch.device | None = None,
    mc_samples: int = 0,
    ci_level: float = 0.95,
) -> EvalResult:
    """Deterministic evaluation (eval mode: dropout off) over all pixels of ``images``; with
    ``mc_samples`` > 0 the predictions are the MC-dropout mean over that many samples.

    IoU per real class = TP / (TP + FP + FN) from the confusion matrix of all labelled pixels
    (void ignored); mIoU averages the real classes present in GT or prediction; accuracy =
    correct / labelled; ``miou_ci`` is a bootstrap interval over the images
    (:func:`bootstrap_miou_ci`). ``checkpoint_or_module`` is a checkpoint path (any the
    service writes), a SegmentationModule or a bare network. ``device`` defaults to the
    model's own device (CPU for a checkpoint).
    """
    if not images:
        raise ValueError("evaluate needs at least one image")
    model: nn.Module
    if isinstance(checkpoint_or_module, str | Path):
        # The registry's reader takes every checkpoint the service writes: a fit's Lightning
        # checkpoint and save_checkpoint's (a random init's), which lacks Lightning's metadata.
        model = load_checkpoint(Path(checkpoint_or_module))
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
            per_image = _confusion_from_model(
                net, images, num_classes, void_id, batch_size, target_device, mc_samples
            )
    finally:
        net.train(was_training)
        net.to(original_device)
    pooled = metrics_from_confusion(per_image.sum(0), void_id)
    return dataclasses.replace(
        pooled,
        per_image_confusion=per_image,
        miou_ci=bootstrap_miou_ci(per_image, void_id=void_id, level=ci_level),
    )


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
