"""mIoU with a bootstrap confidence interval over test images (issue 10, variance), per-image
confusion matrices, and test predictions as the MC-dropout mean."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from service.learning.evaluation import bootstrap_miou_ci, evaluate, metrics_from_confusion
from service.learning.module import SegmentationModule
from tests.support.images import grid_image

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _random_confusions(rng: np.random.Generator, n: int, k: int = 4) -> np.ndarray:
    # Images of varying quality: mostly diagonal, some confusion, class 0 (void) column only.
    conf = np.zeros((n, k, k), np.int64)
    for i in range(n):
        quality = rng.uniform(0.4, 0.95)
        for c in range(1, k):
            total = int(rng.integers(50, 500))
            right = int(total * quality)
            conf[i, c, c] = right
            conf[i, c, rng.integers(1, k)] += total - right
    return conf


def test_identical_images_give_a_zero_width_interval_at_the_miou() -> None:
    conf = np.repeat(_random_confusions(np.random.default_rng(0), 1), 12, axis=0)
    lo, hi = bootstrap_miou_ci(conf)
    miou = metrics_from_confusion(conf.sum(0)).miou
    assert lo == pytest.approx(miou) and hi == pytest.approx(miou)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(8, 60))
def test_interval_brackets_the_pooled_miou_and_narrows_with_more_images(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    conf = _random_confusions(rng, n)
    lo, hi = bootstrap_miou_ci(conf, seed=1)
    miou = metrics_from_confusion(conf.sum(0)).miou
    assert lo <= miou <= hi and lo < hi
    assert (lo, hi) == bootstrap_miou_ci(conf, seed=1)  # seeded
    more = np.concatenate([conf] * 16)  # the same images, 16 times as many
    lo16, hi16 = bootstrap_miou_ci(more, seed=1)
    assert hi16 - lo16 < 0.5 * (hi - lo)  # ~1/4 the width in theory


def test_bootstrap_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        bootstrap_miou_ci(np.zeros((0, 3, 3)))
    with pytest.raises(ValueError):
        bootstrap_miou_ci(np.zeros((2, 3, 3)), level=1.0)


def test_evaluate_keeps_per_image_confusions_and_reports_an_interval() -> None:
    rng = np.random.default_rng(3)
    images = [grid_image(rng, 32, cell=8) for _ in range(6)]
    torch.manual_seed(0)
    net = SegmentationModule(width="tiny", num_classes=6, dropout_p=0.5)
    with torch.no_grad():  # a fresh net predicts one class everywhere: give it varied outputs
        for name, p in net.named_parameters():
            p.zero_() if name.endswith("bias") else p.normal_(0.0, 1.0)
    result = evaluate(checkpoint_or_module=net, images=images, num_classes=6, batch_size=4)
    assert result.per_image_confusion is not None and result.miou_ci is not None
    assert result.per_image_confusion.shape == (6, 6, 6)
    np.testing.assert_array_equal(result.per_image_confusion.sum(0), result.confusion)
    for conf, image in zip(result.per_image_confusion, images, strict=True):
        assert conf.sum() == int((image.mask != 0).sum())
    lo, hi = result.miou_ci
    assert lo <= result.miou <= hi
    # MC-mean predictions: T dropout samples averaged.
    mc = evaluate(checkpoint_or_module=net, images=images, num_classes=6, mc_samples=8)
    assert mc.confusion.sum() == result.confusion.sum()
    assert not np.array_equal(mc.confusion, result.confusion)  # p = 0.5: the mean differs


def test_the_history_row_carries_the_interval(client, operator, db_session) -> None:  # type: ignore[no-untyped-def]
    from service.core.models import Environment, ModelVersion
    from service.jobs.versions import evaluation_row
    from service.learning.evaluation import EvalResult
    from service.learning.history import rows
    from tests.support.api import TINY_ENV

    env_id = client.post("/environments", json=TINY_ENV, headers=operator).json()["id"]
    version = ModelVersion(environment_id=env_id, version=1, checkpoint_path="x.ckpt",
                           width="tiny")
    db_session.add(version)
    db_session.flush()
    conf = np.zeros((4, 3, 3), np.int64)
    conf[:, 1, 1], conf[:, 2, 2], conf[1:, 2, 1] = 5, 4, 1
    lo, hi = bootstrap_miou_ci(conf)
    scores = EvalResult(metrics_from_confusion(conf.sum(0)).miou, 0.9, {1: 0.8}, conf.sum(0),
                        conf, (lo, hi))
    row = evaluation_row(scores, environment_id=env_id, mission_id=None,
                         model_version_id=version.id, job_id=0)
    row.job_id = None  # no job: stored directly
    db_session.add(row)
    db_session.commit()
    env = db_session.get(Environment, env_id)
    (row,) = rows(db_session, env)
    assert (row.miou_ci_low, row.miou_ci_high, row.test_images) == (lo, hi, 4)
    assert row.miou_ci_low <= row.miou <= row.miou_ci_high
