"""Sparse pixel selection for human and pseudo labels (paper §III-C/D, Eq. 4).

Pure numpy/OpenCV, no I/O. Every selector returns an ``(n, 2)`` int64 array of distinct
``(row, col)`` pixel coordinates. Shares (``beta``) are fractions in ``[0, 1]`` (β = 5 % is
``0.05``). Randomness comes only from the ``np.random.Generator`` passed in.

Human pixel strategies (``HUMAN_STRATEGIES``; ``dense`` labels every pixel and is handled by
the caller):

* ``impurity_random`` (ours): ML labels → region impurity (r = 1) → α uniformly from the β most
  impure pixels.
* ``impurity_top`` (Reg-Imp): the α most impure pixels.
* ``uncertainty_random`` (Unc-Rand): α uniformly from the β most uncertain pixels.
* ``random_uncertainty`` (Rand-Unc): a random β share, then its α most uncertain pixels.
* ``random``: α pixels uniformly.

Pseudo label strategies (``PSEUDO_STRATEGIES``) only ever pick non-void pixels:

* ``uncertainty_random`` (ours): α uniformly from the β lowest-uncertainty pixels.
* ``random``: α uniformly.
* ``dist_align`` (Dist-Align, He et al. 2021 as the authors' reference computes it): global
  per-class uncertainty thresholds (:func:`dist_align_thresholds`) over the human-labelled
  waypoint images, chosen so that there the class distribution matches the class frequencies
  of the dense validation labels at α pixels per image; every pixel of a pseudo-label image
  below its class's threshold is kept, with no per-image cap (α "on average", as the paper
  says).
* ``none``: nothing.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any, Final, cast, get_args

import cv2
import numpy as np
import numpy.typing as npt

from service.core.schemas import HumanStrategy, PseudoStrategy, scale_alpha

__all__ = [
    "HUMAN_STRATEGIES",
    "PSEUDO_STRATEGIES",
    "class_frequencies",
    "dist_align_thresholds",
    "region_impurity",
    "sample_top_share",
    "scale_alpha",
    "select_human_pixels",
    "select_pseudo_pixels",
]

HUMAN_STRATEGIES: Final[tuple[str, ...]] = get_args(HumanStrategy)
PSEUDO_STRATEGIES: Final[tuple[str, ...]] = get_args(PseudoStrategy)

Pixels = npt.NDArray[np.int64]

_U8_MAX: Final[int] = 255
# Strided sample size for the sample-select threshold search in sample_top_share.
_SAMPLE: Final[int] = 2048


def _empty_pixels() -> Pixels:
    return np.empty((0, 2), dtype=np.int64)


def _to_pixels(flat: npt.NDArray[np.intp], width: int) -> Pixels:
    rows, cols = np.divmod(flat.astype(np.int64, copy=False), width)
    return np.stack((rows, cols), axis=1)


def _check_share(share: float) -> None:
    if not 0.0 <= share <= 1.0 or math.isnan(share):
        raise ValueError(f"share has value {share!r}; must be a fraction in [0, 1]")


def _box_sum(image: npt.NDArray[np.uint8], ksize: int, ddepth: int) -> npt.NDArray[Any]:
    out: npt.NDArray[Any] = cv2.boxFilter(
        image,
        ddepth,
        (ksize, ksize),
        normalize=False,
        borderType=cv2.BORDER_CONSTANT,
    )
    return out


def region_impurity(
    labels: npt.NDArray[np.integer], num_classes: int, radius: int = 1
) -> npt.NDArray[np.float32]:
    """Region impurity per pixel: entropy of the class histogram in its (2r+1)² window.

    The window is clipped at the image border and normalised by the number of in-image pixels
    it holds; natural log; 0·log 0 = 0.
    """
    if labels.ndim != 2:
        raise ValueError(f"labels has shape {labels.shape}; expected (H, W)")
    if num_classes < 1:
        raise ValueError(f"num_classes has value {num_classes}; must be >= 1")
    if radius < 0:
        raise ValueError(f"radius has value {radius}; must be >= 0")
    if labels.size == 0:
        return np.zeros(labels.shape, dtype=np.float32)
    low, high = int(labels.min()), int(labels.max())
    if low < 0 or high >= num_classes:
        raise ValueError(f"labels span [{low}, {high}]; must lie in [0, {num_classes - 1}]")
    ksize = 2 * radius + 1
    window = ksize * ksize
    # c·log c by table lookup instead of per-pixel logs; uint8 counts + cv2.LUT up to r = 7.
    c = np.arange(max(window + 1, 256), dtype=np.float64)
    c_log_c = np.zeros(c.size, dtype=np.float32)
    c_log_c[1:] = (c[1:] * np.log(c[1:])).astype(np.float32)
    small = window <= _U8_MAX
    ddepth = cv2.CV_8U if small else cv2.CV_32F

    in_image = _box_sum(np.ones(labels.shape, dtype=np.uint8), ksize, ddepth).astype(np.float32)
    sum_c_log_c = np.zeros(labels.shape, dtype=np.float32)
    for k in range(low, high + 1):
        mask = (labels == k).view(np.uint8)
        if cv2.countNonZero(mask) == 0:
            continue  # absent classes contribute 0·log 0 = 0
        counts = _box_sum(mask, ksize, ddepth)
        if small:
            np.add(sum_c_log_c, cv2.LUT(counts, c_log_c[:256]), out=sum_c_log_c)
        else:
            np.add(sum_c_log_c, c_log_c[np.rint(counts).astype(np.intp)], out=sum_c_log_c)
    # Eq. 4 with p_k = c_k / n: -Σ p_k log p_k = log n - (1/n) Σ c_k log c_k.
    impurity = np.log(in_image) - sum_c_log_c / in_image
    np.maximum(impurity, 0.0, out=impurity)  # float rounding can give -1e-7 for pure windows
    result: npt.NDArray[np.float32] = impurity.astype(np.float32, copy=False)
    return result


def sample_top_share(
    scores: npt.NDArray[np.floating] | npt.NDArray[np.integer],
    count: int,
    share: float,
    rng: np.random.Generator,
    valid: npt.NDArray[np.bool_] | None = None,
    highest: bool = True,
) -> Pixels:
    """Draw ``count`` distinct pixels uniformly from the top ``share`` of valid pixels.

    The top set holds the ``ceil(share * n_valid)`` valid pixels with the highest (or, with
    ``highest=False``, lowest) scores, enlarged in score order to ``min(count, n_valid)`` when
    smaller, so fewer than ``count`` pixels come back only when fewer valid pixels exist. Ties at
    the threshold are broken uniformly at random. Non-finite scores count as invalid.
    """
    if scores.ndim != 2:
        raise ValueError(f"scores has shape {scores.shape}; expected (H, W)")
    if valid is not None and valid.shape != scores.shape:
        raise ValueError(f"valid has shape {valid.shape}; scores has {scores.shape}")
    if count < 0:
        raise ValueError(f"count has value {count}; must be >= 0")
    _check_share(share)
    # Integers become float64 (exact below 2**53) so that they can be negated and use -inf.
    flat: npt.NDArray[np.floating] = np.asarray(
        scores.ravel(), dtype=scores.dtype if np.issubdtype(scores.dtype, np.floating) else float
    )
    keyed = flat if highest else -flat  # larger key = better
    ok = np.isfinite(keyed)
    if valid is not None:
        ok &= valid.ravel()
    n_valid = int(np.count_nonzero(ok))
    if count == 0 or n_valid == 0:
        return _empty_pixels()
    top_size = min(n_valid, max(math.ceil(share * n_valid), count))
    if top_size == n_valid:
        top = np.flatnonzero(ok)
    else:
        if n_valid < keyed.size:
            keyed = np.where(ok, keyed, -np.inf)
        top = _top_indices(keyed, top_size, rng)
    chosen = top if count >= top.size else rng.choice(top, size=count, replace=False)
    return _to_pixels(chosen, scores.shape[1])


def _top_indices(
    keyed: npt.NDArray[np.floating], size: int, rng: np.random.Generator
) -> npt.NDArray[np.intp]:
    """Indices of the ``size`` largest keys (0 < size < len), ties at the threshold at random.

    Sample-select: a sorted strided sample gives a key ``low`` that is, with high probability,
    just below the threshold; only the candidates >= ``low`` are partitioned (np.partition is
    O(n) but slow on the many ties of discrete scores such as region impurity). The result is
    exact either way: a bad sample only falls back to partitioning everything.
    """
    n = keyed.size
    candidates: npt.NDArray[np.intp] | None = None
    low = -np.inf
    if n >= 4 * _SAMPLE:
        sample = np.sort(keyed[:: n // _SAMPLE])
        p = size / n
        pos = math.floor(sample.size * (1 - p) - 4 * math.sqrt(sample.size * p * (1 - p))) - 2
        if pos >= 0 and np.isfinite(sample[pos]):
            low = float(sample[pos])
            candidates = np.flatnonzero(keyed >= low)
            if candidates.size < size:
                candidates, low = None, -np.inf
    values = keyed if candidates is None else keyed[candidates]
    above = values > low
    n_above = int(np.count_nonzero(above))
    if n_above < size:
        threshold = low  # everything above ``low`` is in; the rest comes from the ``low`` ties
    else:
        pool = values[above] if n_above < values.size else values
        kth = pool.size - size
        threshold = float(np.partition(pool, kth)[kth])
    winners = np.flatnonzero(values > threshold)
    tied = np.flatnonzero(values == threshold)
    picked = rng.choice(tied, size=size - winners.size, replace=False)
    local = np.concatenate((winners, picked))
    return local if candidates is None else candidates[local]


def _random_pixels(
    shape: tuple[int, int], count: int, rng: np.random.Generator, valid: npt.NDArray[np.bool_]
) -> Pixels:
    idx = np.flatnonzero(valid)
    count = min(count, idx.size)
    if count <= 0:
        return _empty_pixels()
    return _to_pixels(rng.choice(idx, size=count, replace=False), shape[1])


def _ml_labels(probs: npt.NDArray[np.floating], void_id: int | None) -> npt.NDArray[np.intp]:
    """Maximum-likelihood labels; the void channel never wins (it is never a training target)."""
    num_classes = probs.shape[0]
    if void_id is None or num_classes == 1:
        return cast(npt.NDArray[np.intp], np.argmax(probs, axis=0))
    real = np.delete(np.arange(num_classes), void_id)
    return cast(npt.NDArray[np.intp], real[np.argmax(probs[real], axis=0)])


def select_human_pixels(
    strategy: str,
    probs: npt.NDArray[np.floating],
    uncertainty: npt.NDArray[np.floating],
    alpha: int,
    beta: float,
    rng: np.random.Generator,
    *,
    radius: int = 1,
    void_id: int | None = 0,
) -> Pixels:
    """Pick the pixels a human labels in one image (``probs`` [K,H,W], ``uncertainty`` [H,W]).

    ``dense`` is the caller's business (every pixel); unknown strategies raise ValueError.
    """
    if strategy not in HUMAN_STRATEGIES or strategy == "dense":
        raise ValueError(
            f"human pixel strategy {strategy!r} is not supported here; expected one of "
            f"{[s for s in HUMAN_STRATEGIES if s != 'dense']} ('dense' is handled by the caller)"
        )
    if probs.ndim != 3 or probs.shape[1:] != uncertainty.shape:
        raise ValueError(
            f"probs has shape {probs.shape} and uncertainty {uncertainty.shape}; "
            "expected [K,H,W] and [H,W]"
        )
    _check_share(beta)
    shape = (int(uncertainty.shape[0]), int(uncertainty.shape[1]))
    if strategy in ("impurity_random", "impurity_top"):
        impurity = region_impurity(_ml_labels(probs, void_id), probs.shape[0], radius)
        share = beta if strategy == "impurity_random" else 0.0
        return sample_top_share(impurity, alpha, share, rng)
    if strategy == "uncertainty_random":
        return sample_top_share(uncertainty, alpha, beta, rng)
    if strategy == "random_uncertainty":
        n_pixels = shape[0] * shape[1]
        subset = np.zeros(n_pixels, dtype=bool)
        size = min(n_pixels, max(math.ceil(beta * n_pixels), alpha))
        subset[rng.choice(n_pixels, size=size, replace=False)] = True
        return sample_top_share(uncertainty, alpha, 0.0, rng, valid=subset.reshape(shape))
    return _random_pixels(shape, alpha, rng, np.ones(shape, dtype=bool))


def class_frequencies(
    label_images: Sequence[npt.NDArray[np.integer]], num_classes: int, *, void_id: int = 0
) -> npt.NDArray[np.float64]:
    """Class frequencies [K] of dense label images, void excluded (all zero without real pixels)."""
    counts = np.zeros(num_classes, np.float64)
    for labels in label_images:
        counts += np.bincount(labels.ravel().astype(np.intp), minlength=num_classes)[:num_classes]
    if 0 <= void_id < num_classes:
        counts[void_id] = 0.0
    total = counts.sum()
    return counts / total if total > 0 else counts


def dist_align_thresholds(
    images: Iterable[tuple[npt.NDArray[np.integer], npt.NDArray[np.floating]]],
    frequencies: npt.NDArray[np.floating],
    *,
    alpha: int,
    void_id: int = 0,
) -> npt.NDArray[np.float64]:
    """Dist-Align's global per-class uncertainty thresholds [K] (keep pixels with u <= thr[k]).

    ``images`` are (labels, uncertainty) pairs, the reference's human-labelled waypoint images
    rendered from the map. Over those n images class k gets n_k = floor(n * α * f_k) pixels,
    the n_k least uncertain of its observed (non-void, finite) pixels: its threshold is the
    n_k-th lowest uncertainty among them, exactly (pixels tied with it are kept too, as the
    reference's ``<=`` does); -inf where n_k = 0 (f_k = 0, e.g. void), +inf where fewer than
    n_k pixels are labelled k (all of them are kept).
    """
    freq = np.asarray(frequencies, np.float64)
    if freq.ndim != 1:
        raise ValueError(f"frequencies must be [K], got shape {freq.shape}")
    k = freq.size
    values: list[list[npt.NDArray[np.float32]]] = [[] for _ in range(k)]
    n_images = 0
    for labels, uncertainty in images:
        if labels.shape != uncertainty.shape:
            raise ValueError(f"labels has shape {labels.shape}, uncertainty {uncertainty.shape}")
        n_images += 1
        ok = (labels != void_id) & np.isfinite(uncertainty)
        cls, u = labels[ok].astype(np.intp), uncertainty[ok].astype(np.float32)
        if cls.size and int(cls.max()) >= k:
            raise ValueError(f"labels hold class {int(cls.max())} >= K = {k}")
        order = np.argsort(cls, kind="stable")  # one pass: the values grouped by class
        bounds = np.searchsorted(cls[order], np.arange(k + 1))
        for c in range(k):
            if bounds[c + 1] > bounds[c]:
                values[c].append(u[order[bounds[c] : bounds[c + 1]]])
    out = np.full(k, -np.inf)
    for c in range(k):
        n_c = math.floor(n_images * alpha * freq[c])
        if n_c <= 0:
            continue
        pool = np.concatenate(values[c]) if values[c] else np.empty(0, np.float32)
        values[c] = []  # free as we go
        out[c] = np.inf if n_c > pool.size else float(np.partition(pool, n_c - 1)[n_c - 1])
    return out


def select_pseudo_pixels(
    strategy: str,
    labels: npt.NDArray[np.integer],
    uncertainty: npt.NDArray[np.floating],
    alpha: int,
    beta: float,
    rng: np.random.Generator,
    class_thresholds: npt.NDArray[np.floating] | None = None,
    *,
    void_id: int = 0,
) -> Pixels:
    """Pick the pseudo-labelled pixels of one rendered map image (only non-void pixels).

    ``dist_align`` needs ``class_thresholds`` ([K], from :func:`dist_align_thresholds`); it
    keeps every pixel below its class's threshold, however many (α plays no part here).
    """
    if strategy not in PSEUDO_STRATEGIES:
        raise ValueError(
            f"pseudo label strategy {strategy!r} is unknown; expected one of {PSEUDO_STRATEGIES}"
        )
    if labels.ndim != 2 or labels.shape != uncertainty.shape:
        raise ValueError(
            f"labels has shape {labels.shape} and uncertainty {uncertainty.shape}; "
            "expected equal (H, W)"
        )
    _check_share(beta)
    if strategy == "none" or alpha <= 0:
        return _empty_pixels()
    shape = (int(labels.shape[0]), int(labels.shape[1]))
    observed = (labels != void_id) & np.isfinite(uncertainty)
    if strategy == "random":
        return _random_pixels(shape, alpha, rng, observed)
    if strategy == "dist_align":
        if class_thresholds is None:
            raise ValueError("pseudo label strategy 'dist_align' needs class_thresholds")
        thr = np.asarray(class_thresholds, np.float64)
        if thr.ndim != 1 or (labels.size and int(labels.max()) >= thr.size):
            raise ValueError(
                f"class_thresholds has shape {thr.shape}; expected [K] with K > every label "
                f"(max {int(labels.max()) if labels.size else None})"
            )
        below = observed & (uncertainty <= thr[labels.astype(np.intp)])
        return np.argwhere(below).astype(np.int64)  # all of them, in row-major order
    return sample_top_share(uncertainty, alpha, beta, rng, valid=observed, highest=False)
