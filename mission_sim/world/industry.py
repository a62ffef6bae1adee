"""Industrial blocks of a synthetic world: halls, containers, piles and lots."""

from __future__ import annotations

import numpy as np

from mission_sim.world.classes import (
    BUILDING,
    CLUTTER,
    IMPERVIOUS,
    LOW_VEGETATION,
)
from mission_sim.world.drawing import (
    _Block,
    _Canvas,
    _Frame,
    _rect,
    _rot,
    _scale,
)
from mission_sim.world.generator import _State
from mission_sim.world.styles import (
    _ASPHALT,
    _CONCRETE,
    _CONTAINER,
    _FLAT_ROOF,
    _GRASS,
    _GRAVEL,
    _PILE,
)


class _Industry(_State):
    def _industrial(self, b: _Block) -> None:
        rng, st, f, cv = self.rng, self.st, b.frame, b.canvas
        cv.fill(b.mask, IMPERVIOUS, _CONCRETE, self.pick(st.concrete))
        cv.fill(b.mask & (b.dt_m <= rng.uniform(1.0, 3.0)), LOW_VEGETATION, _GRASS,
                self.pick(st.grass))  # fmt: skip
        nu = max(1, round(2 * f.lu / rng.uniform(35.0, 60.0)))
        nv = max(1, round(2 * f.lv / rng.uniform(30.0, 50.0)))
        if nu * nv == 1 and f.lu > 15.0:
            nu = 2  # room for a hall and a yard
        cu, cvv = 2 * f.lu / nu, 2 * f.lv / nv
        cells = {
            "hall": self._cell_hall,
            "containers": self._cell_containers,
            "piles": self._cell_piles,
            "lot": self._cell_lot,
        }
        names = tuple(cells)
        kinds = [names[int(k)] for k in rng.choice(4, size=nu * nv, p=[0.44, 0.24, 0.24, 0.08])]
        if not {"containers", "piles"} & set(kinds):
            # Every works has a storage yard: the main source of clutter.
            kinds[int(rng.integers(len(kinds)))] = "containers" if rng.random() < 0.5 else "piles"
        for i in range(nu):
            for j in range(nv):
                a0, b0 = -f.lu + i * cu, -f.lv + j * cvv
                kind = kinds[i * nv + j]
                m = rng.uniform(2.5, 5.0)
                cell = (a0 + m, a0 + cu - m, b0 + m, b0 + cvv - m)
                if cell[1] - cell[0] < 6 or cell[3] - cell[2] < 6:
                    continue
                cells[kind](b, f, cv, *cell)

    def _cell_hall(self, b: _Block, f: _Frame, cv: _Canvas, *cell: float) -> None:
        rng, st = self.rng, self.st
        a0, a1, b0, b1 = cell
        for shrink in (0.0, 4.0, 8.0):
            poly = f.box(a0 + shrink, a1 - shrink, b0 + shrink, b1 - shrink)
            if a1 - a0 - 2 * shrink > 8 and b1 - b0 - 2 * shrink > 8 and b.fits(poly, 0.5):
                break
        else:
            return
        h = rng.uniform(8.0, 15.0)
        roof = self.pick(st.flat_roof)
        cv.poly(poly, BUILDING, _FLAT_ROOF, roof, h)
        a0, a1, b0, b1 = a0 + shrink, a1 - shrink, b0 + shrink, b1 - shrink
        if rng.random() < 0.5:
            for a in np.arange(a0 + 4.0, a1 - 4.0, rng.uniform(6.0, 10.0)):
                strip = f.box(a, a + 1.5, b0 + 3, b1 - 3)
                cv.poly(strip, BUILDING, _FLAT_ROOF, _scale(roof, 1.18), h)
        for _ in range(int(rng.integers(2, 8))):
            c = f.pt(rng.uniform(a0 + 2, a1 - 2), rng.uniform(b0 + 2, b1 - 2))
            unit = _rect(c, f.u, rng.uniform(0.8, 2.0), rng.uniform(0.8, 1.5))
            cv.poly(unit, BUILDING, _FLAT_ROOF, _scale(roof, rng.uniform(0.6, 0.9)), h + 1.5)

    def _cell_containers(self, b: _Block, f: _Frame, cv: _Canvas, *cell: float) -> None:
        rng, st = self.rng, self.st
        a0, a1, b0, b1 = cell
        fill = rng.uniform(0.55, 0.9)
        bb = b0
        while bb + 2.44 < b1:
            a = a0
            while a < a1:
                ln = 12.2 if rng.random() < 0.5 else 6.1
                box = f.box(a, a + ln, bb, bb + 2.44)
                if a + ln <= a1 and rng.random() < fill and b.fits(box, 0.5):
                    tall = 2.6 * int(rng.integers(1, 3))
                    cv.poly(box, CLUTTER, _CONTAINER, self.pick(st.container, 12.0), tall)
                a += ln + 0.4
            bb += 2.44 + (0.3 if rng.random() < 0.6 else rng.uniform(4.0, 6.0))

    def _cell_piles(self, b: _Block, f: _Frame, cv: _Canvas, *cell: float) -> None:
        rng, st = self.rng, self.st
        a0, a1, b0, b1 = cell
        cv.poly(f.box(a0, a1, b0, b1), CLUTTER, _GRAVEL, self.pick(st.pile + st.concrete))
        for _ in range(int(rng.integers(2, 6))):
            c = f.pt(rng.uniform(a0, a1), rng.uniform(b0, b1))
            r = rng.uniform(2.5, 7.0)
            col = self.pick(st.pile)
            h = rng.uniform(1.5, 5.0)
            for _ in range(int(rng.integers(2, 5))):
                off = rng.normal(0.0, r * 0.4, 2)
                cv.circle(c + off, r * rng.uniform(0.5, 0.9), CLUTTER, _PILE, col, h)

    def _cell_lot(self, b: _Block, f: _Frame, cv: _Canvas, *cell: float) -> None:
        rng, st = self.rng, self.st
        a0, a1, b0, b1 = cell
        cv.poly(f.box(a0, a1, b0, b1), IMPERVIOUS, _ASPHALT, self.pick(st.asphalt))
        bb = b0
        while bb + 5.0 < b1:
            a = a0
            while a + 2.5 < a1:
                box = f.box(a, a + 2.5, bb, bb + 5.0)
                if rng.random() < 0.75 and b.fits(box, 0.5):
                    self.add_car(box.mean(axis=0), _rot(f.v, rng.normal(0, 3)))
                a += 2.5
            bb += 12.0
        if rng.random() < 0.6 and b1 - b0 > 8:
            a = a0
            while a + 13 < a1:
                c = f.pt(a + 6.5, b1 - 2.0)
                truck = _rect(c, f.u, 6.0, 1.25)
                if b.fits(truck, 0.3):
                    cv.poly(truck, CLUTTER, _CONTAINER, self.pick(st.container + st.car), 3.5)
                a += 14.0
