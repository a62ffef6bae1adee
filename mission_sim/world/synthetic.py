"""Seeded synthetic orthomosaics with pixel-exact Potsdam labels.

The label map is drawn first (roads, blocks, cars, tree canopy, in painter's
order, so the top-down view wins), together with a per-pixel material, base
colour and height. The RGB image is then rendered from those layers: per-material
multi-octave texture, overlapping palettes, crown relief, cast shadows,
illumination drift, blur and sensor noise. Labels never see the rendering, so they
stay exact. Everything is in metres and converted with ``resolution_m``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial

import cv2
import numpy as np

from mission_sim.world.classes import (
    BUILDING,
    CAR,
    CLUTTER,
    IMPERVIOUS,
    LOW_VEGETATION,
    TREE,
    VOID,
)
from mission_sim.world.drawing import (
    _Block,
    _Canvas,
    _Frame,
    _Plan,
    _rect,
    _rot,
    _scale,
)
from mission_sim.world.model import (
    F32,
    F64,
    RGB,
    U8,
    StyleName,
    World,
    WorldError,
    colorize,
    load_world,
    save_world,
)
from mission_sim.world.styles import (
    _ASPHALT,
    _BLOCK_TYPES,
    _CAR_M,
    _CONCRETE,
    _CONTAINER,
    _FLAT_ROOF,
    _GLASS,
    _GRASS,
    _GRAVEL,
    _GROUND,
    _INDUSTRIAL,
    _PAINT,
    _PARK,
    _PARKING,
    _PAVERS,
    _PERIMETER,
    _PILE,
    _RESIDENTIAL,
    _ROOF,
    _SOIL,
    _STYLE_IDS,
    _STYLES,
    _TEX_COARSE,
    _TEX_FINE,
    _TEX_HUE,
    _TEX_MED,
    _TREE_M,
    _WATER,
    _Style,
)

__all__ = [
    "RGB",
    "StyleName",
    "World",
    "WorldError",
    "colorize",
    "generate_world",
    "load_world",
    "save_world",
]


# --------------------------------------------------------------------------- generator
class _Generator:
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

    def pick(self, pal: tuple[RGB, ...], jitter: float = 9.0) -> RGB:
        base = pal[int(self.rng.integers(len(pal)))]
        j = self.rng.normal(0.0, jitter * 0.5, 3) + self.rng.normal(0.0, jitter)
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

    # ------------------------------------------------------------------ roads
    def _line_positions(self) -> list[float]:
        rng, st = self.rng, self.st
        pos = [float(rng.uniform(0.3, 0.9)) * self.u(st.block_m)]
        while True:
            nxt = pos[-1] + self.u(st.block_m)
            if nxt > self.size_m - 0.25 * st.block_m[0]:
                return pos
            pos.append(nxt)

    def roads(self) -> list[tuple[F64, F64, float, float]]:
        """Draw the street grid and arterials; return (p0, p1, carriageway, sidewalk) pieces."""
        rng, st, s = self.rng, self.st, self.size_m
        xs, ys = self._line_positions(), self._line_positions()
        sv = rng.uniform(-st.slant, st.slant, len(xs))
        sh = rng.uniform(-st.slant, st.slant, len(ys))
        nodes = np.zeros((len(xs), len(ys), 2))
        for i, xi in enumerate(xs):
            for j, yj in enumerate(ys):
                # x = xi + sv*(y - s/2), y = yj + sh*(x - s/2)
                x = (xi + sv[i] * (yj - sh[j] * s / 2 - s / 2)) / (1 - sv[i] * sh[j])
                y = yj + sh[j] * (x - s / 2)
                nodes[i, j] = (x, y)
        nodes += rng.normal(0.0, st.node_jitter_m, nodes.shape)
        m = 30.0
        edges: list[tuple[F64, F64, float, float]] = []
        for i, xi in enumerate(xs):
            ends = [np.array([xi + sv[i] * (-m - s / 2), -m])]
            chain = ends + [nodes[i, j] for j in range(len(ys))]
            chain.append(np.array([xi + sv[i] * (s + m - s / 2), s + m]))
            w, sw = self.u(st.street_m), self.u(st.sidewalk_m)
            edges += self._chain_edges(chain, w, sw)
        for j, yj in enumerate(ys):
            chain = [np.array([-m, yj + sh[j] * (-m - s / 2)])]
            chain += [nodes[i, j] for i in range(len(xs))]
            chain.append(np.array([s + m, yj + sh[j] * (s + m - s / 2)]))
            w, sw = self.u(st.street_m), self.u(st.sidewalk_m)
            edges += self._chain_edges(chain, w, sw)
        for _ in range(st.arterials):
            edges += self._arterial()
        cv = self.cv
        for p0, p1, w, sw in edges:
            cv.line(np.stack([p0, p1]), w + 2 * sw, IMPERVIOUS, _PAVERS, self.pick(st.pavers, 4))
        asphalt = self.pick(st.asphalt, 4)
        for p0, p1, w, _ in edges:
            cv.line(np.stack([p0, p1]), w, IMPERVIOUS, _ASPHALT, asphalt)
        paint = (222, 222, 216)
        for p0, p1, w, _ in edges:
            length = float(np.linalg.norm(p1 - p0))
            if w < 7.0 or length < 24.0:
                continue
            d = (p1 - p0) / length
            for t in np.arange(10.0, length - 10.0, 9.0):
                cv.line(np.stack([p0 + d * t, p0 + d * (t + 3.0)]), 0.15, IMPERVIOUS, _PAINT, paint)
        return edges

    def _chain_edges(
        self, chain: list[F64], w: float, sw: float
    ) -> list[tuple[F64, F64, float, float]]:
        out = []
        for k in range(len(chain) - 1):
            inner = 0 < k < len(chain) - 2
            if inner and self.rng.random() < self.st.drop_edge:
                continue  # dropped edge: two blocks merge
            out.append((chain[k], chain[k + 1], w, sw))
        return out

    def _arterial(self) -> list[tuple[F64, F64, float, float]]:
        """A curved main road (cubic Bezier) crossing the world edge to edge."""
        rng, s = self.rng, self.size_m
        a, b = rng.uniform(0.1, 0.9, 2) * s
        p = np.array([[-40.0, a], [s * 0.33, rng.uniform(0, s)], [s * 0.66, rng.uniform(0, s)]])
        p = np.vstack([p, [[s + 40.0, b]]])
        if rng.random() < 0.5:
            p = p[:, ::-1].copy()
        t = np.linspace(0.0, 1.0, 64)[:, None]
        curve = (
            (1 - t) ** 3 * p[0]
            + 3 * (1 - t) ** 2 * t * p[1]
            + 3 * (1 - t) * t**2 * p[2]
            + t**3 * p[3]
        )
        w, sw = self.u(self.st.arterial_m), self.u(self.st.sidewalk_m) + 0.5
        return [(curve[k], curve[k + 1], w, sw) for k in range(len(curve) - 1)]

    def street_furniture(self, edges: list[tuple[F64, F64, float, float]]) -> None:
        """Parked cars along the curbs, some moving cars, street trees on sidewalks."""
        rng, st = self.rng, self.st
        for p0, p1, w, sw in edges:
            length = float(np.linalg.norm(p1 - p0))
            if length < 1.0:
                continue
            d = (p1 - p0) / length
            n = np.array([-d[1], d[0]])
            short = length < 20.0  # an arterial piece: no intersections to keep clear of
            margin = 0.0 if short else 9.0
            for side in (-1.0, 1.0):
                if not short and rng.random() < st.street_parking_p:
                    t = margin + rng.uniform(0.0, 4.0)
                    while t < length - margin - 2.5:
                        if rng.random() < 0.8:
                            c = p0 + d * (t + 2.25) + n * side * (w / 2 - 1.1)
                            self.add_car(c, _rot(d, rng.normal(0, 1.5)))
                        t += 4.6 + self.u(st.parking_gap_m)
                if rng.random() < (0.15 if short else 0.25):
                    t = rng.uniform(0.0, length)
                    if margin < t < length - margin:
                        lane = w / 2 - (1.1 if short or w < 7 else 3.2)
                        self.add_car(p0 + d * t + n * side * lane, d)
                if rng.random() < st.street_tree_p * (0.3 if short else 1.0):
                    t = margin + rng.uniform(0.0, 6.0)
                    while t < length - margin:
                        c = p0 + d * t + n * side * (w / 2 + sw * rng.uniform(0.4, 0.8))
                        self.add_tree(c, rng.uniform(2.5, 4.8))
                        t += rng.uniform(9.0, 15.0)

    # ------------------------------------------------------------------ blocks
    def blocks(self) -> None:
        free = (self.cv.lab == VOID).astype(np.uint8)
        n, comp, stats, _ = cv2.connectedComponentsWithStats(free, connectivity=4)
        del free
        res = self.res
        infos: list[_Block] = []
        for k in range(1, n):
            x0, y0, bw, bh, area = (int(v) for v in stats[k])
            if area == 0:
                continue
            mask = comp[y0 : y0 + bh, x0 : x0 + bw] == k
            m8 = mask.astype(np.uint8)
            dt = cv2.distanceTransform(m8, cv2.DIST_L2, 3)
            dt *= np.float32(res)
            contours, _ = cv2.findContours(m8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cnt = max(contours, key=cv2.contourArea)
            (cx, cy), (rw, rh), ang = cv2.minAreaRect(cnt)
            u = np.array([math.cos(math.radians(ang)), math.sin(math.radians(ang))])
            if rw < rh:
                rw, rh = rh, rw
                u = np.array([-u[1], u[0]])
            frame = _Frame(
                c=np.array([(cx + x0 + 0.5) * res, (cy + y0 + 0.5) * res]),
                u=u,
                v=np.array([-u[1], u[0]]),
                lu=rw * res / 2,
                lv=rh * res / 2,
            )
            canvas = _Canvas(bh, bw, res, x0, y0)
            infos.append(_Block(x0, y0, mask, dt, frame, area * res * res, canvas))
        del comp
        kinds = self._assign(infos)
        for blk, kind in zip(infos, kinds, strict=True):
            self._fillers()[kind](blk)
            bh, bw = blk.mask.shape
            sl = (slice(blk.y0, blk.y0 + bh), slice(blk.x0, blk.x0 + bw))
            m, loc = blk.mask, blk.canvas
            np.copyto(self.cv.lab[sl], loc.lab, where=m)
            np.copyto(self.cv.mat[sl], loc.mat, where=m)
            np.copyto(self.cv.hgt[sl], loc.hgt, where=m)
            np.copyto(self.cv.col[sl], loc.col, where=m[..., None])

    def _fillers(self) -> dict[str, Callable[[_Block], None]]:
        return {
            "verge": self._verge,
            _RESIDENTIAL: self._residential,
            _PERIMETER: self._perimeter,
            _PARK: self._park,
            _PARKING: self._parking,
            _INDUSTRIAL: self._industrial,
        }

    @staticmethod
    def _feasible(blk: _Block, kind: str) -> bool:
        f = blk.frame
        need = {_RESIDENTIAL: 9.0, _PERIMETER: 24.0, _PARK: 8.0, _PARKING: 7.0, _INDUSTRIAL: 14.0}
        return f.lv >= need[kind] and blk.area_m2 >= 900.0

    def _assign(self, blocks: list[_Block]) -> list[str]:
        """Block types: each type once where a block allows it, the rest by style weights."""
        rng = self.rng
        kinds = ["verge"] * len(blocks)
        big = [i for i, b in enumerate(blocks) if b.area_m2 >= 900.0 and b.frame.lv >= 7.0]
        big.sort(key=lambda i: -blocks[i].area_m2)
        # The guaranteed types go to the larger blocks, so each covers a fair share.
        top = big[: max(5, len(big) // 2)]
        order = [top[int(k)] for k in rng.permutation(len(top))] + big[len(top) :]
        for kind in rng.permutation(np.array(_BLOCK_TYPES)):
            for i in order:
                if kinds[i] == "verge" and self._feasible(blocks[i], str(kind)):
                    kinds[i] = str(kind)
                    break
        w = np.array(self.st.block_weights)
        for i in big:
            if kinds[i] != "verge":
                continue
            ok = np.array([self._feasible(blocks[i], k) for k in _BLOCK_TYPES])
            if not ok.any():
                continue
            p = w * ok
            kinds[i] = _BLOCK_TYPES[int(rng.choice(len(_BLOCK_TYPES), p=p / p.sum()))]
        return kinds

    def _verge(self, b: _Block) -> None:
        rng, st = self.rng, self.st
        b.canvas.fill(b.mask, LOW_VEGETATION, _GRASS, self.pick(st.grass))
        if b.area_m2 > 40 and rng.random() < 0.4:
            for c in b.sample(rng, b.dt_m > 2.0, 1 + int(b.area_m2 // 400)):
                self.add_tree(c, rng.uniform(2.0, 4.0))
        if b.area_m2 > 60 and rng.random() < 0.2:
            for c in b.sample(rng, b.dt_m > 1.5, 1):
                r = rng.uniform(1.0, 3.0)
                b.canvas.circle(c, r, CLUTTER, _SOIL, self.pick(st.soil), 0.3)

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

    # ------------------------------------------------------------------ objects
    def objects(self) -> None:
        """Cars, then crowns over them: the label is what is seen from above."""
        cv, rng = self.cv, self.rng
        for c, hd, col in self.cars:
            ln, wd = 4.5 * rng.uniform(0.92, 1.08), 1.8 * rng.uniform(0.95, 1.05)
            cv.poly(_rect(c, hd, ln / 2, wd / 2), CAR, _CAR_M, col, 1.5)
            glass = (40, 44, 52)
            cv.poly(_rect(c + hd * ln * 0.17, hd, ln * 0.1, wd * 0.4), CAR, _GLASS, glass, 1.5)
            cv.poly(_rect(c - hd * ln * 0.3, hd, ln * 0.06, wd * 0.38), CAR, _GLASS, glass, 1.5)
        for c, r, col, h in self.trees:
            cv.circle(c, r, TREE, _TREE_M, col, h)

    # ------------------------------------------------------------------ rendering
    def white(self, amplitude: float) -> F32:
        """Uniform white noise with standard deviation ``amplitude`` (cheap int8 draws)."""
        q = self.rng.integers(-63, 64, (self.n, self.n), dtype=np.int8)
        out = q.astype(np.float32)
        out *= np.float32(amplitude / 36.95)  # std of U{-63..63} is 36.95
        return out

    def noise(self, scale_m: float) -> F32:
        """Unit-variance smooth noise with features of about ``scale_m`` metres."""
        n = self.n
        s = scale_m / self.res
        if s < 1.5:
            return self.white(1.0)
        g = max(2, math.ceil(n / s) + 1)
        grid = self.rng.standard_normal((g, g), dtype=np.float32)
        big = np.asarray(cv2.resize(grid, (n, n), interpolation=cv2.INTER_CUBIC), np.float32)
        std = float(big[:: max(1, n // 200), :: max(1, n // 200)].std()) + 1e-6
        big *= np.float32(1.0 / std)
        return big

    def shadows(self) -> U8:
        """Soft cast-shadow mask (0..255) from heights along the sun direction."""
        h = self.cv.hgt.astype(np.int16)
        s = h.copy()
        d = -self.sun_xy  # shadows fall away from the sun
        pen = self.res * 10.0 * math.tan(self.sun_el)  # decimetres of drop per pixel
        step = 1
        n = self.n
        # Max-plus doubling: after k rounds s(p) = max_{t<2^k} h(p - t d) - t pen.
        while step * pen < 256 and step < n:
            dx, dy = round(step * d[0]), round(step * d[1])
            p = np.int16(min(30000, round(step * pen)))
            if abs(dx) < n and abs(dy) < n:
                src = s[max(0, -dy) : n - max(0, dy), max(0, -dx) : n - max(0, dx)] - p
                dst = s[max(0, dy) : n - max(0, -dy), max(0, dx) : n - max(0, -dx)]
                np.maximum(dst, src, out=dst)
            step *= 2
        h += 3  # tolerance: a surface does not shadow itself
        mask = (s > h).view(np.uint8) * np.uint8(255)
        del s, h
        k = max(3, 2 * round(0.3 / self.res) + 1)
        return np.asarray(cv2.blur(mask, (k, k)), np.uint8)

    def crown_relief(self, mult: F32) -> None:
        """Shade tree crowns as domes lit from the sun (multiplies ``mult`` in place)."""
        tree = (self.cv.lab == TREE).view(np.uint8)
        idx = np.flatnonzero(tree)
        if idx.size == 0:
            return
        radius = 3.0
        dt = np.asarray(cv2.distanceTransform(tree, cv2.DIST_L2, 3), np.float32)
        dt *= np.float32(self.res)
        np.minimum(dt, np.float32(radius), out=dt)
        gx = np.asarray(cv2.Sobel(dt, cv2.CV_32F, 1, 0, ksize=3), np.float32).ravel()[idx]
        gy = np.asarray(cv2.Sobel(dt, cv2.CV_32F, 0, 1, ksize=3), np.float32).ravel()[idx]
        d = dt.ravel()[idx]
        del dt
        # dz/d(dt) of a dome: steep at the rim, flat on top; Sobel gain 8, metres per px.
        slope = (np.float32(1.8) - d * np.float32(1.8 / radius)) * np.float32(1 / (8 * self.res))
        gx *= slope
        gy *= slope
        el = self.sun_el
        lx, ly = self.sun_xy * math.cos(el)
        lz = math.sin(el)
        lam = (np.float32(lz) - gx * np.float32(lx) - gy * np.float32(ly)) / np.sqrt(
            gx * gx + gy * gy + np.float32(1.0)
        )
        lam *= np.float32(1.0 / lz)
        np.clip(lam, 0.35, 1.5, out=lam)
        flat = mult.reshape(-1)
        flat[idx] *= lam

    def render(self) -> U8:
        st, n, cv = self.st, self.n, self.cv
        mult = np.ones((n, n), np.float32)
        for scale_m, lut in ((0.2, _TEX_FINE), (1.2, _TEX_MED), (7.0, _TEX_COARSE)):
            nz = self.noise(scale_m)
            nz *= lut[cv.mat]
            mult += nz
            del nz
        np.clip(mult, 0.35, 1.8, out=mult)
        self.crown_relief(mult)
        drift = self.noise(120.0)
        drift *= np.float32(st.illum_amp)
        drift += np.float32(1.0)
        ang = self.rng.uniform(0, 2 * math.pi)
        ramp = np.linspace(-0.5, 0.5, n, dtype=np.float32) * np.float32(st.illum_amp)
        drift += ramp[:, None] * np.float32(math.sin(ang))
        drift += ramp[None, :] * np.float32(math.cos(ang))
        mult *= drift
        del drift
        hue = self.noise(25.0)
        hue *= _TEX_HUE[cv.mat]
        shadow = self.shadows()
        levels = np.arange(256, dtype=np.float32) / np.float32(255.0)
        out = np.empty((n, n, 3), np.uint8)
        for ch in range(3):
            x = cv.col[..., ch].astype(np.float32)
            x *= mult
            # Shadow darkening, channel gain and contrast folded into one lookup.
            gain = st.gains[ch] * st.contrast
            x *= (np.float32(gain) * (1 - levels * np.float32(st.shadow_strength[ch])))[shadow]
            if ch == 0:
                hue += np.float32(1.0)
                x *= hue
            elif ch == 2:
                np.subtract(np.float32(2.0), hue, out=hue)  # 1 - original hue
                x *= hue
            x += np.float32(st.haze[ch] - 128.0 * (st.contrast - 1.0) + 0.5)
            x = np.asarray(cv2.GaussianBlur(x, (0, 0), st.blur_px), np.float32)
            x += self.white(st.noise_sigma)
            np.clip(x, 0.0, 255.0, out=x)
            out[..., ch] = x  # truncation after +0.5 rounds
            del x
        return out


def generate_world(
    *,
    size: int,
    seed: int,
    style: StyleName = "target",
    resolution_m: float = 0.15,
) -> World:
    """Generate a ``size`` x ``size`` world; identical inputs give identical bytes."""
    if style not in _STYLES:
        raise ValueError(f"style must be one of {sorted(_STYLES)}, got {style!r}")
    if not isinstance(size, int) or size < 16:
        raise ValueError(f"size must be an int >= 16 pixels, got {size!r}")
    if not (resolution_m > 0 and math.isfinite(resolution_m)):
        raise ValueError(f"resolution_m must be a positive number, got {resolution_m!r}")
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, _STYLE_IDS[style]]))
    gen = _Generator(size, float(resolution_m), _STYLES[style], rng)
    edges = gen.roads()
    gen.street_furniture(edges)
    gen.blocks()
    gen.objects()
    rgb = gen.render()
    labels = gen.cv.lab
    return World(rgb=rgb, labels=labels, resolution_m=float(resolution_m), style=style, seed=seed)
