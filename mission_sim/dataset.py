"""Labelled pretraining datasets cut from a synthetic world, written in the layout the
service's ``ipp pretrain --dataset`` and ``POST /environments/{id}/pretraining-images``
read: ``train|val/images/NAME.png`` (RGB) and ``train|val/labels/NAME.png`` (class ids),
with a ``classes.yaml`` beside them where the labels hold a taxonomy of their own."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import yaml

from mission_sim.client import GroundStation
from mission_sim.vehicle import encode_png
from mission_sim.world import StyleName, generate_world
from mission_sim.world.oblique import oblique_view, random_camera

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


def oblique_crops(
    *,
    style: StyleName,
    size: int,
    seed: int,
    resolution_m: float,
    crop_px: int,
    train: int = 256,
    val: int = 16,
) -> Iterator[Crop]:
    """Oblique views (mission_sim.world.oblique) of a generated world, labelled in the
    street taxonomy (write them with its ``street_class_table``): a pretraining set whose
    view *and* classes differ from the missions', as Cityscapes does from Potsdam."""
    world = generate_world(size=size, seed=seed, style=style, resolution_m=resolution_m)
    rng = np.random.default_rng([seed, 2])
    splits: tuple[tuple[Split, int], ...] = (("train", train), ("val", val))
    for split, n in splits:
        for i in range(n):
            rgb, labels = oblique_view(world, random_camera(world, rng), crop_px)
            yield Crop(split=split, name=f"oblique-{style}-{seed}-{split}-{i:05d}", rgb=rgb,
                       labels=labels)  # fmt: skip


def write_dataset(
    crops: Iterator[Crop], out: Path, class_table: dict[str, Any] | None = None
) -> int:
    """Write the crops as PNG files, and ``class_table`` as ``classes.yaml`` where the
    labels are not the area's ids; returns how many crops were written."""
    if class_table is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "classes.yaml").write_text(yaml.safe_dump(class_table, sort_keys=False))
    count = 0
    for crop in crops:
        for kind, array in (("images", crop.rgb), ("labels", crop.labels)):
            target = out / crop.split / kind / f"{crop.name}.png"
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(encode_png(array))
        count += 1
    return count


def upload_dataset(client: GroundStation, env_id: int, folder: Path) -> int:
    """Upload a dataset folder written by :func:`write_dataset` (its class table first,
    where it has one); returns the image count."""
    table = folder / "classes.yaml"
    if table.is_file():
        client.put_pretraining_classes(env_id, yaml.safe_load(table.read_text()))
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
