"""The two fits that ``benchmarks/lightning_overhead.py`` times against each other and
``tests/learning/test_fit_parity.py`` holds to the same work: the service's ``Trainer.fit``
(its own flags, module and data module) and a plain PyTorch loop over the same module's
``model_step``, metrics and optimizers, from the same initial weights and in-memory images.
Here, not in the benchmark, because tests import nothing from ``benchmarks``."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import lightning as L
import numpy as np
import torch

from service.learning.data import LabelledImage, SegmentationDataModule, pseudo_share
from service.learning.module import SegmentationModule
from service.learning.train import TrainConfig, build_module, trainer_flags

Width = Literal["full", "lite", "tiny"]


@dataclass(frozen=True)
class Setup:
    width: Width
    size: int
    batch_size: int

    @property
    def name(self) -> str:
        return f"{self.width} {self.size}² b{self.batch_size}"


def make_images(setup: Setup, batches_per_epoch: int, seed: int = 0) -> list[LabelledImage]:
    """Enough human images for ``batches_per_epoch`` mixed batches, and pseudo images beside
    them (2 of 8 per batch, as the service mixes); ~1 % of each mask labelled (α ≈ 0.6 %)."""
    rng = np.random.default_rng(seed)
    if setup.batch_size >= 2:
        n_pseudo = pseudo_share(setup.batch_size)
        counts = {"human": batches_per_epoch * (setup.batch_size - n_pseudo)}
        counts["pseudo"] = batches_per_epoch * n_pseudo
    else:  # one image per batch: the sampler shuffles both sources together
        counts = {"pseudo": batches_per_epoch // 4}
        counts["human"] = batches_per_epoch - counts["pseudo"]
    images = []
    for source, count in counts.items():
        for _ in range(count):
            rgb = rng.integers(0, 256, (setup.size, setup.size, 3), dtype=np.uint8)
            mask = rng.integers(1, 7, (setup.size, setup.size), dtype=np.uint8)
            mask[rng.random(mask.shape) > 0.01] = 0
            images.append(LabelledImage(rgb, mask, source))  # type: ignore[arg-type]
    return images


def make_config(setup: Setup, steps: int, batches_per_epoch: int) -> TrainConfig:
    return TrainConfig(
        width=setup.width,
        batch_size=setup.batch_size,
        max_epochs=math.ceil(steps / batches_per_epoch),
        max_steps=steps,
        accelerator="cpu",
        devices=1,
    )


def fresh(config: TrainConfig, images: list[LabelledImage], steps: int) -> SegmentationModule:
    torch.manual_seed(0)  # same initial weights (and dropout draws) for both
    return build_module(config, n_train=len(images), max_lr_steps=steps)


def plain_fit(
    module: SegmentationModule, data: SegmentationDataModule, steps: int, save_to: Path | None
) -> float:
    """The module's training work without Lightning; returns the wall time in seconds."""
    start = time.perf_counter()
    loader = data.train_dataloader()
    optimizers = module.configure_optimizers()
    optimizer = optimizers["optimizer"]
    scheduler = optimizers["lr_scheduler"]["scheduler"]
    module.train()
    done = 0
    while done < steps:
        for batch in loader:
            loss, preds, target = module.model_step(batch)
            module.train_iou.update(preds, target)
            module.train_acc.update(preds, target)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            optimizer.step()
            scheduler.step()
            done += 1
            if done == steps:
                break
        # The module's epoch end: train mIoU and accuracy computed, states reset.
        module.train_iou.compute()
        module.train_acc.compute()
        module.train_iou.reset()
        module.train_acc.reset()
    if save_to is not None:
        torch.save(
            {"state_dict": module.state_dict(), "optimizer": optimizer.state_dict()}, save_to
        )
    return time.perf_counter() - start


def lightning_fit(
    module: SegmentationModule,
    data: SegmentationDataModule,
    config: TrainConfig,
    batches_per_epoch: int,
    extras_dir: Path | None,
) -> float:
    """``Trainer.fit`` with the service's flags; returns the wall time in seconds."""
    start = time.perf_counter()
    extras: dict[str, Any] = {"logger": False, "enable_checkpointing": False}
    if extras_dir is not None:
        from lightning.pytorch.callbacks import ModelCheckpoint
        from lightning.pytorch.loggers import CSVLogger

        extras = {
            "logger": CSVLogger(extras_dir, name="csv"),
            "callbacks": [ModelCheckpoint(dirpath=extras_dir / "checkpoints", save_top_k=1)],
            "default_root_dir": extras_dir,
        }
    trainer = L.Trainer(
        **trainer_flags(config, n_batches=batches_per_epoch, has_val=False), **extras
    )
    trainer.fit(module, datamodule=data)
    elapsed = time.perf_counter() - start
    if trainer.global_step != config.max_steps:
        raise RuntimeError(f"Lightning ran {trainer.global_step} steps, not {config.max_steps}")
    return elapsed
