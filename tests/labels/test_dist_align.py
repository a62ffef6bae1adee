"""Dist-Align as the reference computes it (He et al. 2021 via the authors' code): global
per-class uncertainty thresholds over the human-labelled images, chosen so that there the class
distribution matches the class frequencies of the dense validation labels at α pixels per image;
every pixel below its class's threshold is kept, with no per-image cap."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.labels.selection import class_frequencies, dist_align_thresholds, select_pseudo_pixels

K = 4
U_MAX = math.log(K)


def test_class_frequencies_ignore_void() -> None:
    labels = [np.array([[0, 1, 1], [2, 2, 2]], np.uint8), np.array([[3, 0]], np.uint8)]
    np.testing.assert_allclose(class_frequencies(labels, K, void_id=0), [0, 2 / 6, 3 / 6, 1 / 6])
    assert not class_frequencies([np.zeros((3, 3), np.uint8)], K, void_id=0).any()


def test_thresholds_are_the_exact_n_k_th_lowest_uncertainty_of_each_class() -> None:
    # Uncertainties packed far closer than any histogram bin (a confident model's mutual
    # information is ~1e-5 nat on most pixels): the threshold is still the exact value.
    rng = np.random.default_rng(0)
    labels = rng.integers(0, K, (30, 40)).astype(np.uint8)
    unc = (rng.random((30, 40)) * 1e-5).astype(np.float32)
    unc[0, 0] = np.inf  # not finite: never a candidate
    freq = np.array([0.0, 0.5, 0.3, 0.2])
    thr = dist_align_thresholds([(labels, unc), (labels, unc)], freq, alpha=50)
    assert thr[0] == -np.inf
    ok = np.isfinite(unc)
    for k in range(1, K):
        n_k = math.floor(2 * 50 * freq[k])
        pool = np.sort(np.concatenate([unc[(labels == k) & ok]] * 2))
        assert thr[k] == pool[n_k - 1]
    with pytest.raises(ValueError, match="K = 4"):
        dist_align_thresholds([(np.full((2, 2), 4, np.uint8), unc[:2, :2])], freq, alpha=1)


def test_global_thresholds_favour_the_certain_images() -> None:
    # Two images, both all class 1: image A certain, image B uncertain. Per-image splitting gives
    # each α; global thresholds take the most certain pixels of the whole set, all from A.
    a = (np.ones((10, 10), np.uint8), np.full((10, 10), 0.1, np.float32))
    b = (np.ones((10, 10), np.uint8), np.full((10, 10), 0.9, np.float32))
    freq = np.array([0.0, 1.0, 0.0, 0.0])
    thr = dist_align_thresholds([a, b], freq, alpha=40)
    assert thr[1] == np.float32(0.1) and thr[2] == thr[3] == -np.inf  # the 80th lowest: in A
    rng = np.random.default_rng(1)
    pb = select_pseudo_pixels("dist_align", *b, 40, 0.05, rng, thr)
    assert len(pb) == 0
    for alpha in (1, 40, 100):  # every pixel of A is below the threshold: all kept, whatever α
        pa = select_pseudo_pixels("dist_align", *a, alpha, 0.05, rng, thr)
        assert len(pa) == 100 and len(np.unique(pa, axis=0)) == 100


def test_thresholds_from_the_labelled_images_apply_uncapped_to_others() -> None:
    # Thresholds set over a "waypoint" image with α = 5 per image, applied to an in-between
    # image whose pixels are all more certain: every one of them is kept (the reference's
    # "on average α"), 400 where a cap would have kept 5.
    rng = np.random.default_rng(3)
    waypoint = (np.ones((20, 20), np.uint8), rng.uniform(0.2, 1.0, (20, 20)).astype(np.float32))
    in_between = (np.ones((20, 20), np.uint8), np.full((20, 20), 0.1, np.float32))
    freq = np.array([0.0, 1.0, 0.0, 0.0])
    thr = dist_align_thresholds([waypoint], freq, alpha=5)
    assert thr[1] == np.sort(waypoint[1].ravel())[4]  # the 5th lowest of the waypoint image
    assert len(select_pseudo_pixels("dist_align", *waypoint, 5, 0.05, rng, thr)) == 5
    px = select_pseudo_pixels("dist_align", *in_between, 5, 0.05, rng, thr)
    assert len(px) == 400


def test_no_pseudo_label_for_a_class_the_validation_labels_lack() -> None:
    labels = np.tile(np.array([1, 2, 3], np.uint8), (12, 4))
    unc = np.full(labels.shape, 0.01, np.float32)
    freq = np.array([0.0, 0.5, 0.5, 0.0])
    thr = dist_align_thresholds([(labels, unc)], freq, alpha=10)
    px = select_pseudo_pixels("dist_align", labels, unc, 10**6, 0.05, np.random.default_rng(2), thr)
    assert set(labels[tuple(px.T)].tolist()) <= {1, 2}
    # A class with too few pixels in the whole set keeps all of them (threshold +inf).
    freq = np.array([0.0, 0.0, 0.0, 1.0])
    thr = dist_align_thresholds([(labels, unc)], freq, alpha=10**4)
    assert thr[3] == np.inf


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n_images=st.integers(1, 6),
    alpha=st.integers(5, 60),
    raw=st.lists(st.floats(0.05, 1.0), min_size=K - 1, max_size=K - 1),
)
def test_the_selected_class_distribution_matches_the_validation_frequencies(
    seed: int, n_images: int, alpha: int, raw: list[float]
) -> None:
    # Enough pixels of every class and continuous uncertainties: then the same images keep
    # n_images * α * f_k pixels of class k (floor, as the reference), however α compares with
    # the per-image counts.
    rng = np.random.default_rng(seed)
    freq = np.array([0.0, *raw]) / sum(raw)
    images = []
    for _ in range(n_images):
        labels = rng.integers(0, K, (40, 40)).astype(np.uint8)
        unc = (rng.random((40, 40)) * U_MAX).astype(np.float32)
        images.append((labels, unc))
    thr = dist_align_thresholds(images, freq, alpha=alpha)
    got = np.zeros(K, np.int64)
    for labels, unc in images:
        px = select_pseudo_pixels("dist_align", labels, unc, alpha, 0.05, rng, thr)
        assert (labels[tuple(px.T)] != 0).all()
        np.add.at(got, labels[tuple(px.T)], 1)
        # Below the threshold of its class, every such pixel kept.
        below = (labels != 0) & (unc <= thr[labels])
        assert len(px) == np.count_nonzero(below)
    target = np.floor(n_images * alpha * freq).astype(np.int64)
    # Exact: continuous values, so no ties at a threshold.
    assert np.array_equal(got, target), (got, target)
    assert got[0] == 0


def test_dist_align_needs_thresholds() -> None:
    labels = np.ones((4, 4), np.uint8)
    unc = np.zeros((4, 4), np.float32)
    with pytest.raises(ValueError, match="class_thresholds"):
        select_pseudo_pixels("dist_align", labels, unc, 3, 0.1, np.random.default_rng(0))
    with pytest.raises(ValueError, match="class_thresholds"):
        select_pseudo_pixels(
            "dist_align", labels, unc, 3, 0.1, np.random.default_rng(0), np.zeros(1)
        )
