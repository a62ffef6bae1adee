"""Oblique views of a world and a street-level taxonomy: the stand-in for the paper's
Cityscapes pretraining, whose domain (a tilted camera near the ground, a horizon and sky)
and class set both differ from the nadir mission images.

A pinhole camera at ``height_m`` above the ground plane, pitched ``tilt_deg`` up from
nadir, looks along a random heading; each image pixel's ray is cut with the ground
(heights aside) and the world is sampled there. Rays that leave the ground within
``range_m`` (or leave the world) see sky; the ground fades into haze with distance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import cv2
import numpy as np

from mission_sim.world.classes import BUILDING, CAR, CLUTTER, IMPERVIOUS, LOW_VEGETATION, TREE
from mission_sim.world.model import U8, World

# The street-level taxonomy (ids of its label images; 0 is void). Trees and low vegetation
# are one class as in a coarse street taxonomy, so nadir lawns vs crowns is not pretrained.
STREET_CLASSES: Final[tuple[tuple[int, str], ...]] = (
    (1, "road"),
    (2, "structure"),
    (3, "vegetation"),
    (4, "vehicle"),
    (5, "object"),
    (6, "sky"),
)
STREET_VOID: Final = 0
_SKY: Final = 6
_FROM_AREA = np.zeros(256, np.uint8)
for _area, _street in (
    (IMPERVIOUS, 1),
    (BUILDING, 2),
    (LOW_VEGETATION, 3),
    (TREE, 3),
    (CAR, 4),
    (CLUTTER, 5),
):
    _FROM_AREA[_area] = _street


@dataclass(frozen=True)
class ObliqueCamera:
    """Where the camera is (metres, x east along columns, y south along rows), its height,
    its tilt up from nadir, heading (clockwise from north) and half field of view."""

    x_m: float
    y_m: float
    height_m: float
    tilt_deg: float
    heading_deg: float
    half_fov_deg: float = 35.0
    range_m: float = 120.0


def street_class_table() -> dict[str, object]:
    """The ``classes.yaml`` of an oblique dataset: its own classes, none of them an area
    class (``area: null``), so an area's head is re-initialised as for Cityscapes."""
    return {
        "void": STREET_VOID,
        "classes": [{"id": i, "name": name, "area": None} for i, name in STREET_CLASSES],
    }


def _rays(camera: ObliqueCamera, px: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit-free ray directions (east, south, up) of each pixel, rows top to bottom."""
    t = math.tan(math.radians(camera.half_fov_deg))
    axis = (np.arange(px, dtype=np.float64) + 0.5) / px * 2.0 - 1.0
    u, v = np.meshgrid(axis * t, axis * t)  # u right, v down in the image
    tilt, head = math.radians(camera.tilt_deg), math.radians(camera.heading_deg)
    ahead = np.array([math.sin(head), -math.cos(head)])  # the heading on the ground
    f = np.array([ahead[0] * math.sin(tilt), ahead[1] * math.sin(tilt), -math.cos(tilt)])
    r = np.array([math.cos(head), math.sin(head), 0.0])  # the heading turned 90° clockwise
    down = np.cross(r, f)  # image rows grow away from the horizon
    dirs = f[:, None, None] + r[:, None, None] * u + down[:, None, None] * v
    return dirs[0], dirs[1], dirs[2]


def oblique_view(world: World, camera: ObliqueCamera, px: int) -> tuple[U8, U8]:
    """The ``px``² RGB image and street-taxonomy labels the camera sees."""
    ex, ey, ez = _rays(camera, px)
    down = -ez
    hit = down > 1e-6
    dist = np.where(hit, camera.height_m / np.where(hit, down, 1.0), np.inf)
    gx = camera.x_m + ex * dist
    gy = camera.y_m + ey * dist
    ground_range = np.hypot(gx - camera.x_m, gy - camera.y_m)
    res = world.resolution_m
    cols, rows = gx / res - 0.5, gy / res - 0.5
    inside = (
        hit
        & (ground_range <= camera.range_m)
        & (cols >= 0)
        & (rows >= 0)
        & (cols <= world.width - 1)
        & (rows <= world.height - 1)
    )
    map_x = np.where(inside, cols, -1).astype(np.float32)
    map_y = np.where(inside, rows, -1).astype(np.float32)
    rgb = np.asarray(
        cv2.remap(world.rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE),
        np.float32,
    )
    lab = np.asarray(
        cv2.remap(world.labels, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE),
        np.uint8,
    )
    # Haze with distance, then sky above the visible ground: pale at the horizon, bluer up.
    haze = np.array([196.0, 206.0, 216.0], np.float32)
    fog = np.clip(np.where(inside, ground_range, 0.0) / camera.range_m, 0.0, 1.0) ** 1.5 * 0.7
    rgb += (haze - rgb) * fog[..., None].astype(np.float32)
    elevation = np.clip(ez / np.sqrt(ex * ex + ey * ey + ez * ez), -1.0, 1.0)
    up = np.clip(elevation * 3.0 + 0.2, 0.0, 1.0)[..., None]
    sky = haze * (1 - up) + np.array([120.0, 156.0, 206.0], np.float32) * up
    rgb = np.where(inside[..., None], rgb, sky.astype(np.float32))
    labels = np.where(inside, _FROM_AREA[lab], np.uint8(_SKY)).astype(np.uint8)
    return np.clip(rgb + 0.5, 0, 255).astype(np.uint8), labels


def random_camera(world: World, rng: np.random.Generator) -> ObliqueCamera:
    """A camera over the world's interior: 8-30 m up, tilted 45-70° from nadir."""
    margin = 0.1
    return ObliqueCamera(
        x_m=float(rng.uniform(margin, 1 - margin) * world.width_m),
        y_m=float(rng.uniform(margin, 1 - margin) * world.height_m),
        height_m=float(rng.uniform(8.0, 30.0)),
        tilt_deg=float(rng.uniform(45.0, 70.0)),
        heading_deg=float(rng.uniform(0.0, 360.0)),
    )
