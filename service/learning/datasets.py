"""Labelled datasets on disk for pretraining: a folder of RGB PNGs and class-id PNGs.

Layout (the shape of Cityscapes-like sets and of tiles users cut themselves)::

    DIR/images/NAME.png    RGB
    DIR/labels/NAME.png    one channel, each pixel a class id of the area (void = 0)

or, with an explicit validation split, ``DIR/train/images``, ``DIR/train/labels``,
``DIR/val/images``, ``DIR/val/labels``. Without one, every 16th image (by name) is held out
for validation. Images of one split share one size (they are batched together).
"""

from __future__ import annotations

import hashlib
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.core.errors import AppError, Unprocessable
from service.core.images import MAX_DECODE_PIXELS, decode_label_png, decode_rgb_png
from service.core.models import Environment
from service.learning.data import LabelledImage

__all__ = [
    "SPLITS",
    "DatasetError",
    "LabelledDataset",
    "dataset_files",
    "labelled_pair",
    "read_dataset",
    "validate_pair",
]

SPLITS = ("train", "val")
VAL_EVERY = 16


class DatasetError(ValueError):
    """A dataset folder that cannot be read; the message names the bad file."""


@dataclass(frozen=True)
class LabelledDataset:
    train: list[LabelledImage]
    val: list[LabelledImage]
    content_hash: str


def dataset_files(root: Path) -> dict[str, list[tuple[Path, Path]]]:
    """(image, label) path pairs per split, matched by file name."""
    if not root.is_dir():
        raise DatasetError(f"dataset folder {root} does not exist")
    if (root / "train").is_dir():
        split_dirs = {s: root / s for s in SPLITS}
        if not (root / "val").is_dir():
            raise DatasetError(f"{root} has train/ but no val/ folder")
    else:
        split_dirs = {"all": root}
    pairs = {split: _pairs(folder) for split, folder in split_dirs.items()}
    if "all" in pairs:
        every = pairs.pop("all")
        held_out = every[VAL_EVERY - 1 :: VAL_EVERY] or every[-1:]
        held = set(held_out)
        pairs = {"train": [p for p in every if p not in held] or every, "val": held_out}
    return pairs


def _pairs(folder: Path) -> list[tuple[Path, Path]]:
    images_dir, labels_dir = folder / "images", folder / "labels"
    for needed in (images_dir, labels_dir):
        if not needed.is_dir():
            raise DatasetError(f"{needed} is missing (expected images/ and labels/ folders)")
    images = {p.name: p for p in images_dir.glob("*.png")}
    labels = {p.name: p for p in labels_dir.glob("*.png")}
    if not images:
        raise DatasetError(f"{images_dir} holds no PNG images")
    unmatched = sorted(set(images) ^ set(labels))
    if unmatched:
        name = unmatched[0]
        where = labels_dir if name in images else images_dir
        raise DatasetError(f"{where / name} is missing ({len(unmatched)} unmatched file(s))")
    return [(images[name], labels[name]) for name in sorted(images)]


def validate_pair(
    image_png: bytes,
    labels_png: bytes,
    class_ids: Collection[int],
    *,
    name: str,
    max_pixels: int = MAX_DECODE_PIXELS,
) -> LabelledImage:
    """Decode one image and its label mask (both bounded by their headers before any pixel is
    inflated: at most ``max_pixels``, the labels the image's pixel count); errors name the
    file and the bad value."""
    try:
        rgb = decode_rgb_png(image_png, f"{name} image", max_pixels=max_pixels)
        height, width = rgb.shape[:2]
        mask = decode_label_png(labels_png, f"{name} labels", max_pixels=height * width)
    except AppError as exc:
        raise DatasetError(exc.detail) from exc
    if mask.shape != rgb.shape[:2]:
        raise DatasetError(
            f"{name}: labels are {mask.shape[1]}x{mask.shape[0]} px but the image is "
            f"{rgb.shape[1]}x{rgb.shape[0]}"
        )
    unknown = sorted(set(np.unique(mask).tolist()) - set(class_ids))
    if unknown:
        raise DatasetError(f"{name}: labels hold class ids {unknown} not among {sorted(class_ids)}")
    return LabelledImage(rgb=rgb, mask=mask, source="human")


def labelled_pair(
    env: Environment, image_png: bytes, labels_png: bytes, *, name: str, max_pixels: int
) -> LabelledImage:
    """:func:`validate_pair` against an area's classes, for an upload: 422 naming the file."""
    try:
        return validate_pair(
            image_png,
            labels_png,
            {int(c["id"]) for c in env.classes},
            name=name,
            max_pixels=max_pixels,
        )
    except DatasetError as exc:
        raise Unprocessable(str(exc)) from exc


def read_dataset(root: Path, class_ids: Collection[int]) -> LabelledDataset:
    """Every image of the folder, checked, and a hash of its content (the cache key)."""
    digest = hashlib.sha256()
    splits: dict[str, list[LabelledImage]] = {}
    for split, pairs in dataset_files(root).items():
        images = []
        for image_path, label_path in pairs:
            image_png, labels_png = image_path.read_bytes(), label_path.read_bytes()
            images.append(validate_pair(image_png, labels_png, class_ids, name=str(image_path)))
            for part in (split, image_path.name, image_png, labels_png):
                chunk = part.encode() if isinstance(part, str) else part
                digest.update(hashlib.sha256(chunk).digest())
        sizes = sorted({image.size for image in images})
        if len(sizes) > 1:
            raise DatasetError(
                f"{root} {split} images have different sizes {sizes}; one split is batched "
                "together and must share one size"
            )
        splits[split] = images
    return LabelledDataset(splits["train"], splits["val"], digest.hexdigest()[:16])
