"""Labelled datasets on disk for pretraining: a folder of RGB PNGs and class-id PNGs.

Layout (the shape of Cityscapes-like sets and of tiles users cut themselves)::

    DIR/images/NAME.png    RGB
    DIR/labels/NAME.png    one channel, each pixel a class id of the area (void = 0)

or, with an explicit validation split, ``DIR/train/images``, ``DIR/train/labels``,
``DIR/val/images``, ``DIR/val/labels``. Without one, every 16th image (by name) is held out
for validation. Images of one split share one size (they are batched together).

A dataset with a taxonomy of its own (the paper pretrains on Cityscapes' classes) carries a
class table beside the images, ``DIR/classes.yaml`` (or ``.json``)::

    void: 255                      # optional: the id of unlabelled pixels
    classes:
      - {id: 0, name: road, area: impervious surfaces}   # area: the area class it is
      - {id: 1, name: building}    # no area: the area class of the same name, if any
      - {id: 2, name: sky, area: null}                   # explicitly none

Its labels then hold those ids; the network pretrains on those classes, and the area's model
takes everything but the classifier head, whose rows are copied for the area classes a
dataset class maps to and freshly initialised for the rest (service.learning.transfer).
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from service.core.errors import AppError, Unprocessable
from service.core.images import MAX_DECODE_PIXELS, decode_label_png, decode_rgb_png
from service.core.models import Environment
from service.learning.data import LabelledImage

__all__ = [
    "CLASS_TABLE_NAMES",
    "SPLITS",
    "ClassTable",
    "DatasetClass",
    "DatasetError",
    "LabelledDataset",
    "dataset_files",
    "labelled_pair",
    "parse_class_table",
    "read_class_table",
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


CLASS_TABLE_NAMES = ("classes.yaml", "classes.yml", "classes.json")


@dataclass(frozen=True)
class DatasetClass:
    id: int
    name: str
    area: str | None  # the area class it is (by name); None: none
    explicit: bool  # ``area`` was given in the table (else: matched by name)


@dataclass(frozen=True)
class ClassTable:
    """A dataset's own classes (``classes.yaml``); ``void`` the id of unlabelled pixels."""

    classes: tuple[DatasetClass, ...]
    void: int | None
    source: Path

    @property
    def label_ids(self) -> set[int]:
        """The ids its labels may hold."""
        return {c.id for c in self.classes} | ({self.void} if self.void is not None else set())

    @property
    def num_classes(self) -> int:
        """The width of a head over these ids, void included (one past the largest id)."""
        return max(self.label_ids) + 1

    @property
    def void_id(self) -> int:
        """The id training ignores: the table's void, else one no label holds."""
        if self.void is not None:
            return self.void
        return next(i for i in range(self.num_classes + 1) if i not in self.label_ids)

    def as_mapping(self) -> dict[str, object]:
        """The table as ``classes.yaml`` holds it (``area`` only where it was given)."""
        entries: list[dict[str, object]] = []
        for c in self.classes:
            entry: dict[str, object] = {"id": c.id, "name": c.name}
            if c.explicit:
                entry["area"] = c.area
            entries.append(entry)
        return {"void": self.void, "classes": entries}

    def fingerprint(self) -> str:
        """What the pretraining fit depends on (its cache key)."""
        return json.dumps([[c.id, c.name] for c in self.classes] + [self.void])


def read_class_table(root: Path) -> ClassTable | None:
    """The dataset's own class table, or None where it has none (its labels are then the
    area's ids). DatasetError naming the file and the bad entry."""
    found = [root / name for name in CLASS_TABLE_NAMES if (root / name).is_file()]
    if not found:
        return None
    if len(found) > 1:
        raise DatasetError(f"{root} has {[p.name for p in found]}: give one class table")
    path = found[0]
    try:
        loaded = yaml.safe_load(path.read_text())  # YAML reads JSON too
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path} is not YAML or JSON: {exc}") from None
    return parse_class_table(loaded, path)


def parse_class_table(loaded: object, path: Path) -> ClassTable:
    """A class table from its parsed mapping (``path`` names it in errors)."""
    if not isinstance(loaded, dict) or not isinstance(loaded.get("classes"), list):
        raise DatasetError(f"{path} must hold a mapping with a `classes` list")
    unknown = sorted(set(loaded) - {"classes", "void"})
    if unknown:
        raise DatasetError(f"{path}: unknown key(s) {unknown}; it takes `classes` and `void`")
    void = _label_id(loaded.get("void"), path, "void", optional=True)
    classes: list[DatasetClass] = []
    for i, entry in enumerate(loaded["classes"]):
        where = f"classes[{i}]"
        if not isinstance(entry, dict) or set(entry) - {"id", "name", "area"}:
            raise DatasetError(f"{path} {where}: give {{id, name}} and optionally area")
        name = entry.get("name")
        if not isinstance(name, str) or not name.strip():
            raise DatasetError(f"{path} {where}: name {name!r} is not a non-empty string")
        explicit = "area" in entry
        target = entry["area"] if explicit else name
        if target is not None and not isinstance(target, str):
            raise DatasetError(f"{path} {where}: area {target!r} is not a class name or null")
        class_id = _label_id(entry.get("id"), path, f"{where}.id")
        assert class_id is not None  # not optional
        classes.append(
            DatasetClass(
                id=class_id,
                name=name.strip(),
                area=target.strip() if target else None,
                explicit=explicit,
            )
        )
    if not classes:
        raise DatasetError(f"{path}: `classes` is empty")
    ids = [c.id for c in classes]
    for label, values in (("id", ids), ("name", [c.name.lower() for c in classes])):
        twice = [v for v, n in Counter(values).items() if n > 1]
        if twice:
            raise DatasetError(f"{path}: class {label} {twice[0]!r} appears twice")
    if void is not None and void in ids:
        raise DatasetError(f"{path}: void {void} is also a class id")
    return ClassTable(tuple(classes), void, path)


def _label_id(value: object, path: Path, where: str, *, optional: bool = False) -> int | None:
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 255:
        raise DatasetError(f"{path} {where}: {value!r} is not a label id (an integer 0..255)")
    return value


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
    env: Environment,
    image_png: bytes,
    labels_png: bytes,
    *,
    name: str,
    max_pixels: int,
    class_ids: Collection[int] | None = None,
) -> LabelledImage:
    """:func:`validate_pair` against an area's classes (or ``class_ids``, a dataset's own),
    for an upload: 422 naming the file."""
    try:
        return validate_pair(
            image_png,
            labels_png,
            {int(c["id"]) for c in env.classes} if class_ids is None else class_ids,
            name=name,
            max_pixels=max_pixels,
        )
    except DatasetError as exc:
        raise Unprocessable(str(exc)) from exc


def read_dataset(root: Path, class_ids: Collection[int]) -> LabelledDataset:
    """Every image of the folder, checked (its labels hold ``class_ids``), and a hash of its
    content (the cache key)."""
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
