"""Residential blocks of a synthetic world: rows of houses and perimeter blocks."""

from __future__ import annotations

import math
from functools import partial

import cv2
import numpy as np

from mission_sim.world.classes import (
    BUILDING,
    CLUTTER,
    IMPERVIOUS,
    LOW_VEGETATION,
)
from mission_sim.world.drawing import (
    _Block,
    _Plan,
    _rect,
    _rot,
    _scale,
)
from mission_sim.world.generator import _State
from mission_sim.world.model import (
    F64,
    RGB,
)
from mission_sim.world.styles import (
    _ASPHALT,
    _CONTAINER,
    _FLAT_ROOF,
    _GLASS,
    _GRASS,
    _PAVERS,
    _PILE,
    _ROOF,
    _SOIL,
    _WATER,
)


class _Housing(_State):
    def _residential(self, b: _Block) -> None:
        rng, st, f, cv = self.rng, self.st, b.frame, b.canvas
        grass = self.pick(st.grass)
        cv.fill(b.mask, LOW_VEGETATION, _GRASS, grass)
        setback = min(rng.uniform(3.0, 7.0), max(1.0, f.lv - 10.0))
        occ = np.zeros(b.mask.shape, np.uint8)  # placed houses, grown by a margin
        plan = _Plan(b, occ)
        # Rows along every straight stretch of the outline, fronts facing the street.
        for p, e, length in self._block_edges(b, 12.0):
            n_in = self._inward(b, p, e, length)
            if n_in is None:
                continue
            self._row(plan, p, e, n_in, length, setback, grass, dmax=min(13.0, f.lv * 1.6))
        # Deep or merged blocks: access lanes through the middle with houses either side.
        n_lanes = int((2 * f.lv - 2 * (setback + 13.0 + 10.0)) // 52.0)
        for k in range(n_lanes):
            mid = -f.lv + setback + 23.0 + (k + 0.5) * (2 * f.lv - 2 * setback - 46.0) / n_lanes
            lane = f.box(-f.lu - 5, f.lu + 5, mid - 2.5, mid + 2.5)
            cv.poly(lane, IMPERVIOUS, _ASPHALT, self.pick(st.asphalt))
            for side in (-1.0, 1.0):
                p = f.pt(-f.lu, mid + side * 2.5)
                self._row(plan, p, f.u, f.v * side, 2 * f.lu, 3.0, grass, dmax=12.0)
        # Lots before houses, so no lot paints over a neighbouring row.
        for op in plan.ground + plan.roofs:
            op()
        # Garden extras go on garden cells only.
        garden = (b.dt_m > setback + 3.0) & (cv.lab == LOW_VEGETATION)
        n_x = int(b.area_m2 / 900.0)
        for c in b.sample(rng, garden, int(n_x * st.garden_trees * 2)):
            self.add_tree(c, rng.uniform(1.8, 4.5))
        for c in b.sample(rng, garden, max(1, n_x)):
            pick = rng.random()
            u = _rot(f.u, rng.uniform(-10, 10))
            if pick < 0.55:
                poly = _rect(c, u, rng.uniform(0.8, 2.0), rng.uniform(0.8, 1.8))
                cv.poly(poly, CLUTTER, _CONTAINER, self.pick(st.container + st.soil), 0.8)
            elif pick < 0.8:
                cv.poly(_rect(c, u, 1.5, 1.2), BUILDING, _FLAT_ROOF, self.pick(st.flat_roof), 2.5)
            else:
                cv.circle(c, rng.uniform(1.5, 3.0), CLUTTER, _SOIL, self.pick(st.soil), 0.2)

    def _row(
        self,
        plan: _Plan,
        p: F64,
        e: F64,
        n_in: F64,
        length: float,
        setback: float,
        grass: RGB,
        dmax: float,
    ) -> None:
        """Houses along a street front from p in direction e, set back towards n_in."""
        rng, st = self.rng, self.st
        a = rng.uniform(1.0, 5.0)
        while a < length - 6.0:
            w, gap = self.u(st.house_w_m), rng.uniform(3.0, 8.0)
            d = min(rng.uniform(9.0, 13.0), dmax)
            if d >= 6.0 and a + w <= length:
                self._house(plan, p, e, n_in, a, w, d, gap, setback, grass)
            a += w + gap

    def _house(
        self,
        plan: _Plan,
        p: F64,
        e: F64,
        n_in: F64,
        a: float,
        w: float,
        d: float,
        gap: float,
        setback: float,
        grass: RGB,
    ) -> None:
        """Plan one house with its lot, patio, driveway, car and garden; queue the drawing."""
        rng, st, b = self.rng, self.st, plan.block
        cv = b.canvas
        back = setback + rng.uniform(0.0, 1.5)
        u = _rot(e, rng.normal(0.0, 2.0))
        c = p + e * (a + w / 2) + n_in * (back + d / 2)
        body = _rect(c, u, w / 2, d / 2)
        if not b.fits(body, 1.0) or not plan.free(body):
            return
        plan.take(_rect(c, u, w / 2 + 1.5, d / 2 + 1.5))

        def strip(a0: float, a1: float, n0: float, n1: float) -> F64:
            return np.stack([p + e * a0 + n_in * n0, p + e * a1 + n_in * n0,
                             p + e * a1 + n_in * n1, p + e * a0 + n_in * n1])  # fmt: skip

        lot = strip(a - gap / 2, a + w + gap / 2, -1.0, back + d + 14.0)
        if rng.random() < 0.05:
            # Construction site: bare soil and material heaps (clutter), no house yet.
            soil = self.pick(st.soil)
            plan.ground.append(lambda: cv.poly(lot, CLUTTER, _SOIL, soil))
            heap = _rect(c, u, w / 3, d / 3)
            heap_col = self.pick(st.pile)
            plan.roofs.append(lambda: cv.poly(heap, CLUTTER, _PILE, heap_col, 1.5))
            return
        lot_col = self.pick((grass,), 7.0)
        plan.ground.append(lambda: cv.poly(lot, LOW_VEGETATION, _GRASS, lot_col))
        if rng.random() < 0.5:
            pw, pd = w * rng.uniform(0.4, 0.7), rng.uniform(2.5, 4.0)
            patio = _rect(c + n_in * (d / 2 + pd / 2), u, pw / 2, pd / 2)
            p_col = self.pick(st.pavers)
            plan.roofs.append(lambda: cv.poly(patio, IMPERVIOUS, _PAVERS, p_col))
        if gap >= 4.0:
            drive = strip(a + w + 0.4, a + w + 3.2, -3.0, back + d * 0.8)
            d_mat = _PAVERS if rng.random() < 0.6 else _ASPHALT
            d_col = self.pick(st.pavers if d_mat == _PAVERS else st.asphalt)
            plan.roofs.append(lambda: cv.poly(drive, IMPERVIOUS, d_mat, d_col))
            if rng.random() < 0.45:
                spot = p + e * (a + w + 1.8) + n_in * rng.uniform(2.5, max(2.6, back))
                self.add_car(spot, n_in)
        h = rng.uniform(6.5, 11.0)
        roof = self.pick(st.roof)
        if rng.random() < st.gable_p:
            # Gable: two planes either side of the ridge along the long side, shaded apart.
            ridge, across = (u, d) if w >= d else (np.array([-u[1], u[0]]), w)
            along = max(w, d)
            nrm = np.array([-ridge[1], ridge[0]])
            for sgn in (-1.0, 1.0):
                half = _rect(c + nrm * sgn * across / 4, ridge, along / 2, across / 4)
                h_col = _scale(roof, self.roof_shade(nrm * sgn))
                plan.roofs.append(partial(cv.poly, half, BUILDING, _ROOF, h_col, h))
        else:
            fr = self.pick(st.flat_roof)
            plan.roofs.append(lambda: cv.poly(body, BUILDING, _FLAT_ROOF, fr, h))
        if rng.random() < 0.35:
            win = _rect(c + u * rng.uniform(-w / 4, w / 4), u, 0.6, 0.5)
            plan.roofs.append(lambda: cv.poly(win, BUILDING, _GLASS, (48, 52, 60), h))
        if rng.random() < 0.07:
            pool = _rect(c + n_in * (d / 2 + 8), u, rng.uniform(3, 5), rng.uniform(1.8, 2.5))
            if b.fits(pool, 0.5) and plan.free(pool):
                pool_col = self.pick(st.pool, 5.0)
                plan.roofs.append(lambda: cv.poly(pool, CLUTTER, _WATER, pool_col))
        if rng.random() < 0.25:
            shed = _rect(c + n_in * (d / 2 + 9), u, 1.5, 1.2)
            if b.fits(shed, 0.5) and plan.free(shed):
                s_col = self.pick(st.flat_roof + st.roof)
                plan.roofs.append(lambda: cv.poly(shed, BUILDING, _FLAT_ROOF, s_col, 2.5))

    def _perimeter(self, b: _Block) -> None:
        rng, st, f, cv = self.rng, self.st, b.frame, b.canvas
        s = rng.uniform(0.3, 2.5)
        depth = min(rng.uniform(12.0, 18.0), f.lv - s - 7.0)
        dt = b.dt_m
        cv.fill(b.mask, IMPERVIOUS, _PAVERS, self.pick(st.pavers))
        yard = dt > s + depth
        cv.fill(yard, LOW_VEGETATION, _GRASS, self.pick(st.grass))
        ring = b.mask & (dt > s) & ~yard
        hh, ww = b.mask.shape
        res = self.res
        cx = f.c[0] / res - 0.5 - b.x0
        cy = f.c[1] / res - 0.5 - b.y0
        ys = np.arange(hh, dtype=np.float32)[:, None] - np.float32(cy)
        xs = np.arange(ww, dtype=np.float32)[None, :] - np.float32(cx)
        nseg = int(rng.integers(4, 10))
        ang = np.arctan2(ys, xs) + np.float32(math.pi + rng.uniform(0, 2 * math.pi))
        seg = (ang * np.float32(nseg / (2 * math.pi))).astype(np.int32) % nseg
        del ang
        present = rng.random(nseg) >= 0.15
        gable = rng.random(nseg) < 0.6
        cols = np.array([self.pick(st.roof if g else st.flat_roof) for g in gable], np.float32)
        heights = rng.uniform(12.0, 22.0, nseg)
        # Gable shading: outward half faces away from the courtyard, inner half towards it.
        gx = cv2.Sobel(dt, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(dt, cv2.CV_32F, 0, 1, ksize=3)
        norm = np.sqrt(gx * gx + gy * gy) + np.float32(1e-6)
        facing = (gx * np.float32(self.sun_xy[0]) + gy * np.float32(self.sun_xy[1])) / norm
        outer = dt <= s + depth / 2
        facing[outer] *= -1.0
        sl, el = math.radians(35.0), self.sun_el
        lam = (math.sin(el) * math.cos(sl) + math.cos(el) * math.sin(sl) * facing) / math.sin(el)
        lam = np.clip(lam, 0.55, 1.35).astype(np.float32)
        lam[~gable[seg]] = 1.0
        build = ring & present[seg]
        sel = seg[build]
        shaded = cols[sel] * lam[build][:, None]
        cv.lab[build] = BUILDING
        cv.mat[build] = np.where(gable[sel], _ROOF, _FLAT_ROOF).astype(np.uint8)
        cv.col[build] = np.clip(shaded, 0, 255).astype(np.uint8)
        cv.hgt[build] = (heights[sel] * 10).astype(np.uint8)
        for _ in range(int(rng.integers(1, 3))):
            t = rng.uniform(0, 2 * math.pi)
            p = np.stack([f.c, f.c + np.array([math.cos(t), math.sin(t)]) * (f.lu + 10)])
            cv.line(p, 3.5, IMPERVIOUS, _PAVERS, self.pick(st.pavers))
        # Courtyard: paved patches, trees, bins, sheds, a few cars.
        inner = dt > s + depth + 1.5
        area = float(inner.sum()) * res * res
        for c in b.sample(rng, inner, 1 + int(area / 500)):
            u = _rot(f.u, rng.choice([0.0, 90.0]))
            poly = _rect(c, u, rng.uniform(3, 9), rng.uniform(2, 6))
            cv.poly(poly, IMPERVIOUS, _PAVERS, self.pick(st.pavers + st.concrete))
        for c in b.sample(rng, inner, int(area / 180)):
            self.add_tree(c, rng.uniform(2.0, 5.0))
        for c in b.sample(rng, inner, 1 + int(area / 250)):
            u = _rot(f.u, rng.choice([0.0, 90.0]))
            if rng.random() < 0.7:
                poly = _rect(c, u, rng.uniform(1.0, 3.5), rng.uniform(0.6, 1.5))
                cv.poly(poly, CLUTTER, _CONTAINER, self.pick(st.container), 1.2)
            else:
                cv.poly(_rect(c, u, 2.5, 1.8), BUILDING, _FLAT_ROOF, self.pick(st.flat_roof), 3.0)
        for c in b.sample(rng, inner & (dt > s + depth + 3.0), int(area / 400)):
            self.add_car(c, _rot(f.u, rng.choice([0.0, 90.0]) + rng.normal(0, 3)))
