"""The synthetic generator's state and the helpers every part of a world is drawn with:
the canvas, the seeded random draws, cars and trees to place, and block-outline geometry."""

from __future__ import annotations

import math

import cv2
import numpy as np

from mission_sim.world.drawing import (
    _Block,
    _Canvas,
    _scale,
)
from mission_sim.world.model import (
    F64,
    RGB,
)
from mission_sim.world.styles import (
    _Style,
)


class _State:
    def __init__(self, size: int, res: float, style: _Style, rng: np.random.Generator) -> None:
        self.n = size
        self.res = res
        self.st = style
        self.rng = rng
        self.size_m = size * res
        self.cv = _Canvas(size, size, res)
        self.cars: list[tuple[F64, F64, RGB]] = []  # centre, heading, colour
        self.trees: list[tuple[F64, float, RGB, float]] = []  # centre, radius, colour, height
        az = math.radians(rng.uniform(*style.sun_az_deg))
        self.sun_el = math.radians(rng.uniform(*style.sun_el_deg))
        # Azimuth clockwise from north; x east (cols), y south (rows): towards the sun.
        self.sun_xy = np.array([math.sin(az), -math.cos(az)])

    # ------------------------------------------------------------------ helpers
    def u(self, lo_hi: tuple[float, float]) -> float:
        return float(self.rng.uniform(lo_hi[0], lo_hi[1]))

    def pick(
        self, pal: tuple[RGB, ...], jitter: float = 9.0, rng: np.random.Generator | None = None
    ) -> RGB:
        rng = self.rng if rng is None else rng
        base = pal[int(rng.integers(len(pal)))]
        j = rng.normal(0.0, jitter * 0.5, 3) + rng.normal(0.0, jitter)
        c = np.clip(np.array(base, np.float64) + j, 0, 255).astype(int)
        return (int(c[0]), int(c[1]), int(c[2]))

    def add_car(self, c: F64, heading: F64) -> None:
        self.cars.append((c, heading, self.pick(self.st.car, 6.0)))

    def add_tree(self, c: F64, radius: float, tall: float | None = None) -> None:
        """A crown as a union of circles (drawn last, over roads and cars)."""
        rng = self.rng
        col = self.pick(self.st.tree, 10.0)
        h = tall if tall is not None else radius * rng.uniform(2.0, 3.2)
        self.trees.append((c, radius * rng.uniform(0.6, 0.8), col, h))
        for _ in range(int(rng.integers(3, 7))):
            ang = rng.uniform(0, 2 * math.pi)
            d = radius * rng.uniform(0.25, 0.55)
            off = np.array([math.cos(ang), math.sin(ang)]) * d
            shade = rng.uniform(0.9, 1.1)
            self.trees.append(
                (c + off, radius * rng.uniform(0.35, 0.55), _scale(col, shade), h * 0.95)
            )

    def roof_shade(self, normal: F64, slope_deg: float = 35.0) -> float:
        """Lambert factor of a roof plane facing ``normal`` relative to flat ground."""
        s = math.radians(slope_deg)
        el = self.sun_el
        lam = math.sin(el) * math.cos(s) + math.cos(el) * math.sin(s) * float(normal @ self.sun_xy)
        return float(np.clip(lam / math.sin(el), 0.55, 1.35))

    def _block_edges(self, b: _Block, min_len: float) -> list[tuple[F64, F64, float]]:
        """Straight edges of the block outline: (start, unit direction, length), metres."""
        m8 = b.mask.view(np.uint8)
        contours, _ = cv2.findContours(m8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cnt = max(contours, key=cv2.contourArea)
        poly = cv2.approxPolyDP(cnt, max(1.0, 2.0 / self.res), True).reshape(-1, 2)
        pts = (poly.astype(np.float64) + np.array([b.x0, b.y0]) + 0.5) * self.res
        out = []
        for k in range(len(pts)):
            p, q = pts[k], pts[(k + 1) % len(pts)]
            length = float(np.linalg.norm(q - p))
            if length >= min_len:
                out.append((p, (q - p) / length, length))
        return out

    def _inward(self, b: _Block, p: F64, e: F64, length: float) -> F64 | None:
        """The normal of an outline edge that points into the block (None if unclear)."""
        n = np.array([-e[1], e[0]])
        mid = p + e * length / 2
        probe = b.local(np.stack([mid + n * 4.0, mid - n * 4.0]))
        h, w = b.mask.shape
        vals = []
        for cx, cy in probe:
            inside = 0 <= cx < w and 0 <= cy < h
            vals.append(float(b.dt_m[cy, cx]) if inside else -1.0)
        if max(vals) <= 0.0:
            return None
        return n if vals[0] >= vals[1] else -n
