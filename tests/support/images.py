"""Toy labelled images for the training tests: each class has a colour, so a tiny network
learns the task in a few steps."""

from __future__ import annotations

import numpy as np

from service.learning.data import LabelledImage

# Class colours (index = class id, 0 = void); the toy task maps colour → class.
COLOURS = np.array(
    [[0, 0, 0], [255, 255, 255], [0, 0, 255], [0, 255, 255], [0, 255, 0], [255, 255, 0]],
    dtype=np.uint8,
)


def grid_image(
    rng: np.random.Generator,
    size: int = 32,
    cell: int = 16,
    labelled: float = 1.0,
    source: str = "human",
) -> LabelledImage:
    """A grid of uniformly coloured cells (random class each), mildly noisy; a share labelled."""
    n = size // cell
    classes = rng.integers(1, len(COLOURS), (n, n)).repeat(cell, 0).repeat(cell, 1)
    noise = rng.integers(-20, 21, (size, size, 3))
    rgb = np.clip(COLOURS[classes].astype(np.int64) + noise, 0, 255).astype(np.uint8)
    mask = np.where(rng.random((size, size)) < labelled, classes, 0).astype(np.uint8)
    return LabelledImage(rgb=rgb, mask=mask, source=source)  # type: ignore[arg-type]


def squares_image(
    rng: np.random.Generator, size: int = 32, labelled: float = 1.0, source: str = "human"
) -> LabelledImage:
    """Coloured rectangles on a class-1 background, mildly noisy; a share of pixels labelled."""
    classes = np.ones((size, size), dtype=np.uint8)
    for _ in range(4):
        r, c = rng.integers(0, size - 8, 2)
        h, w = rng.integers(6, 16, 2)
        classes[r : r + h, c : c + w] = rng.integers(2, len(COLOURS))
    noise = rng.integers(-20, 21, (size, size, 3))
    rgb = np.clip(COLOURS[classes].astype(np.int64) + noise, 0, 255).astype(np.uint8)
    mask = np.where(rng.random((size, size)) < labelled, classes, 0).astype(np.uint8)
    return LabelledImage(rgb=rgb, mask=mask, source=source)  # type: ignore[arg-type]
