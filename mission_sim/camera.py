"""Nadir, axis-aligned camera over a World (geometry exactly as in the README's Conventions)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from mission_sim.world.model import World

U8 = npt.NDArray[np.uint8]

__all__ = ["Camera", "footprint_side_m", "footprint_window", "in_between_points"]


def footprint_side_m(z: float, half_fov_deg: float) -> float:
    """Side of the square ground footprint at altitude z: 2 z tan(half_fov)."""
    if not (z > 0 and math.isfinite(z)):
        raise ValueError(f"altitude z must be a positive number of metres, got {z!r}")
    if not 0 < half_fov_deg < 90:
        raise ValueError(f"half_fov_deg must be in (0, 90), got {half_fov_deg!r}")
    return 2.0 * z * math.tan(math.radians(half_fov_deg))


def footprint_window(
    x: float, y: float, z: float, half_fov_deg: float, resolution_m: float
) -> tuple[int, int, int]:
    """Cell window ``(row0, col0, side)`` seen from pose (x, y, z).

    ``side = round(s / res)``, ``col0 = round(x / res - side / 2)``,
    ``row0 = round(y / res - side / 2)``; the window is rows [row0, row0 + side),
    cols [col0, col0 + side). Python's ``round`` (half to even), as in the README's Conventions.
    """
    if not (resolution_m > 0 and math.isfinite(resolution_m)):
        raise ValueError(f"resolution_m must be a positive number, got {resolution_m!r}")
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"pose x, y must be finite, got ({x!r}, {y!r})")
    side = round(footprint_side_m(z, half_fov_deg) / resolution_m)
    if side < 1:
        raise ValueError(
            f"footprint at z={z} m, half_fov={half_fov_deg} deg is under one {resolution_m} m cell"
        )
    col0 = round(x / resolution_m - side / 2)
    row0 = round(y / resolution_m - side / 2)
    return row0, col0, side


@dataclass(frozen=True)
class Camera:
    """A square nadir camera of ``camera_px`` pixels and half field of view in degrees."""

    camera_px: int
    half_fov_deg: float

    def __post_init__(self) -> None:
        if not isinstance(self.camera_px, int) or self.camera_px < 1:
            raise ValueError(f"camera_px must be a positive int, got {self.camera_px!r}")
        if not 0 < self.half_fov_deg < 90:
            raise ValueError(f"half_fov_deg must be in (0, 90), got {self.half_fov_deg!r}")

    def window(self, world: World, x: float, y: float, z: float) -> tuple[int, int, int]:
        """The footprint window; ValueError naming the pose if it leaves the world."""
        row0, col0, side = footprint_window(x, y, z, self.half_fov_deg, world.resolution_m)
        h, w = world.labels.shape
        if row0 < 0 or col0 < 0 or row0 + side > h or col0 + side > w:
            raise ValueError(
                f"footprint of pose (x={x}, y={y}, z={z}) is rows [{row0}, {row0 + side}) "
                f"cols [{col0}, {col0 + side}), outside the world of {h}x{w} cells"
            )
        return row0, col0, side

    def capture(self, world: World, x: float, y: float, z: float) -> tuple[U8, U8]:
        """Image (camera_px, camera_px, 3) and labels (camera_px, camera_px) at pose (x, y, z)."""
        row0, col0, side = self.window(world, x, y, z)
        rgb = world.rgb[row0 : row0 + side, col0 : col0 + side]
        lab = world.labels[row0 : row0 + side, col0 : col0 + side]
        px = self.camera_px
        if side == px:
            return np.ascontiguousarray(rgb).copy(), np.ascontiguousarray(lab).copy()
        img = np.asarray(cv2.resize(rgb, (px, px), interpolation=cv2.INTER_AREA), np.uint8)
        # Labels are never interpolated: nearest neighbour keeps valid class ids.
        out = np.asarray(cv2.resize(lab, (px, px), interpolation=cv2.INTER_NEAREST), np.uint8)
        return img, out


def in_between_points(
    start_xy: tuple[float, float], end_xy: tuple[float, float], spacing_m: float
) -> list[tuple[float, float]]:
    """Points every ``spacing_m`` along the segment, both end points excluded.

    A 50 m segment with 20 m spacing gives the points at 20 m and 40 m.
    """
    if not (spacing_m > 0 and math.isfinite(spacing_m)):
        raise ValueError(f"spacing_m must be a positive number, got {spacing_m!r}")
    x0, y0 = float(start_xy[0]), float(start_xy[1])
    dx, dy = float(end_xy[0]) - x0, float(end_xy[1]) - y0
    length = math.hypot(dx, dy)
    # A point closer to the end than this tolerance counts as the end point itself.
    eps = 1e-9 * max(1.0, length)
    out: list[tuple[float, float]] = []
    k = 1
    while k * spacing_m < length - eps:
        t = k * spacing_m / length
        out.append((x0 + t * dx, y0 + t * dy))
        k += 1
    return out
