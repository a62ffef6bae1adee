"""The long tail of looks inside each class (the `bench` style): small details that borrow
another class's look but keep their host's label, as real orthomosaics are full of (solar
panels and roof gardens are building; road markings, red pavers and concrete patches are
impervious surface; shrubs, flower beds and trodden paths are low vegetation). Each kind
covers a few per cent of its host, so a model learns them from many labelled pixels (dense
labels see every one) and a few random pixels per image rarely hit one; context tells them
apart (a panel lies inside a roof's outline and shadow, a shrub casts a short shadow where a
crown casts a long one).

Details change the image only: they are drawn where their host's label already is, so the
label map is exactly the one without them."""

from __future__ import annotations

import math

import cv2
import numpy as np

from mission_sim.world.classes import BUILDING, IMPERVIOUS, LOW_VEGETATION
from mission_sim.world.drawing import _rect, _rot
from mission_sim.world.generator import _State
from mission_sim.world.model import F64, RGB
from mission_sim.world.styles import (
    _CONCRETE,
    _FLAT_ROOF,
    _GLASS,
    _GRASS,
    _PAINT,
    _PAVERS,
    _SOIL,
    _TREE_M,
)

_PANEL: tuple[RGB, ...] = ((34, 42, 70), (28, 30, 40), (46, 58, 88))
_FIXTURE: tuple[RGB, ...] = ((196, 196, 192), (168, 168, 164), (214, 212, 204))
_MARKING: tuple[RGB, ...] = ((228, 228, 222), (214, 204, 150))
_RED_PAVERS: tuple[RGB, ...] = ((150, 84, 68), (166, 98, 78), (128, 76, 66))
_PATCH: tuple[RGB, ...] = ((178, 176, 170), (160, 160, 156))
_FLOWERS: tuple[RGB, ...] = ((176, 72, 92), (196, 170, 64), (128, 84, 150), (190, 112, 60))
_PATH: tuple[RGB, ...] = ((150, 136, 108), (138, 126, 104))


class _Details(_State):
    def details(self, rng: np.random.Generator) -> None:
        """One detail per ``details_m2`` square metres of each host class, at random cells of
        it (none by default). Drawn with ``rng``, a stream of their own, so the world's other
        draws (cars, rendering noise) are the ones a world without details makes."""
        per_m2 = self.st.details_m2
        if per_m2 <= 0:
            return
        lab = self.cv.lab
        for host, draw in (
            (BUILDING, self._roof_detail),
            (IMPERVIOUS, self._ground_detail),
            (LOW_VEGETATION, self._vegetation_detail),
        ):
            where = np.flatnonzero(lab == host)
            n = int(where.size * self.res * self.res / per_m2)
            if n == 0:
                continue
            pick = rng.choice(where, size=n, replace=False)
            rows, cols = np.divmod(pick, self.n)
            jitter = rng.random((n, 2))
            centres = np.stack([cols + jitter[:, 0], rows + jitter[:, 1]], 1) * self.res
            for c in centres:
                draw(rng, c)

    @staticmethod
    def _heading(rng: np.random.Generator) -> F64:
        t = rng.uniform(0, 2 * math.pi)
        return np.array([math.cos(t), math.sin(t)])

    def _roof_detail(self, rng: np.random.Generator, c: F64) -> None:
        u = self._heading(rng)
        pick = rng.random()
        if pick < 0.45:  # a solar array: dark glass like water, cars' windows or shadow
            poly = _rect(c, u, rng.uniform(1.0, 3.2), rng.uniform(0.8, 2.0))
            self.overlay(poly, BUILDING, _GLASS, self.pick(_PANEL, 5.0, rng=rng), same_height=True)
        elif pick < 0.8:  # skylights, vents and air conditioners: light boxes like concrete
            poly = _rect(c, u, rng.uniform(0.4, 1.0), rng.uniform(0.4, 0.8))
            self.overlay(
                poly, BUILDING, _CONCRETE, self.pick(_FIXTURE, 6.0, rng=rng), same_height=True
            )
        else:  # a roof garden on a flat roof: lawn on top of a building
            poly = _rect(c, u, rng.uniform(1.5, 4.0), rng.uniform(1.2, 3.0))
            self.overlay(
                poly, BUILDING, _GRASS, self.pick(self.st.grass, rng=rng), same_height=True,
                on_material=_FLAT_ROOF,
            )  # fmt: skip

    def _ground_detail(self, rng: np.random.Generator, c: F64) -> None:
        u = self._heading(rng)
        pick = rng.random()
        if pick < 0.55:  # markings: a few dashes or a crossing of white or yellow paint
            col = self.pick(_MARKING, 4.0, rng=rng)
            v = _rot(u, 90.0)
            for k in range(int(rng.integers(2, 6))):
                at = c + u * (k * rng.uniform(1.2, 2.0))
                self.overlay(_rect(at, v, rng.uniform(0.9, 2.0), 0.25), IMPERVIOUS, _PAINT, col)
        elif pick < 0.8:  # red pavers or bricks, coloured like tiled roofs
            poly = _rect(c, u, rng.uniform(1.0, 3.0), rng.uniform(0.8, 2.0))
            self.overlay(poly, IMPERVIOUS, _PAVERS, self.pick(_RED_PAVERS, rng=rng))
        else:  # patched concrete, light like flat roofs
            poly = _rect(c, u, rng.uniform(1.5, 4.0), rng.uniform(1.2, 3.0))
            self.overlay(poly, IMPERVIOUS, _CONCRETE, self.pick(_PATCH, 6.0, rng=rng))

    def _vegetation_detail(self, rng: np.random.Generator, c: F64) -> None:
        u = self._heading(rng)
        pick = rng.random()
        if pick < 0.5:  # a shrub: a crown's look, a short shadow
            poly = _rect(c, u, rng.uniform(0.6, 1.6), rng.uniform(0.5, 1.3))
            self.overlay(
                poly, LOW_VEGETATION, _TREE_M, self.pick(self.st.tree, 10.0, rng=rng),
                height_m=rng.uniform(0.8, 1.8),
            )  # fmt: skip
        elif pick < 0.75:  # a flower bed
            poly = _rect(c, u, rng.uniform(0.8, 2.5), rng.uniform(0.5, 1.5))
            self.overlay(poly, LOW_VEGETATION, _SOIL, self.pick(_FLOWERS, 12.0, rng=rng))
        else:  # a trodden path, bare like soil
            end = c + u * rng.uniform(3.0, 8.0)
            poly = _rect((c + end) / 2, u, float(np.linalg.norm(end - c)) / 2, 0.35)
            self.overlay(poly, LOW_VEGETATION, _SOIL, self.pick(_PATH, 6.0, rng=rng))

    def overlay(
        self,
        poly_m: F64,
        host: int,
        mat: int,
        col: RGB,
        *,
        same_height: bool = False,
        height_m: float | None = None,
        on_material: int | None = None,
    ) -> None:
        """Paint ``poly_m``'s look (material, colour, and height where given) over the
        cells of it that carry ``host``'s label (with ``same_height``, only the surface at
        the centre's height: one roof; with ``on_material``, only cells of that material); the
        label map is left as it is."""
        cv, n = self.cv, self.n
        px = cv._px(poly_m)
        x0, y0 = (int(v) for v in np.maximum(0, np.floor(px.min(0) / 16.0)))
        x1, y1 = (int(v) for v in np.minimum(n, np.ceil(px.max(0) / 16.0) + 1))
        if x1 <= x0 or y1 <= y0:
            return
        inside = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillPoly(inside, [px - np.array([x0 * 16, y0 * 16], np.int32)], (1,), cv2.LINE_8, 4)
        win = (slice(y0, y1), slice(x0, x1))
        keep = (inside == 1) & (cv.lab[win] == host)
        ci, cj = (int(v) for v in np.clip(np.floor(poly_m.mean(0) / self.res), 0, n - 1))
        if same_height:
            keep &= cv.hgt[win] == cv.hgt[cj, ci]
        if on_material is not None:
            keep &= cv.mat[win] == on_material
        cv.mat[win][keep] = mat
        cv.col[win][keep] = col
        if height_m is not None:
            cv.hgt[win][keep] = int(min(25.5, height_m) * 10)
