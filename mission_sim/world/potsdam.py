"""ISPRS Potsdam loader: mosaic true-ortho tiles and their colour labels into a World."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from mission_sim.world.classes import CLASS_COLORS, VOID
from mission_sim.world.model import World, WorldError

U8 = npt.NDArray[np.uint8]

__all__ = ["POTSDAM_GSD_M", "colours_to_ids", "load_potsdam", "tile_paths"]

POTSDAM_GSD_M = 0.05  # ground sampling distance of the released tiles


def tile_paths(folder: Path, row: int, col: int, label_suffix: str = "label") -> tuple[Path, Path]:
    """Paths of one tile's RGB image and label image."""
    base = f"top_potsdam_{row}_{col}"
    return folder / f"{base}_RGB.tif", folder / f"{base}_{label_suffix}.tif"


def colours_to_ids(label_rgb: U8) -> U8:
    """Exact Potsdam label colours to class ids; any other colour becomes void (0)."""
    key = (
        (label_rgb[..., 0].astype(np.int32) << 16)
        | (label_rgb[..., 1].astype(np.int32) << 8)
        | label_rgb[..., 2].astype(np.int32)
    )
    out = np.full(key.shape, VOID, np.uint8)
    for cid, (r, g, b) in CLASS_COLORS.items():
        if cid != VOID:
            out[key == ((r << 16) | (g << 8) | b)] = cid
    return out


def _read(path: Path) -> U8:
    if not path.is_file():
        raise WorldError(f"missing Potsdam tile file {path}")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None or img.ndim != 3 or img.shape[2] != 3 or img.size == 0:
        raise WorldError(f"cannot read Potsdam tile file {path} as an 8-bit colour image")
    # cv2 decodes to BGR; everything downstream is RGB.
    return np.ascontiguousarray(np.asarray(img, np.uint8)[..., ::-1])


def load_potsdam(
    folder: Path,
    *,
    rows: Sequence[int] = (2, 3, 4),
    cols: Sequence[int] = (10, 11, 12),
    factor: int = 3,
    label_suffix: str = "label",
) -> World:
    """Mosaic tiles ``top_potsdam_{r}_{c}_RGB.tif`` / ``..._{label_suffix}.tif``.

    Each tile is downsized by ``factor`` (INTER_AREA for RGB, INTER_NEAREST for
    labels) to ``(w // factor, h // factor)``; the world's resolution is
    ``0.05 * factor`` m. Tiles in one grid row must share their height, tiles in one
    grid column their width, and a label tile must match its RGB tile.
    """
    folder = Path(folder)
    if not isinstance(factor, int) or factor < 1:
        raise WorldError(f"factor must be a positive int, got {factor!r}")
    if not rows or not cols:
        raise WorldError(f"need at least one tile row and column, got rows={rows} cols={cols}")
    heights: dict[int, tuple[int, Path]] = {}
    widths: dict[int, tuple[int, Path]] = {}
    rgb_rows: list[list[U8]] = []
    lab_rows: list[list[U8]] = []
    for r in rows:
        rgb_row: list[U8] = []
        lab_row: list[U8] = []
        for c in cols:
            rgb_path, lab_path = tile_paths(folder, r, c, label_suffix)
            rgb = _read(rgb_path)
            lab = _read(lab_path)
            h, w = rgb.shape[:2]
            if lab.shape[:2] != (h, w):
                raise WorldError(
                    f"label tile {lab_path} is {lab.shape[1]}x{lab.shape[0]} px but its image "
                    f"{rgb_path} is {w}x{h} px"
                )
            if r in heights and heights[r][0] != h:
                raise WorldError(
                    f"tile {rgb_path} is {h} px high but {heights[r][1]} in the same row is "
                    f"{heights[r][0]} px"
                )
            if c in widths and widths[c][0] != w:
                raise WorldError(
                    f"tile {rgb_path} is {w} px wide but {widths[c][1]} in the same column is "
                    f"{widths[c][0]} px"
                )
            heights.setdefault(r, (h, rgb_path))
            widths.setdefault(c, (w, rgb_path))
            size = (w // factor, h // factor)
            if size[0] < 1 or size[1] < 1:
                raise WorldError(f"tile {rgb_path} ({w}x{h} px) is smaller than factor {factor}")
            # Downsize per tile, so a 3x3 mosaic never sits in memory at 5 cm.
            if factor > 1:
                rgb = np.asarray(cv2.resize(rgb, size, interpolation=cv2.INTER_AREA), np.uint8)
                lab = np.asarray(cv2.resize(lab, size, interpolation=cv2.INTER_NEAREST), np.uint8)
            rgb_row.append(rgb)
            lab_row.append(colours_to_ids(lab))
        rgb_rows.append(rgb_row)
        lab_rows.append(lab_row)
    mosaic = np.ascontiguousarray(np.vstack([np.hstack(r) for r in rgb_rows]))
    labels = np.ascontiguousarray(np.vstack([np.hstack(r) for r in lab_rows]))
    return World(
        rgb=mosaic,
        labels=labels,
        resolution_m=POTSDAM_GSD_M * factor,
        style="potsdam",
        seed=None,
    )
