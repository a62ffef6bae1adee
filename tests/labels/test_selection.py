"""Pixel selection: region impurity (Eq. 4), top-share sampling and the label strategies."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.labels.selection import (
    HUMAN_STRATEGIES,
    PSEUDO_STRATEGIES,
    region_impurity,
    sample_top_share,
    scale_alpha,
    select_human_pixels,
    select_pseudo_pixels,
)


def impurity_by_definition(
    labels: npt.NDArray[np.int64], num_classes: int, radius: int
) -> npt.NDArray[np.float64]:
    """Eq. 4 read literally: loop over pixels, histogram of the border-clipped window."""
    height, width = labels.shape
    out = np.zeros((height, width))
    for m in range(height):
        for n in range(width):
            window = labels[
                max(0, m - radius) : m + radius + 1, max(0, n - radius) : n + radius + 1
            ]
            total = window.size
            for k in range(num_classes):
                c = int((window == k).sum())
                if c:
                    out[m, n] -= c / total * math.log(c / total)
    return out


def as_set(pixels: npt.NDArray[np.int64]) -> set[tuple[int, int]]:
    return {(int(r), int(c)) for r, c in pixels}


def assert_distinct_in_bounds(pixels: npt.NDArray[np.int64], shape: tuple[int, int]) -> None:
    assert pixels.ndim == 2 and pixels.shape[1] == 2
    assert np.issubdtype(pixels.dtype, np.integer)
    assert len(as_set(pixels)) == len(pixels)
    if len(pixels):
        assert pixels[:, 0].min() >= 0 and pixels[:, 0].max() < shape[0]
        assert pixels[:, 1].min() >= 0 and pixels[:, 1].max() < shape[1]


@settings(max_examples=150, deadline=None)
@given(
    height=st.integers(1, 12),
    width=st.integers(1, 12),
    num_classes=st.integers(1, 7),
    radius=st.integers(1, 2),
    seed=st.integers(0, 2**32 - 1),
)
def test_region_impurity_matches_definition(
    height: int, width: int, num_classes: int, radius: int, seed: int
) -> None:
    labels = np.random.default_rng(seed).integers(0, num_classes, (height, width))
    got = region_impurity(labels.astype(np.uint8), num_classes, radius)
    assert got.dtype == np.float32 and got.shape == (height, width)
    np.testing.assert_allclose(got, impurity_by_definition(labels, num_classes, radius), atol=1e-5)


def test_uniform_map_has_zero_impurity() -> None:
    labels = np.full((20, 30), 3, dtype=np.uint8)
    assert np.all(region_impurity(labels, 7) == 0.0)


def test_border_window_normalised_by_in_image_pixels() -> None:
    # Corner pixel of a 3×3-window map: in-image window is 2×2 with classes {0, 1, 1, 1}.
    labels = np.array([[0, 1, 2], [1, 1, 2], [2, 2, 2]], dtype=np.uint8)
    imp = region_impurity(labels, 3)
    p = np.array([0.25, 0.75])
    assert imp[0, 0] == pytest.approx(-(p * np.log(p)).sum(), abs=1e-6)
    # Centre pixel: full 3×3 window, counts 1, 3, 5 out of 9.
    q = np.array([1, 3, 5]) / 9
    assert imp[1, 1] == pytest.approx(-(q * np.log(q)).sum(), abs=1e-6)


def test_region_impurity_rejects_out_of_range_labels() -> None:
    with pytest.raises(ValueError, match="labels span"):
        region_impurity(np.array([[0, 5]], dtype=np.uint8), 3)


def test_sample_top_share_draws_only_from_the_top_share() -> None:
    rng = np.random.default_rng(0)
    scores = rng.permutation(10_000).reshape(100, 100).astype(np.float32)
    pixels = sample_top_share(scores, 50, 0.05, rng)
    assert_distinct_in_bounds(pixels, (100, 100))
    assert len(pixels) == 50
    assert scores[pixels[:, 0], pixels[:, 1]].min() >= 10_000 - 500
    low = sample_top_share(scores, 50, 0.05, rng, highest=False)
    assert len(low) == 50 and scores[low[:, 0], low[:, 1]].max() < 500


def test_sample_top_share_is_uniform_within_the_share() -> None:
    rng = np.random.default_rng(1)
    scores = np.arange(400, dtype=np.float64).reshape(20, 20)
    hits = np.zeros(400)
    for _ in range(400):
        px = sample_top_share(scores, 5, 0.1, rng)
        hits[px[:, 0] * 20 + px[:, 1]] += 1
    top = hits[360:]
    assert hits[:360].sum() == 0
    assert top.min() > 0 and top.max() < 3 * top.mean()  # spread over all 40, not just the best


def test_sample_top_share_breaks_ties_at_random() -> None:
    rng = np.random.default_rng(2)
    scores = np.zeros((10, 10))
    scores[0, 0] = 1.0  # one clear winner, 99 tied: the second pick must vary
    seen = set()
    for _ in range(50):
        px = sample_top_share(scores, 2, 0.0, rng)
        assert (0, 0) in as_set(px)
        seen |= as_set(px) - {(0, 0)}
    assert len(seen) > 10


def test_sample_top_share_respects_valid_mask_and_small_valid_sets() -> None:
    rng = np.random.default_rng(3)
    scores = rng.random((30, 30))
    valid = np.zeros((30, 30), dtype=bool)
    valid[5:10, 5:10] = True
    px = sample_top_share(scores, 10, 0.1, rng, valid=valid)
    assert len(px) == 10 and valid[px[:, 0], px[:, 1]].all()  # share set enlarged to count
    # The 10 must be the 10 highest valid scores (the 10 % share holds only 3).
    best10 = np.sort(scores[valid])[-10:]
    np.testing.assert_allclose(np.sort(scores[px[:, 0], px[:, 1]]), best10)
    few = sample_top_share(scores, 40, 0.5, rng, valid=valid)
    assert len(few) == 25 and as_set(few) == {(r, c) for r in range(5, 10) for c in range(5, 10)}
    none = sample_top_share(scores, 5, 0.5, rng, valid=np.zeros((30, 30), dtype=bool))
    assert none.shape == (0, 2)
    nan_scores = scores.copy()
    nan_scores[valid] = np.nan
    assert not valid[tuple(sample_top_share(nan_scores, 100, 1.0, rng).T)].any()


@settings(max_examples=60, deadline=None)
@given(
    side=st.sampled_from([7, 64, 130]),
    levels=st.sampled_from([2, 5, 1000, 10**9]),
    count=st.integers(0, 300),
    share=st.sampled_from([0.0, 0.01, 0.05, 0.3, 1.0]),
    highest=st.booleans(),
    masked=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
)
def test_sample_top_share_selects_exactly_the_top_scores(
    side: int, levels: int, count: int, share: float, highest: bool, masked: bool, seed: int
) -> None:
    """With count = top-set size the picks' scores are the sorted top scores, ties included."""
    rng = np.random.default_rng(seed)
    scores = rng.integers(0, levels, (side, side)).astype(np.float32)
    valid = rng.random((side, side)) < 0.7 if masked else np.ones((side, side), dtype=bool)
    n_valid = int(valid.sum())
    top_size = min(n_valid, max(math.ceil(share * n_valid), count))
    px = sample_top_share(scores, top_size, share, rng, valid if masked else None, highest)
    assert_distinct_in_bounds(px, (side, side))
    assert len(px) == top_size
    assert valid[tuple(px.T)].all()
    ordered = np.sort(scores[valid])
    expected = ordered[ordered.size - len(px) :] if highest else ordered[: len(px)]
    np.testing.assert_array_equal(np.sort(scores[tuple(px.T)]), expected)


def test_sample_top_share_rejects_bad_share() -> None:
    with pytest.raises(ValueError, match="share"):
        sample_top_share(np.zeros((2, 2)), 1, 5.0, np.random.default_rng())


def make_prediction(
    rng: np.random.Generator, k: int = 7, size: int = 64
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    logits = rng.normal(size=(k, size, size)).astype(np.float32)
    blocks = 1 + (np.add.outer(np.arange(size) // 16, np.arange(size) // 16) % (k - 1))
    np.put_along_axis(logits, blocks[None], 5.0, axis=0)  # blocky ML labels with noise
    probs = np.exp(logits) / np.exp(logits).sum(0, keepdims=True)
    uncertainty = rng.random((size, size)).astype(np.float32)
    return probs.astype(np.float32), uncertainty


@pytest.mark.parametrize("strategy", [s for s in HUMAN_STRATEGIES if s != "dense"])
def test_human_strategies_return_distinct_in_bounds_pixels(strategy: str) -> None:
    rng = np.random.default_rng(4)
    probs, uncertainty = make_prediction(rng)
    px = select_human_pixels(strategy, probs, uncertainty, 100, 0.05, rng)
    assert_distinct_in_bounds(px, (64, 64))
    assert len(px) == 100


def test_human_strategies_pick_what_they_promise() -> None:
    rng = np.random.default_rng(5)
    probs, uncertainty = make_prediction(rng)
    labels = np.argmax(probs[1:], axis=0) + 1
    impurity = region_impurity(labels, 7)
    threshold = np.sort(impurity.ravel())[::-1][math.ceil(0.05 * impurity.size) - 1]
    ours = select_human_pixels("impurity_random", probs, uncertainty, 50, 0.05, rng)
    assert (impurity[tuple(ours.T)] >= threshold).all()
    top = select_human_pixels("impurity_top", probs, uncertainty, 50, 0.05, rng)
    assert impurity[tuple(top.T)].min() >= np.sort(impurity.ravel())[-50]
    unc = select_human_pixels("uncertainty_random", probs, uncertainty, 50, 0.05, rng)
    assert (uncertainty[tuple(unc.T)] >= np.sort(uncertainty.ravel())[-205]).all()
    ru = select_human_pixels("random_uncertainty", probs, uncertainty, 50, 0.05, rng)
    # The 50 most uncertain of a random 5 % share are far from the global top 50.
    assert uncertainty[tuple(ru.T)].min() < np.sort(uncertainty.ravel())[-50]


def test_human_void_channel_never_drives_the_labels() -> None:
    rng = np.random.default_rng(6)
    probs, uncertainty = make_prediction(rng)
    probs[0] = 10.0  # a void channel that would win everywhere: impurity must still see blocks
    px = select_human_pixels("impurity_top", probs, uncertainty, 20, 0.05, rng)
    labels = np.argmax(probs[1:], axis=0) + 1
    assert region_impurity(labels, 7)[tuple(px.T)].min() > 0


def test_unknown_strategies_raise() -> None:
    rng = np.random.default_rng()
    probs, unc = make_prediction(rng)
    with pytest.raises(ValueError, match="'dense'"):
        select_human_pixels("dense", probs, unc, 10, 0.05, rng)
    with pytest.raises(ValueError, match="'greedy'"):
        select_human_pixels("greedy", probs, unc, 10, 0.05, rng)
    with pytest.raises(ValueError, match="'greedy'"):
        select_pseudo_pixels("greedy", np.ones((4, 4), np.uint8), unc[:4, :4], 2, 0.5, rng)


def make_pseudo(
    rng: np.random.Generator, size: int = 64
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32]]:
    labels = (1 + (np.arange(size)[None] // 11) % 6).repeat(size, 0).astype(np.uint8)
    labels[:, :5] = 0  # unobserved strip
    labels[:10] = 0
    return labels, rng.random((size, size)).astype(np.float32)


@pytest.mark.parametrize("strategy", PSEUDO_STRATEGIES)
def test_pseudo_strategies_pick_only_non_void_pixels(strategy: str) -> None:
    rng = np.random.default_rng(7)
    labels, uncertainty = make_pseudo(rng)
    thresholds = np.full(7, np.inf)  # Dist-Align: every observed pixel below its threshold
    px = select_pseudo_pixels(strategy, labels, uncertainty, 150, 0.1, rng, thresholds)
    assert_distinct_in_bounds(px, labels.shape)
    if strategy == "none":
        assert px.shape == (0, 2)
        return
    # Dist-Align keeps every pixel under its threshold (here all observed ones), the rest α.
    assert len(px) == (np.count_nonzero(labels) if strategy == "dist_align" else 150)
    assert (labels[tuple(px.T)] != 0).all()


def test_pseudo_uncertainty_random_takes_the_most_certain_share() -> None:
    rng = np.random.default_rng(8)
    labels, uncertainty = make_pseudo(rng)
    px = select_pseudo_pixels("uncertainty_random", labels, uncertainty, 50, 0.1, rng)
    observed = np.sort(uncertainty[labels != 0])
    assert uncertainty[tuple(px.T)].max() <= observed[math.ceil(0.1 * observed.size) - 1]


# Dist-Align: tests/labels/test_dist_align.py


def test_selection_is_deterministic_given_the_generator() -> None:
    probs, unc = make_prediction(np.random.default_rng(11))
    a = select_human_pixels("impurity_random", probs, unc, 30, 0.05, np.random.default_rng(3))
    b = select_human_pixels("impurity_random", probs, unc, 30, 0.05, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)


def test_scale_alpha() -> None:
    assert scale_alpha(1000, 400) == 1000
    assert scale_alpha(1000, 200) == 250
    assert scale_alpha(1000, 800) == 4000
    assert scale_alpha(1000, 5) == 1
    with pytest.raises(ValueError):
        scale_alpha(-1, 400)
