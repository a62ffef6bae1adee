"""Roads of a synthetic world: the street grid, an arterial, and street furniture."""

from __future__ import annotations

import numpy as np

from mission_sim.world.classes import (
    IMPERVIOUS,
)
from mission_sim.world.drawing import (
    _rot,
)
from mission_sim.world.generator import _State
from mission_sim.world.model import (
    F64,
)
from mission_sim.world.styles import (
    _ASPHALT,
    _PAINT,
    _PAVERS,
)


class _Roads(_State):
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
