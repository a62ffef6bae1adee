"""Labelled pretraining datasets cut from a synthetic world, written in the layout the
service's ``ipp pretrain --dataset`` and ``POST /environments/{id}/pretraining-images``
read: ``train|val/images/NAME.png`` (RGB) and ``train|val/labels/NAME.png`` (class ids)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from mission_sim.client import GroundStation
from mission_sim.vehicle import encode_png
from mission_sim.world import StyleName, generate_world

Split = Literal["train", "val"]


@dataclass(frozen=True)
class Crop:
    split: Split
    name: str
    rgb: npt.NDArray[np.uint8]
    labels: npt.NDArray[np.uint8]


def world_crops(
    *,
    style: StyleName,
    size: int,
    seed: int,
    resolution_m: float,
    crop_px: int,
    train: int = 256,
    val: int = 16,
) -> Iterator[Crop]:
    """Random ``crop_px``-sized crops of a generated world: the left 80 % for training, the
    right edge for validation (they overlap only where the world is barely larger than a
    crop). With the source style this stands in for the paper's Cityscapes pretraining."""
    world = generate_world(size=size, seed=seed, style=style, resolution_m=resolution_m)
    rng = np.random.default_rng(seed)
    side = world.labels.shape[0]
    split_col = int(side * 0.8)
    bounds: tuple[tuple[Split, int, int, int], ...] = (
        ("train", train, 0, split_col),
        ("val", val, min(split_col, side - crop_px), side),
    )
    for split, n, col_lo, col_hi in bounds:
        rows = rng.integers(0, side - crop_px + 1, n)
        cols = rng.integers(col_lo, max(col_lo + 1, col_hi - crop_px + 1), n)
        for i, (r, c) in enumerate(zip(rows, cols, strict=True)):
            yield Crop(
                split=split,
                name=f"{style}-{seed}-{split}-{i:05d}",
                rgb=np.ascontiguousarray(world.rgb[r : r + crop_px, c : c + crop_px]),
                labels=np.ascontiguousarray(world.labels[r : r + crop_px, c : c + crop_px]),
            )


def write_dataset(crops: Iterator[Crop], out: Path) -> int:
    """Write the crops as PNG files; returns how many were written."""
    count = 0
    for crop in crops:
        for kind, array in (("images", crop.rgb), ("labels", crop.labels)):
            target = out / crop.split / kind / f"{crop.name}.png"
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(encode_png(array))
        count += 1
    return count


def upload_dataset(client: GroundStation, env_id: int, folder: Path) -> int:
    """Upload a dataset folder written by :func:`write_dataset`; returns the image count."""
    count = 0
    for split in ("train", "val"):
        for image in sorted((folder / split / "images").glob("*.png")):
            client.upload_pretraining_image(
                env_id,
                name=image.stem,
                image_png=image.read_bytes(),
                labels_png=(folder / split / "labels" / image.name).read_bytes(),
                split=split,
            )
            count += 1
    return count
