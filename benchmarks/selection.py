"""Milliseconds per 400² frame for region impurity (Eq. 4) + top-share sampling.

Compares ``service.labels.selection`` (OpenCV box filters, O(n) partition) with a naive numpy
baseline in the same run: one-hot labels, np.pad + an explicit loop over the (2r+1)² window
offsets, entropy over all K channels, and a full argsort for the top share.

    .venv/bin/python -m benchmarks.selection [--size 400] [--classes 6] [--repeats 200]
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from service.labels.selection import region_impurity, sample_top_share


def naive_impurity(
    labels: npt.NDArray[np.uint8], num_classes: int, radius: int
) -> npt.NDArray[np.float64]:
    one_hot = (labels[None] == np.arange(num_classes)[:, None, None]).astype(np.float64)
    padded = np.pad(one_hot, ((0, 0), (radius, radius), (radius, radius)))
    inside = np.pad(np.ones(labels.shape), radius)
    counts = np.zeros_like(one_hot)
    n = np.zeros(labels.shape)
    height, width = labels.shape
    for dy in range(2 * radius + 1):
        for dx in range(2 * radius + 1):
            counts += padded[:, dy : dy + height, dx : dx + width]
            n += inside[dy : dy + height, dx : dx + width]
    p = counts / n
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 0, p * np.log(p), 0.0)
    return -terms.sum(0)


def naive_sample(
    scores: npt.NDArray[np.floating], count: int, share: float, rng: np.random.Generator
) -> npt.NDArray[np.int64]:
    order = np.argsort(-scores.ravel(), kind="stable")
    top = order[: max(count, math.ceil(share * scores.size))]
    chosen = rng.choice(top, size=count, replace=False)
    return np.stack(np.divmod(chosen, scores.shape[1]), axis=1)


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e3)


def blocky_labels(rng: np.random.Generator, size: int, num_classes: int) -> npt.NDArray[np.uint8]:
    """Piecewise-constant label map (segments of ~20 px) with 2 % speckle, like a prediction."""
    coarse = rng.integers(0, num_classes, (size // 20 + 1, size // 20 + 1))
    labels = coarse.repeat(20, 0).repeat(20, 1)[:size, :size]
    speckle = rng.random((size, size)) < 0.02
    labels[speckle] = rng.integers(0, num_classes, int(speckle.sum()))
    return labels.astype(np.uint8)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=400)
    parser.add_argument("--classes", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--alpha", type=int, default=1000)
    parser.add_argument("--beta", type=float, default=0.05)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    k, size = args.classes, args.size
    maps = {
        "random labels": rng.integers(0, k, (size, size)).astype(np.uint8),
        "blocky labels": blocky_labels(rng, size, k),
    }
    print(
        f"{size}x{size}, K={k}, r=1, alpha={args.alpha}, beta={args.beta}, median of "
        f"{args.repeats} runs (ms per frame)"
    )
    for name, labels in maps.items():
        np.testing.assert_allclose(
            region_impurity(labels, k), naive_impurity(labels, k, 1), atol=1e-5
        )
        imp = region_impurity(labels, k)
        t_imp = median_ms(lambda lab=labels: region_impurity(lab, k), args.repeats)
        t_smp = median_ms(
            lambda s=imp: sample_top_share(s, args.alpha, args.beta, rng), args.repeats
        )
        t_both = median_ms(
            lambda lab=labels: sample_top_share(
                region_impurity(lab, k), args.alpha, args.beta, rng
            ),
            args.repeats,
        )
        naive_reps = max(5, args.repeats // 10)
        n_imp = median_ms(lambda lab=labels: naive_impurity(lab, k, 1), naive_reps)
        n_both = median_ms(
            lambda lab=labels: naive_sample(naive_impurity(lab, k, 1), args.alpha, args.beta, rng),
            naive_reps,
        )
        print(
            f"  {name:14s} impurity {t_imp:6.2f}  sampling {t_smp:6.2f}  "
            f"impurity+sampling {t_both:6.2f}   | naive impurity {n_imp:7.2f}  "
            f"naive impurity+sampling {n_both:7.2f}  (speed-up x{n_both / t_both:.1f})"
        )


if __name__ == "__main__":
    main()
