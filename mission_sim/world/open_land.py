"""Open blocks of a synthetic world: parks and parking lots."""

from __future__ import annotations

import numpy as np

from mission_sim.world.classes import (
    CLUTTER,
    IMPERVIOUS,
    LOW_VEGETATION,
)
from mission_sim.world.drawing import (
    _Block,
    _rect,
    _rot,
)
from mission_sim.world.generator import _State
from mission_sim.world.styles import (
    _ASPHALT,
    _GRASS,
    _GROUND,
    _PAINT,
    _PAVERS,
    _PILE,
    _WATER,
)


class _OpenLand(_State):
    def _park(self, b: _Block) -> None:
        rng, st, f, cv = self.rng, self.st, b.frame, b.canvas
        cv.fill(b.mask, LOW_VEGETATION, _GRASS, self.pick(st.grass))
        dt = b.dt_m
        for c in b.sample(rng, dt > 4.0, 2 + int(b.area_m2 / 1500)):
            r = rng.uniform(5.0, 14.0)
            cv.circle(c, r, LOW_VEGETATION, _GRASS, self.pick(st.grass), 0.0)
        edge = b.mask & (dt < 1.5)
        ends = b.sample(rng, edge, 2 * min(5, 1 + int(b.area_m2 / 2500)))
        t = np.linspace(0.0, 1.0, 32)[:, None]
        for k in range(0, len(ends) - 1, 2):
            p0, p2 = ends[k], ends[k + 1]
            p1 = f.c + rng.normal(0.0, 0.3, 2) * np.array([f.lu, f.lv])
            pts = (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2
            cv.line(pts, rng.uniform(2.5, 4.0), IMPERVIOUS, _PAVERS, self.pick(st.pavers))
        if rng.random() < 0.5:
            for c in b.sample(rng, dt > 14.0, 1):
                r = rng.uniform(5.0, 11.0)
                col = self.pick(st.water, 5.0)
                for _ in range(int(rng.integers(3, 7))):
                    off = rng.normal(0.0, r * 0.4, 2)
                    cv.circle(c + off, r * rng.uniform(0.5, 0.8), CLUTTER, _WATER, col, 0.0)
        if rng.random() < 0.6:
            for c in b.sample(rng, dt > 10.0, 1):
                poly = _rect(c, f.u, rng.uniform(5, 8), rng.uniform(4, 6))
                cv.poly(poly, CLUTTER, _PILE, self.pick(st.pile[:1] + st.soil), 0.0)
        if rng.random() < 0.6:
            # Sports ground: clay, tartan or turf, with white lines; clutter in Potsdam.
            hl, hw = rng.uniform(14.0, 22.0), rng.uniform(8.0, 15.0)
            for c in b.sample(rng, dt > hw + 1.0, 1):
                court = _rect(c, f.u, hl, hw)
                if b.fits(court, 1.0):
                    cv.poly(court, CLUTTER, _GROUND, self.pick(st.sports, 5.0))
                    lines = np.vstack([court, court[:1]])
                    cv.line(lines, 0.15, CLUTTER, _PAINT, (226, 226, 222))
                    mid = (court[0] + court[1]) / 2, (court[2] + court[3]) / 2
                    cv.line(np.stack(mid), 0.15, CLUTTER, _PAINT, (226, 226, 222))
        n_trees = int(b.area_m2 / st.park_m2_per_tree)
        centres = b.sample(rng, dt > 3.0, max(1, n_trees // 6))
        if len(centres):
            for _ in range(n_trees):
                c = centres[int(rng.integers(len(centres)))] + rng.normal(0.0, 9.0, 2)
                ij = b.local(c[None, :])[0]
                hh, ww = b.mask.shape
                inside = 0 <= ij[0] < ww and 0 <= ij[1] < hh
                # Trees on lawn only, not in the pond or on the sports ground.
                if inside and dt[ij[1], ij[0]] > 1.0 and cv.lab[ij[1], ij[0]] == LOW_VEGETATION:
                    self.add_tree(c, rng.uniform(2.5, 6.0))

    def _parking(self, b: _Block) -> None:
        rng, st, f, cv = self.rng, self.st, b.frame, b.canvas
        margin = rng.uniform(1.5, 3.0)
        cv.fill(b.mask, IMPERVIOUS, _ASPHALT, self.pick(st.asphalt))
        cv.fill(b.mask & (b.dt_m <= margin), LOW_VEGETATION, _GRASS, self.pick(st.grass))
        for c in b.sample(rng, b.mask & (b.dt_m <= margin), int(b.area_m2 / 500)):
            self.add_tree(c, rng.uniform(2.5, 4.5))
        occ = self.u(st.lot_occupancy)
        paint = (220, 220, 214)
        bv = -f.lv + margin + 0.5
        k = 0
        while bv + 5.0 < f.lv - margin:
            facing = f.v if k % 2 == 0 else -f.v
            a = -f.lu + margin + 0.5
            while a + 2.5 < f.lu - margin:
                bay = f.box(a, a + 2.5, bv, bv + 5.0)
                if b.fits(bay, margin * 0.5):
                    if self.res <= 0.3:
                        cv.line(bay[:2], 0.12, IMPERVIOUS, _PAINT, paint)
                    if rng.random() < 0.06:
                        cv.poly(bay, LOW_VEGETATION, _GRASS, self.pick(st.grass))
                        self.add_tree(bay.mean(axis=0), rng.uniform(2.5, 4.0))
                    elif rng.random() < occ:
                        c = bay.mean(axis=0) + rng.normal(0, 0.15, 2)
                        self.add_car(c, _rot(facing, rng.normal(0, 2.5)))
                a += 2.5
            bv += 5.0 if k % 2 == 0 else 11.5  # two bay rows back to back, then an aisle
            k += 1
