"""The authors' training schedule as profile fields (issue 10, section 2): one-cycle start /
peak / end and warm-up, early stopping only after the warm-up, an epoch over the longer
loader, the reference's joint loss as an option, and the paper profile's values."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from service.learning.data import MixedBatchSampler
from service.learning.module import HUMAN, PSEUDO, one_cycle_factors, semi_supervised_loss
from service.learning.train import TrainConfig, fit, warmup_epochs
from service.profiles import PROFILES
from tests.support.images import grid_image

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_one_cycle_runs_from_the_initial_over_the_peak_to_the_final_rate() -> None:
    div, final_div, pct = one_cycle_factors(0.05, 1e-5, 1e-4, 0.2)
    assert (div, pct) == (pytest.approx(5000), 0.2) and final_div == pytest.approx(0.1)
    opt = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=1.0)
    total = 1000
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=0.05, total_steps=total, div_factor=div, final_div_factor=final_div,
        pct_start=pct,
    )
    lrs = []
    for _ in range(total):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(1e-5)
    assert int(np.argmax(lrs)) == pytest.approx(0.2 * total, abs=2) and max(lrs) == pytest.approx(0.05)
    assert lrs[-1] == pytest.approx(1e-4, rel=1e-2)
    assert one_cycle_factors(1e-3, None, None, None) == (25.0, 1e4, 0.3)  # torch's defaults
    with pytest.raises(ValueError):
        one_cycle_factors(1e-3, 1e-2, None, None)


def test_joint_loss_is_one_mean_over_all_labelled_pixels() -> None:
    torch.manual_seed(0)
    logits = torch.randn(3, 4, 5, 5)
    target = torch.randint(1, 4, (3, 5, 5))
    target[2, :, 1:] = 0  # the pseudo image holds only 5 labelled pixels
    source = torch.tensor([HUMAN, HUMAN, PSEUDO])
    ce = torch.nn.functional.cross_entropy(logits, target, ignore_index=0, reduction="none")
    lab = target != 0
    human_px, pseudo_px = ce[:2][lab[:2]], ce[2][lab[2]]
    eq3, _, _ = semi_supervised_loss(logits, target, source, 0, "eq3")
    joint, h, p = semi_supervised_loss(logits, target, source, 0, "joint")
    assert eq3.item() == pytest.approx((human_px.mean() + pseudo_px.mean()).item(), rel=1e-5)
    assert joint.item() == pytest.approx(ce[lab].mean().item(), rel=1e-5)
    assert h.item() == pytest.approx(human_px.sum().item() / lab.sum().item(), rel=1e-5)
    assert joint.item() != pytest.approx(eq3.item())


@pytest.mark.parametrize(("n_human", "n_pseudo"), [(12, 40), (30, 4), (6, 2)])
def test_an_epoch_over_the_longer_loader(n_human: int, n_pseudo: int) -> None:
    sources = [HUMAN] * n_human + [PSEUDO] * n_pseudo
    sampler = MixedBatchSampler(sources, 8, seed=3, epoch="longer")
    batches = list(sampler)
    assert len(batches) == len(sampler) == max(math.ceil(n_human / 6), math.ceil(n_pseudo / 2))
    for b in batches:  # every batch full: 6 human and 2 pseudo
        assert sum(sources[i] == HUMAN for i in b) == 6 and len(b) == 8
    seen = [i for b in batches for i in b]
    longer = range(n_human) if n_human / 6 >= n_pseudo / 2 else range(n_human, len(sources))
    assert set(longer) <= set(seen)  # the longer source is seen completely
    human_only = MixedBatchSampler(sources, 8, seed=3)
    assert len(human_only) == math.ceil(n_human / 6)


def _fit_epochs(tmp_path: Path, warmup: int | None, patience: int, max_epochs: int) -> int:
    rng = np.random.default_rng(1)
    images = [grid_image(rng, size=16, cell=8, labelled=0.5) for _ in range(4)]
    config = TrainConfig(
        width="tiny", num_classes=6, dropout_p=0.1, batch_size=4, max_epochs=max_epochs,
        patience=patience, lr=1e-9, warmup_epochs=warmup, accelerator="cpu", devices=1,
    )
    # A learning rate of ~0: val mIoU never improves, so early stopping fires as soon as it may.
    result = fit(config=config, train=images, val=images[:2], init_checkpoint=None,
                 out_dir=tmp_path / f"w{warmup}")
    return result.epochs_run


def test_early_stopping_never_fires_before_the_warm_up_ends(tmp_path: Path) -> None:
    # Plain early stopping with patience 1 would stop after the second epoch; with a 5-epoch
    # warm-up the first check is at epoch 6 and the stop one epoch later.
    assert _fit_epochs(tmp_path, warmup=1, patience=1, max_epochs=12) == 3
    assert _fit_epochs(tmp_path, warmup=5, patience=1, max_epochs=12) == 7
    # Default warm-up: 30 % of max_epochs.
    assert _fit_epochs(tmp_path, warmup=None, patience=1, max_epochs=10) == 5


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_no_profile_can_stop_during_its_warm_up(name: str) -> None:
    p = PROFILES[name]
    config = TrainConfig(max_epochs=p.max_epochs, warmup_epochs=p.warmup_epochs, patience=max(1, p.patience))
    assert 1 <= warmup_epochs(config) <= p.max_epochs


def test_the_paper_profile_trains_as_the_reference() -> None:
    p = PROFILES["paper"]
    assert (p.max_epochs, p.patience, p.warmup_epochs) == (100, 100, 20)
    assert (p.lr_initial, p.lr, p.lr_final) == (1e-5, 0.05, 1e-4)
    assert p.epoch_over == "longer" and p.image_width_px == 344 and p.test_mc_samples == 50
    assert p.loss == "eq3"  # Eq. 3 as written stays the default; "joint" is the option
    assert PROFILES["quick"].test_mc_samples == 0  # a CPU budget


def test_images_resize_to_the_reference_width_with_nearest_labels() -> None:
    from service.learning.data import LabelledImage, resize_labelled

    rng = np.random.default_rng(4)
    classes = rng.integers(1, 6, (25, 25)).repeat(16, 0).repeat(16, 1).astype(np.uint8)  # 400²
    rgb = np.stack([classes * 40] * 3, axis=-1).astype(np.uint8)
    sparse = np.where(rng.random((400, 400)) < 0.01, classes, 0).astype(np.uint8)
    out = resize_labelled(LabelledImage(rgb=rgb, mask=classes, source="pseudo"), 344)
    assert out.rgb.shape == (344, 344, 3) and out.mask.shape == (344, 344)
    assert out.source == "pseudo" and set(np.unique(out.mask)) <= set(np.unique(classes))
    # Labels never blend (nearest), and they stay aligned with the image's blocks.
    agree = (out.rgb[..., 0].astype(int) == out.mask.astype(int) * 40).mean()
    assert agree > 0.85  # only the blended block edges (about 1 px of each 13.8) differ
    sparse_out = resize_labelled(LabelledImage(rgb=rgb, mask=sparse), 344).mask
    kept = np.count_nonzero(sparse_out) / np.count_nonzero(sparse)
    assert 0.6 < kept < 0.9  # nearest sampling keeps about (344 / 400)² of sparse labels


def test_an_evaluation_row_stores_the_interval() -> None:
    from service.jobs.versions import evaluation_row
    from service.learning.evaluation import EvalResult

    conf = np.zeros((3, 3, 3), np.int64)
    conf[:, 1, 1], conf[:, 2, 2], conf[:, 2, 1] = 5, 4, 1
    scores = EvalResult(0.5, 0.9, {1: 0.8, 2: 0.2}, conf.sum(0), conf, (0.4, 0.6))
    row = evaluation_row(scores, environment_id=1, mission_id=None, model_version_id=1, job_id=1)
    assert (row.miou_ci_low, row.miou_ci_high, row.test_images) == (0.4, 0.6, 3)
