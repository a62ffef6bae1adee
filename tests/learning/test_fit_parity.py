"""The fit's Trainer does the plain loop's work, no more (``benchmarks/lightning_overhead.py``
times the two of ``tests/support/fits.py`` against each other, so the comparison is only fair
if this holds)."""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import ModelSummary, ProgressBar
from torch.profiler import ProfilerActivity, profile

from service.learning.module import SegmentationModule
from service.learning.train import (
    _load_net_weights,
    build_data,
    build_module,
    fit,
    trainer_flags,
)
from tests.support.fits import (
    Setup,
    Width,
    fresh,
    lightning_fit,
    make_config,
    make_images,
    plain_fit,
)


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


def _aten_op_counts(width: Width, steps: int, mode: str) -> tuple[Counter[str], int]:
    """How often each aten op ran in a whole fit of ``steps`` steps (one batch an epoch)."""
    setup = Setup(width, 32, 2)
    images = make_images(setup, batches_per_epoch=1)
    config = make_config(setup, steps, batches_per_epoch=1)
    module = fresh(config, images, steps)
    data = build_data(config, images)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=False) as prof:
        if mode == "plain":
            plain_fit(module, data, steps, None)
        else:
            lightning_fit(module, data, config, 1, None)
    counts = Counter({e.key: e.count for e in prof.key_averages() if e.key.startswith("aten::")})
    return counts, len(list(module.parameters()))


def test_lightning_adds_no_tensor_work_per_step_that_grows_with_the_parameters() -> None:
    """Issue 12 item 6: the fit's Trainer does no per-step work per parameter tensor (gradient
    clipping or norm tracking, finite checks, foreach copies, a second optimizer pass): what
    it adds per step, over the plain loop, is the same ~120 scalar ops (logging the step loss,
    the epoch-end metric logs) for a 2.8x larger parameter list, and no convolution, norm or
    foreach op at all. Per fit it adds ``module.to(device)`` (no-op ``aten::to`` per tensor)."""
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    per_step: dict[str, Counter[str]] = {}
    n_params: dict[str, int] = {}
    for width in ("tiny", "full"):
        extra = {}
        for steps in (1, 2):  # one and two epochs: the slope holds the per-epoch work once
            plain, n_params[width] = _aten_op_counts(width, steps, "plain")
            light, _ = _aten_op_counts(width, steps, "lightning")
            assert not plain - light, plain - light  # Lightning skips none of the work
            extra[steps] = light - plain
        assert not extra[1] - extra[2]
        per_step[width] = extra[2] - extra[1]  # one more step and epoch end
    assert n_params["full"] > 2 * n_params["tiny"]
    assert per_step["full"] == per_step["tiny"], per_step["full"] - per_step["tiny"]
    assert sum(per_step["tiny"].values()) <= 200  # a step and an epoch end: ~120 today
    heavy = ("conv", "norm", "foreach", "isfinite", "isinf", "clamp", "addcdiv", "lerp", "sqrt")
    assert not [op for op in per_step["tiny"] if any(word in op for word in heavy)]


def test_the_service_fit_trains_what_the_plain_loop_trains(tmp_path: Path) -> None:
    """The comparison above is of the benchmark's own Lightning fit; this one holds the
    service's ``fit()`` (its callbacks, checkpoint and logger included) to the same plain loop:
    the same seed, data and steps end with the same weights."""
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    setup = Setup("tiny", 32, 4)
    images = make_images(setup, batches_per_epoch=2)
    steps = 6  # three epochs of 2 batches
    config = make_config(setup, steps, batches_per_epoch=2)
    result = fit(config=config, train=images, val=[], init_checkpoint=None, out_dir=tmp_path)
    assert result.steps_run == steps
    trained = SegmentationModule(width=setup.width, num_classes=config.num_classes)
    _load_net_weights(trained, result.checkpoint_path)

    L.seed_everything(config.seed, workers=True, verbose=False)  # as fit() seeds
    plain = build_module(config, n_train=len(images), max_lr_steps=steps)
    initial = [p.detach().clone() for p in plain.net.parameters()]
    plain_fit(plain, build_data(config, images), steps, None)
    moved = max(float((p.detach() - q).abs().max()) for p, q in
                zip(plain.net.parameters(), initial, strict=True))
    assert moved > 1e-4
    for p, q in zip(plain.net.parameters(), trained.net.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
