"""Training core: Eq. 3 loss, batch mix, augmentation, fit/evaluate and checkpoints (CPU, fast)."""

from __future__ import annotations

import math
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch
from torch import nn

from service.learning.data import (
    LabelledImage,
    MixedBatchSampler,
    SegmentationDataModule,
    SegmentationDataset,
    dihedral,
    pseudo_share,
)
from service.learning.evaluation import evaluate, metrics_from_confusion
from service.learning.module import (
    HUMAN,
    PSEUDO,
    SegmentationModule,
    labelled_predictions,
    semi_supervised_loss,
)
from service.learning.train import (
    TrainConfig,
    _load_net_weights,
    fit,
    mc_dropout_weight_decay,
)
from tests.support.images import grid_image, squares_image

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# --- Eq. 3 -----------------------------------------------------------------------------------


def test_loss_ignores_void_pixels_exactly() -> None:
    torch.manual_seed(0)
    logits = torch.randn(2, 4, 5, 5)
    target = torch.randint(1, 4, (2, 5, 5))
    target[0, 1, 2] = 0
    target[1, 4, 4] = 0
    source = torch.tensor([HUMAN, PSEUDO])
    base, _, _ = semi_supervised_loss(logits, target, source)
    changed = logits.clone()
    changed[0, :, 1, 2] = torch.tensor([50.0, -50.0, float("inf"), 3.0])  # void pixel
    changed[1, :, 4, 4] = torch.tensor([-9.0, 9.0, 0.0, 1.0])
    assert torch.equal(semi_supervised_loss(changed, target, source)[0], base)
    relabelled = target.clone()
    relabelled[0, 0, 0] = 1 + relabelled[0, 0, 0] % 3  # a labelled pixel, another real class
    assert semi_supervised_loss(logits, relabelled, source)[0] != base
    moved = logits.clone()
    moved[0, :, 0, 0] += torch.tensor([0.0, 1.0, -1.0, 2.0])
    assert semi_supervised_loss(moved, target, source)[0] != base


def test_loss_normalises_human_and_pseudo_terms_separately() -> None:
    torch.manual_seed(1)
    logits = torch.randn(3, 3, 4, 4)
    target = torch.zeros(3, 4, 4, dtype=torch.long)
    target[0, 0, :3] = 1  # human image 0: 3 labelled pixels
    target[1, 2, :] = 2  # human image 1: 4 labelled pixels
    target[2, 3, :1] = 1  # pseudo image: 1 labelled pixel
    source = torch.tensor([HUMAN, HUMAN, PSEUDO])
    loss, human, pseudo = semi_supervised_loss(logits, target, source)
    log_p = torch.log_softmax(logits, 1)
    ce = [-log_p[n, target[n, r, c], r, c] for n, r, c in (target != 0).nonzero().tolist()]
    expected_human = sum(ce[:7]) / 7
    expected_pseudo = ce[7] / 1
    assert human.item() == pytest.approx(float(expected_human), rel=1e-6)
    assert pseudo.item() == pytest.approx(float(expected_pseudo), rel=1e-6)
    assert loss.item() == pytest.approx(float(expected_human + expected_pseudo), rel=1e-6)
    # Without pseudo images the pseudo term is exactly 0 (no division by zero).
    only_human, _, none = semi_supervised_loss(logits[:2], target[:2], source[:2])
    assert none.item() == 0.0 and only_human.item() == pytest.approx(human.item())


# --- batches and augmentation ----------------------------------------------------------------


def test_mixed_batch_sampler_draws_six_human_and_two_pseudo() -> None:
    sources = [HUMAN] * 30 + [PSEUDO] * 11
    sampler = MixedBatchSampler(sources, 8, seed=0)
    for _epoch in range(3):
        batches = list(sampler)
        assert len(batches) == len(sampler) == math.ceil(30 / 6)
        for batch in batches:
            assert sum(sources[i] == PSEUDO for i in batch) == 2
            assert sum(sources[i] == HUMAN for i in batch) == 6
            assert len(set(batch)) == 8
        humans = sorted(i for b in batches for i in b if sources[i] == HUMAN)
        assert humans == list(range(30))  # every human image once per epoch
    # Scaled for other batch sizes; the last batch may hold fewer human images.
    assert [pseudo_share(b) for b in (2, 4, 8, 16)] == [1, 1, 2, 4]
    small = list(MixedBatchSampler([HUMAN] * 7 + [PSEUDO] * 3, 4, seed=1))
    assert [sum(i >= 7 for i in b) for b in small] == [1, 1, 1]
    assert sorted(len(b) for b in small) == [2, 4, 4]


def test_batch_sampler_shuffles_plainly_with_one_source() -> None:
    for sources in ([HUMAN] * 10, [PSEUDO] * 10):
        batches = list(MixedBatchSampler(sources, 4, seed=2))
        assert [len(b) for b in batches] == [4, 4, 2]
        assert sorted(i for b in batches for i in b) == list(range(10))
    a = list(MixedBatchSampler([HUMAN] * 10, 4, seed=3))
    b = list(MixedBatchSampler([HUMAN] * 10, 4, seed=3))
    assert a == b and a != sorted(a)


def test_batch_sampler_shards_batches_across_ranks() -> None:
    sources = [HUMAN] * 24 + [PSEUDO] * 8
    ranks = [list(MixedBatchSampler(sources, 8, seed=4, num_replicas=2, rank=r)) for r in (0, 1)]
    assert len(ranks[0]) == len(ranks[1]) == 2
    humans = [i for batches in ranks for b in batches for i in b if i < 24]
    assert sorted(humans) == list(range(24))


def test_augmentation_keeps_image_and_mask_aligned() -> None:
    rng = np.random.default_rng(5)
    mask = rng.integers(0, 6, (12, 12)).astype(np.uint8)
    rgb = np.stack([mask * 40, np.arange(144).reshape(12, 12), mask * 40], -1).astype(np.uint8)
    dataset = SegmentationDataset([LabelledImage(rgb=rgb, mask=mask)], augment=True)
    torch.manual_seed(0)
    seen = set()
    for _ in range(64):
        sample = dataset[0]
        red = torch.round(sample["image"][0] * 255 / 40).long()
        assert torch.equal(red, sample["mask"])
        seen.add(tuple(sample["image"][1].flatten()[:3].mul(255).round().long().tolist()))
    assert len(seen) == 8  # all 8 symmetries of the square occur
    for k in range(4):
        for flip in (False, True):
            a, b = dihedral(rgb, k, flip), dihedral(mask, k, flip)
            assert np.array_equal(a[..., 0], b * 40)


def test_data_module_rejects_mixed_sizes() -> None:
    rng = np.random.default_rng(6)
    with pytest.raises(ValueError, match=r"train images have different sizes"):
        SegmentationDataModule([squares_image(rng, 32), squares_image(rng, 40)])
    with pytest.raises(ValueError, match="mask has shape"):
        LabelledImage(rgb=np.zeros((4, 4, 3), np.uint8), mask=np.zeros((4, 5), np.uint8))


# --- evaluation ------------------------------------------------------------------------------


class FixedPrediction(nn.Module):
    """A "network" that outputs given logits whatever the input."""

    def __init__(self, logits: torch.Tensor) -> None:
        super().__init__()
        self.logits = logits

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.logits.expand(x.shape[0], -1, -1, -1)


def test_evaluate_hand_made_prediction() -> None:
    gt = np.array([[1, 1, 2, 2], [1, 1, 2, 2], [3, 3, 0, 0], [3, 3, 0, 0]], dtype=np.uint8)
    pred = np.array([[1, 2, 2, 2], [1, 1, 2, 0], [1, 3, 1, 4], [3, 3, 2, 2]], dtype=np.int64)
    logits = torch.nn.functional.one_hot(torch.from_numpy(pred), 6).permute(2, 0, 1).float()
    logits[0, 1, 3] = 10.0  # void channel wins on the raw logits, so class 2 (next best)...
    logits[2, 1, 3] = 5.0  # ...must be the prediction there
    pred[1, 3] = 2
    image = LabelledImage(rgb=np.zeros((4, 4, 3), np.uint8), mask=gt)
    result = evaluate(
        checkpoint_or_module=FixedPrediction(logits[None]), images=[image, image], num_classes=6
    )
    # Labelled pixels (12 per image): class 1 GT {00,01,10,11} pred {00,10,11,20}: TP 3 FP 1 FN 1.
    # class 2 GT {02,03,12,13} pred {01,02,03,12,13}: TP 4, FP 1, FN 0. class 3 GT {20,21,30,31}
    # pred {21,30,31}: TP 3, FP 0, FN 1. Classes 4, 5: only predicted on void pixels → absent.
    assert result.per_class_iou == pytest.approx({1: 3 / 5, 2: 4 / 5, 3: 3 / 4})
    assert result.miou == pytest.approx((3 / 5 + 4 / 5 + 3 / 4) / 3)
    assert result.accuracy == pytest.approx(10 / 12)
    assert result.confusion.sum() == 24 and result.confusion[0].sum() == 0
    assert result.confusion[1, 2] == 2 and result.confusion[3, 1] == 2


def test_labelled_predictions_skip_void_pixels_and_channel() -> None:
    logits = torch.zeros(1, 3, 2, 2)
    logits[0, 0] = 9.0  # void channel highest everywhere
    logits[0, 2, 0, 1] = 1.0
    target = torch.tensor([[[0, 2], [1, 0]]])
    preds, labels = labelled_predictions(logits, target)
    assert labels.tolist() == [2, 1] and preds.tolist() == [2, 1]


def test_evaluate_groups_images_of_different_sizes() -> None:
    rng = np.random.default_rng(10)
    images = [grid_image(rng, 32), grid_image(rng, 48, cell=16), grid_image(rng, 32)]
    torch.manual_seed(0)
    net = SegmentationModule(width="tiny", num_classes=6)
    result = evaluate(checkpoint_or_module=net, images=images, num_classes=6, batch_size=2)
    assert result.confusion.sum() == 2 * 32 * 32 + 48 * 48
    assert net.training  # evaluate restores the mode it found


def test_metrics_from_confusion_rejects_empty() -> None:
    with pytest.raises(ValueError, match="no labelled"):
        metrics_from_confusion(np.zeros((3, 3), dtype=np.int64))


# --- fit, checkpoints ------------------------------------------------------------------------


def test_weight_decay_prior() -> None:
    assert mc_dropout_weight_decay(0.5, 25) == pytest.approx(0.01)


def test_fit_improves_miou_on_images_it_did_not_train_on(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    human = [grid_image(rng, labelled=0.3) for _ in range(18)]
    pseudo = [grid_image(rng, labelled=0.1, source="pseudo") for _ in range(6)]
    # Validation and test images come from streams of their own: none was trained on.
    val = [grid_image(np.random.default_rng(70 + i)) for i in range(6)]
    unseen = [grid_image(np.random.default_rng(170 + i)) for i in range(8)]
    trained_on = {image.rgb.tobytes() for image in human + pseudo}
    assert not trained_on & {image.rgb.tobytes() for image in val + unseen}
    config = TrainConfig(
        width="tiny",
        num_classes=6,
        dropout_p=0.1,
        batch_size=8,
        max_epochs=30,
        patience=30,
        lr=2e-2,
        accelerator="cpu",
        devices=1,
        seed=0,
    )
    torch.manual_seed(0)
    initial = evaluate(
        checkpoint_or_module=SegmentationModule(width="tiny", num_classes=6),
        images=unseen,
        num_classes=6,
    )
    reports: list[tuple[int, float | None]] = []
    result = fit(
        config=config,
        train=human + pseudo,
        val=val,
        init_checkpoint=None,
        out_dir=tmp_path / "run",
        progress=lambda epoch, miou: reports.append((epoch, miou)),
    )
    assert result.checkpoint_path.is_file() and result.epochs_run >= 1
    assert [e for e, _ in reports] == list(range(len(reports))) and len(reports) >= 1
    assert result.best_val_miou == pytest.approx(max(m for _, m in reports if m is not None))
    trained = evaluate(checkpoint_or_module=result.checkpoint_path, images=unseen, num_classes=6)
    # Adam on a tiny net is chaotic: rounding alone (threads, memory layout, a fused
    # optimizer) moves this run's mIoU within 0.15-0.34 (12 runs, 6 seeds x two AdamW
    # kernels); the untrained net scores 0.07.
    assert trained.miou > initial.miou + 0.05, (initial.miou, trained.miou)
    assert list((tmp_path / "run" / "logs").rglob("metrics.csv"))

    # Re-training starts from the given checkpoint's weights.
    fresh = SegmentationModule(width="tiny", num_classes=6)
    _load_net_weights(fresh, result.checkpoint_path)
    again = evaluate(checkpoint_or_module=fresh, images=unseen, num_classes=6)
    assert again.miou == pytest.approx(trained.miou)
    with pytest.raises(ValueError, match="does not fit ERFNet"):
        _load_net_weights(SegmentationModule(width="lite", num_classes=6), result.checkpoint_path)
    short = config.model_copy(update={"max_epochs": 1})
    second = fit(
        config=short,
        train=human + pseudo,
        val=val,
        init_checkpoint=result.checkpoint_path,
        out_dir=tmp_path / "retrain",
    )
    assert second.epochs_run == 1 and second.best_val_miou is not None
    # The same one-epoch fit (data, seed) from a random start: far behind the one that
    # started from the checkpoint.
    cold = fit(config=short, train=human + pseudo, val=val, init_checkpoint=None,
               out_dir=tmp_path / "cold")
    assert cold.best_val_miou is not None
    assert second.best_val_miou > cold.best_val_miou + 0.05, (second.best_val_miou,
                                                              cold.best_val_miou)


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    images = [squares_image(rng, 32) for _ in range(4)]
    module = SegmentationModule(width="tiny", num_classes=6, lr=1e-2, dropout_p=0.3)
    trainer = L.Trainer(
        max_epochs=1,
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
    )
    trainer.fit(module, datamodule=SegmentationDataModule(images, batch_size=2))
    path = tmp_path / "model.ckpt"
    trainer.save_checkpoint(path)
    loaded = SegmentationModule.load_from_checkpoint(path, map_location="cpu")
    assert loaded.hparams["width"] == "tiny" and loaded.hparams["dropout_p"] == 0.3
    x = torch.rand(2, 3, 32, 32)
    module.eval()
    loaded.eval()
    with torch.inference_mode():
        assert torch.equal(module(x), loaded(x))


def test_fit_without_validation_keeps_last_weights(tmp_path: Path) -> None:
    images = [squares_image(np.random.default_rng(9), 32) for _ in range(4)]
    config = TrainConfig(width="tiny", num_classes=6, max_epochs=2, accelerator="cpu", devices=1)
    result = fit(config=config, train=images, val=[], init_checkpoint=None, out_dir=tmp_path / "2")
    assert result.best_val_miou is None and result.epochs_run == 2
    saved = torch.load(result.checkpoint_path, map_location="cpu", weights_only=False)
    assert saved["epoch"] == 1 and saved["global_step"] == 2  # after the last of 2 epochs
    # The same seeded run stopped one epoch earlier holds other weights: the file is the
    # last epoch's, not the first's.
    one = fit(config=config.model_copy(update={"max_epochs": 1}), train=images, val=[],
              init_checkpoint=None, out_dir=tmp_path / "1")
    first = torch.load(one.checkpoint_path, map_location="cpu", weights_only=False)
    weights = [k for k in saved["state_dict"] if k.endswith("weight")]
    assert weights and any(
        not torch.equal(saved["state_dict"][k], first["state_dict"][k]) for k in weights
    )
