"""A world (RGB orthomosaic and its pixel-exact class ids) and its files on disk."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt

from mission_sim.world.classes import (
    CLASS_COLORS,
    CLASS_NAMES,
    NUM_CLASSES,
)

U8 = npt.NDArray[np.uint8]
F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
BoolA = npt.NDArray[np.bool_]
RGB = tuple[int, int, int]
StyleName = Literal["target", "source", "bench"]


class WorldError(ValueError):
    """A world could not be built, read or written; the message names the culprit."""


@dataclass(frozen=True, eq=False)
class World:
    """An orthomosaic and its labels on a grid of ``resolution_m`` metre cells.

    Treat the arrays as read-only; they are shared, not copied.
    """

    rgb: U8
    labels: U8
    resolution_m: float
    style: str
    seed: int | None = None

    def __post_init__(self) -> None:
        if self.rgb.dtype != np.uint8 or self.rgb.ndim != 3 or self.rgb.shape[2] != 3:
            raise WorldError(f"rgb must be HxWx3 uint8, got {self.rgb.shape} {self.rgb.dtype}")
        if self.labels.dtype != np.uint8 or self.labels.shape != self.rgb.shape[:2]:
            raise WorldError(
                f"labels must be uint8 of shape {self.rgb.shape[:2]}, "
                f"got {self.labels.shape} {self.labels.dtype}"
            )
        if not (self.resolution_m > 0 and math.isfinite(self.resolution_m)):
            raise WorldError(f"resolution_m must be a positive number, got {self.resolution_m}")

    @property
    def height(self) -> int:
        """Rows of the grid."""
        return int(self.labels.shape[0])

    @property
    def width(self) -> int:
        """Columns of the grid."""
        return int(self.labels.shape[1])

    @property
    def height_m(self) -> float:
        """Extent along y (rows) in metres."""
        return self.height * self.resolution_m

    @property
    def width_m(self) -> float:
        """Extent along x (columns) in metres."""
        return self.width * self.resolution_m

    def class_mix(self) -> dict[int, float]:
        """Fraction of cells per class id 0..6 (void included)."""
        counts = np.bincount(self.labels.ravel(), minlength=NUM_CLASSES)[:NUM_CLASSES]
        total = float(self.labels.size)
        return {k: float(counts[k]) / total for k in range(NUM_CLASSES)}


# --------------------------------------------------------------------------- files
def colorize(labels: U8) -> U8:
    """Label ids to Potsdam label colours (RGB)."""
    lut = np.zeros((256, 3), np.uint8)
    for k, c in CLASS_COLORS.items():
        lut[k] = c
    return lut[labels]


def _write(path: Path, img: U8) -> None:
    if not cv2.imwrite(str(path), img):
        raise WorldError(f"could not write {path}")


def save_world(world: World, out_dir: Path) -> dict[str, Any]:
    """Write rgb.png, labels.png (ids as grey), preview.png and world.json; return the metadata."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _write(out_dir / "rgb.png", np.ascontiguousarray(world.rgb[..., ::-1]))
    _write(out_dir / "labels.png", world.labels)
    _write(out_dir / "preview.png", np.ascontiguousarray(colorize(world.labels)[..., ::-1]))
    meta: dict[str, Any] = {
        "height": world.height,
        "width": world.width,
        "resolution_m": world.resolution_m,
        "style": world.style,
        "seed": world.seed,
        "class_mix": {str(k): v for k, v in world.class_mix().items()},
        "classes": {
            str(k): {"name": CLASS_NAMES[k], "color": list(CLASS_COLORS[k])} for k in CLASS_NAMES
        },
    }
    (out_dir / "world.json").write_text(json.dumps(meta, indent=2))
    return meta


def load_world(directory: Path) -> World:
    """Read a world written by :func:`save_world`."""
    d = Path(directory)
    meta_path = d / "world.json"
    try:
        meta = json.loads(meta_path.read_text())
        res = float(meta["resolution_m"])
        style = str(meta["style"])
        seed = None if meta.get("seed") is None else int(meta["seed"])
        shape = (int(meta["height"]), int(meta["width"]))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise WorldError(f"cannot read world metadata {meta_path}: {exc}") from exc
    bgr = cv2.imread(str(d / "rgb.png"), cv2.IMREAD_COLOR)
    if bgr is None:
        raise WorldError(f"missing or unreadable image {d / 'rgb.png'}")
    labels = cv2.imread(str(d / "labels.png"), cv2.IMREAD_UNCHANGED)
    if labels is None or labels.ndim != 2 or labels.dtype != np.uint8:
        raise WorldError(f"missing or unreadable 8-bit grey labels {d / 'labels.png'}")
    if bgr.shape[:2] != shape or labels.shape != shape:
        raise WorldError(f"{d}: image sizes {bgr.shape[:2]}/{labels.shape} != world.json {shape}")
    if int(labels.max()) >= NUM_CLASSES:
        raise WorldError(f"{d / 'labels.png'} holds class id {int(labels.max())} > 6")
    rgb = np.ascontiguousarray(np.asarray(bgr, np.uint8)[..., ::-1])
    lab = np.asarray(labels, np.uint8)
    return World(rgb=rgb, labels=lab, resolution_m=res, style=style, seed=seed)
