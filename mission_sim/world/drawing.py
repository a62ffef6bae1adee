"""Drawing in metres: a canvas of label, material, colour and height layers, block frames
and an occupancy plan, so the generator places objects without overlaps."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from mission_sim.world.model import F32, F64, RGB, U8, BoolA


# --------------------------------------------------------------------------- drawing
def _rect(c: F64, u: F64, half_l: float, half_w: float) -> F64:
    """Corners of a rectangle centred at c with long axis u (unit)."""
    v = np.array([-u[1], u[0]])
    a, b = u * half_l, v * half_w
    return np.stack([c - a - b, c + a - b, c + a + b, c - a + b])


def _rot(u: F64, deg: float) -> F64:
    t = math.radians(deg)
    ct, s = math.cos(t), math.sin(t)
    return np.array([ct * u[0] - s * u[1], s * u[0] + ct * u[1]])


def _scale(col: RGB, f: float) -> RGB:
    return (min(255, int(col[0] * f)), min(255, int(col[1] * f)), min(255, int(col[2] * f)))


class _Canvas:
    """Label, material, base-colour and height layers, drawn in metres.

    ``x0, y0`` is the pixel offset of this canvas in the world (block-local canvases).
    """

    def __init__(self, h: int, w: int, res: float, x0: int = 0, y0: int = 0) -> None:
        self.lab: U8 = np.zeros((h, w), np.uint8)
        self.mat: U8 = np.zeros((h, w), np.uint8)
        self.col: U8 = np.zeros((h, w, 3), np.uint8)
        self.hgt: U8 = np.zeros((h, w), np.uint8)  # decimetres, only for shadows
        self.res = res
        self.x0, self.y0 = x0, y0

    def _px(self, pts_m: F64) -> npt.NDArray[np.int32]:
        # Cell centres sit at (i + 0.5) * res; cv2 pixel centres at integers; 4 fraction bits.
        px = pts_m / self.res - 0.5 - np.array([self.x0, self.y0])
        return np.asarray(np.round(px * 16.0), np.int32)

    def fill(self, mask: BoolA, cls: int, mat: int, col: RGB, h_m: float = 0.0) -> None:
        np.putmask(self.lab, mask, cls)
        np.putmask(self.mat, mask, mat)
        np.putmask(self.hgt, mask, int(min(25.5, h_m) * 10))
        for k in range(3):
            np.putmask(self.col[..., k], mask, col[k])

    def poly(self, pts_m: F64, cls: int, mat: int, col: RGB, h_m: float = 0.0) -> None:
        p = [self._px(pts_m)]
        cv2.fillPoly(self.lab, p, (cls,), cv2.LINE_8, 4)
        cv2.fillPoly(self.mat, p, (mat,), cv2.LINE_8, 4)
        cv2.fillPoly(self.col, p, col, cv2.LINE_8, 4)
        cv2.fillPoly(self.hgt, p, (int(min(25.5, h_m) * 10),), cv2.LINE_8, 4)

    def circle(self, c_m: F64, r_m: float, cls: int, mat: int, col: RGB, h_m: float) -> None:
        p = self._px(c_m)
        c = (int(p[0]), int(p[1]))
        r = max(1, round(r_m / self.res * 16.0))
        cv2.circle(self.lab, c, r, (cls,), -1, cv2.LINE_8, 4)
        cv2.circle(self.mat, c, r, (mat,), -1, cv2.LINE_8, 4)
        cv2.circle(self.col, c, r, col, -1, cv2.LINE_8, 4)
        cv2.circle(self.hgt, c, r, (int(min(25.5, h_m) * 10),), -1, cv2.LINE_8, 4)

    def line(self, pts_m: F64, width_m: float, cls: int, mat: int, col: RGB) -> None:
        p = [self._px(pts_m)]
        t = max(1, round(width_m / self.res))
        cv2.polylines(self.lab, p, False, (cls,), t, cv2.LINE_8, 4)
        cv2.polylines(self.mat, p, False, (mat,), t, cv2.LINE_8, 4)
        cv2.polylines(self.col, p, False, col, t, cv2.LINE_8, 4)
        cv2.polylines(self.hgt, p, False, (0,), t, cv2.LINE_8, 4)


@dataclass
class _Frame:
    """A block's oriented bounding rectangle: centre, long axis u, normal v, half sizes."""

    c: F64
    u: F64
    v: F64
    lu: float
    lv: float

    def pt(self, a: float, b: float) -> F64:
        return self.c + a * self.u + b * self.v

    def box(self, a0: float, a1: float, b0: float, b1: float) -> F64:
        return np.stack([self.pt(a0, b0), self.pt(a1, b0), self.pt(a1, b1), self.pt(a0, b1)])


@dataclass
class _Block:
    x0: int
    y0: int
    mask: BoolA
    dt_m: F32
    frame: _Frame
    area_m2: float
    canvas: _Canvas

    def local(self, pts_m: F64) -> npt.NDArray[np.intp]:
        """Local (col, row) indices of points in metres."""
        res = self.canvas.res
        px = np.floor(pts_m / res) - np.array([self.x0, self.y0])
        return np.asarray(px, np.intp)

    def fits(self, poly_m: F64, clear_m: float) -> bool:
        """Corners, edge midpoints and centre at least ``clear_m`` inside the block."""
        mids = (poly_m + np.roll(poly_m, -1, axis=0)) / 2.0
        pts = np.vstack([poly_m, mids, poly_m.mean(axis=0, keepdims=True)])
        ij = self.local(pts)
        h, w = self.mask.shape
        if (ij[:, 0] < 0).any() or (ij[:, 1] < 0).any():
            return False
        if (ij[:, 0] >= w).any() or (ij[:, 1] >= h).any():
            return False
        return bool((self.dt_m[ij[:, 1], ij[:, 0]] >= clear_m).all())

    def sample(self, rng: np.random.Generator, where: BoolA, n: int) -> F64:
        """Up to n random points (metres) among the local cells in ``where``."""
        idx = np.flatnonzero(where)
        if idx.size == 0 or n <= 0:
            return np.zeros((0, 2))
        pick = rng.choice(idx, size=min(n, idx.size), replace=False)
        rows, cols = np.divmod(pick, where.shape[1])
        res = self.canvas.res
        jitter = rng.random((pick.size, 2))
        xy = np.stack([(cols + self.x0 + jitter[:, 0]), (rows + self.y0 + jitter[:, 1])], 1)
        return np.asarray(xy * res, dtype=np.float64)


class _Plan:
    """Deferred drawing of a residential block plus an occupancy mask of placed houses."""

    def __init__(self, block: _Block, occ: U8) -> None:
        self.block = block
        self.occ = occ
        self.ground: list[Callable[[], None]] = []
        self.roofs: list[Callable[[], None]] = []

    def free(self, poly_m: F64) -> bool:
        """No corner, edge midpoint or centre of the polygon on a placed house."""
        mids = (poly_m + np.roll(poly_m, -1, axis=0)) / 2.0
        ij = self.block.local(np.vstack([poly_m, mids, poly_m.mean(axis=0, keepdims=True)]))
        h, w = self.occ.shape
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        return not bool(self.occ[ij[ok, 1], ij[ok, 0]].any())

    def take(self, poly_m: F64) -> None:
        cv2.fillPoly(self.occ, [self.block.canvas._px(poly_m)], (1,), cv2.LINE_8, 4)
