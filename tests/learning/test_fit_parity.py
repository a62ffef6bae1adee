"""The fit's Trainer does the plain loop's work, no more (``benchmarks/lightning_overhead.py``
times the two against each other, so the comparison is only fair if this holds)."""

from __future__ import annotations

import logging

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import ModelSummary, ProgressBar

from benchmarks.lightning_overhead import (
    Setup,
    fresh,
    lightning_fit,
    make_config,
    make_images,
    plain_fit,
)
from service.learning.train import build_data, trainer_flags


@pytest.mark.parametrize("batch_size", [4, 1])
def test_lightning_fit_and_plain_loop_end_with_the_same_weights(batch_size: int) -> None:
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    setup = Setup("tiny", 32, batch_size)
    images = make_images(setup, batches_per_epoch=2)
    steps = 5  # three epochs of 2 batches, the last one cut short
    config = make_config(setup, steps, batches_per_epoch=2)
    initial = [p.detach().clone() for p in fresh(config, images, steps).parameters()]

    plain = fresh(config, images, steps)
    plain_fit(plain, build_data(config, images), steps, None)
    light = fresh(config, images, steps)
    lightning_fit(light, build_data(config, images), config, 2, None)

    pairs = zip(plain.parameters(), initial, strict=True)
    moved = max(float((p.detach() - q).abs().max()) for p, q in pairs)
    assert moved > 1e-4  # the weights were trained, so equality below means something
    for p, q in zip(plain.parameters(), light.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_fit_trainer_has_no_progress_bar_or_model_summary() -> None:
    setup = Setup("tiny", 32, 4)
    config = make_config(setup, 5, batches_per_epoch=2)
    trainer = L.Trainer(
        **trainer_flags(config, n_batches=2, has_val=False),
        logger=False,
        enable_checkpointing=False,
    )
    kinds = {type(c) for c in trainer.callbacks}
    assert not any(issubclass(k, ProgressBar | ModelSummary) for k in kinds), kinds
    assert trainer.num_sanity_val_steps == 0
