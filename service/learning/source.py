"""The pretraining set: dense crops of a synthetic *source*-style world. It stands in for
Cityscapes in the paper: a different domain than the mission world (target style)."""

from __future__ import annotations

import numpy as np

from mission_sim.world import generate_world
from service.learning.data import LabelledImage
from service.profiles import Profile


def source_training_set(
    profile: Profile, *, train_crops: int = 256, val_crops: int = 16
) -> tuple[list[LabelledImage], list[LabelledImage]]:
    """Random camera-sized crops: the left 80 % of the world for training, the right edge
    for validation (they overlap only where the world is barely larger than a crop)."""
    world = generate_world(
        size=profile.world_size_px,
        seed=profile.source_seed,
        style="source",
        resolution_m=profile.resolution_m,
    )
    rng = np.random.default_rng(profile.source_seed)
    size, px = world.labels.shape[0], profile.camera_px
    split = int(size * 0.8)

    def crops(n: int, col_lo: int, col_hi: int) -> list[LabelledImage]:
        rows = rng.integers(0, size - px + 1, n)
        cols = rng.integers(col_lo, max(col_lo + 1, col_hi - px + 1), n)
        return [
            LabelledImage(
                rgb=np.ascontiguousarray(world.rgb[r : r + px, c : c + px]),
                mask=np.ascontiguousarray(world.labels[r : r + px, c : c + px]),
                source="human",
            )
            for r, c in zip(rows, cols, strict=True)
        ]

    return crops(train_crops, 0, split), crops(val_crops, min(split, size - px), size)
