"""Dist-Align as the reference computes it (issue 10, 1.5; He et al. 2021 via the authors' code):
global per-class uncertainty thresholds over all pseudo-label images, chosen so that the pseudo
labels' class distribution matches the class frequencies of the dense validation labels; every
pixel below its class's threshold is kept, α per image as the cap."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.labels.selection import (
    DIST_ALIGN_BINS,
    class_frequencies,
    dist_align_thresholds,
    select_pseudo_pixels,
    uncertainty_histograms,
)

K = 4
U_MAX = math.log(K)


def _histograms(images: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    return sum(uncertainty_histograms(lab, unc, K, U_MAX, void_id=0) for lab, unc in images)  # type: ignore[return-value]


def test_class_frequencies_ignore_void() -> None:
    labels = [np.array([[0, 1, 1], [2, 2, 2]], np.uint8), np.array([[3, 0]], np.uint8)]
    np.testing.assert_allclose(class_frequencies(labels, K, void_id=0), [0, 2 / 6, 3 / 6, 1 / 6])
    assert not class_frequencies([np.zeros((3, 3), np.uint8)], K, void_id=0).any()


def test_histograms_count_each_observed_pixel_of_its_class_once() -> None:
    rng = np.random.default_rng(0)
    labels = rng.integers(0, K, (20, 30)).astype(np.uint8)
    unc = (rng.random((20, 30)) * U_MAX).astype(np.float32)
    unc[0, 0] = np.inf  # not finite: not a candidate
    h = uncertainty_histograms(labels, unc, K, U_MAX, void_id=0)
    assert h.shape == (K, DIST_ALIGN_BINS) and h[0].sum() == 0
    ok = np.isfinite(unc)
    for k in range(1, K):
        assert h[k].sum() == np.count_nonzero((labels == k) & ok)


def test_global_thresholds_favour_the_certain_images() -> None:
    # Two images, both all class 1: image A certain, image B uncertain. Per-image splitting gives
    # each α; global thresholds take the most certain pixels of the whole set, all from A.
    a = (np.ones((10, 10), np.uint8), np.full((10, 10), 0.1, np.float32))
    b = (np.ones((10, 10), np.uint8), np.full((10, 10), 0.9, np.float32))
    freq = np.array([0.0, 1.0, 0.0, 0.0])
    thr = dist_align_thresholds(_histograms([a, b]), U_MAX, freq, n_images=2, alpha=40)
    assert 0.1 < thr[1] < 0.9 and thr[2] == thr[3] == -np.inf
    rng = np.random.default_rng(1)
    pa = select_pseudo_pixels("dist_align", *a, 100, 0.05, rng, thr)
    pb = select_pseudo_pixels("dist_align", *b, 100, 0.05, rng, thr)
    assert len(pa) == 100 and len(pb) == 0  # every pixel of A is below the threshold, capped
    pa = select_pseudo_pixels("dist_align", *a, 40, 0.05, rng, thr)
    assert len(pa) == 40  # α per image is the cap


def test_no_pseudo_label_for_a_class_the_validation_labels_lack() -> None:
    labels = np.tile(np.array([1, 2, 3], np.uint8), (12, 4))
    unc = np.full(labels.shape, 0.01, np.float32)
    freq = np.array([0.0, 0.5, 0.5, 0.0])
    thr = dist_align_thresholds(_histograms([(labels, unc)]), U_MAX, freq, n_images=1, alpha=10)
    px = select_pseudo_pixels("dist_align", labels, unc, 10**6, 0.05, np.random.default_rng(2), thr)
    assert set(labels[tuple(px.T)].tolist()) <= {1, 2}
    # A class with too few pixels in the whole set keeps all of them (threshold +inf).
    freq = np.array([0.0, 0.0, 0.0, 1.0])
    thr = dist_align_thresholds(_histograms([(labels, unc)]), U_MAX, freq, n_images=1, alpha=10**4)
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
    # Enough pixels of every class, continuous uncertainties, and a cap that never binds:
    # then the pseudo labels hold n_images * α * f_k pixels of class k (floor, as the reference).
    rng = np.random.default_rng(seed)
    freq = np.array([0.0, *raw]) / sum(raw)
    images = []
    for _ in range(n_images):
        labels = rng.integers(0, K, (40, 40)).astype(np.uint8)
        unc = (rng.random((40, 40)) * U_MAX).astype(np.float32)
        images.append((labels, unc))
    thr = dist_align_thresholds(_histograms(images), U_MAX, freq, n_images=n_images, alpha=alpha)
    got = np.zeros(K, np.int64)
    for labels, unc in images:
        px = select_pseudo_pixels("dist_align", labels, unc, 40 * 40, 0.05, rng, thr)
        assert (labels[tuple(px.T)] != 0).all()
        np.add.at(got, labels[tuple(px.T)], 1)
        # Below the threshold of its class, every such pixel kept.
        below = (labels != 0) & (unc < thr[labels])
        assert len(px) == np.count_nonzero(below)
    target = np.floor(n_images * alpha * freq).astype(np.int64)
    # Exact up to pixels sharing the threshold's histogram bin (continuous values: rarely any).
    assert np.all(np.abs(got - target) <= 2), (got, target)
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
