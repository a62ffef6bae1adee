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

import cv2
import numpy as np

from mission_sim.world.classes import (
    CLUTTER,
    LOW_VEGETATION,
    VOID,
)
from mission_sim.world.details import _Details
from mission_sim.world.drawing import (
    _Block,
    _Canvas,
    _Frame,
)
from mission_sim.world.housing import _Housing
from mission_sim.world.industry import _Industry
from mission_sim.world.model import (
    RGB,
    StyleName,
    World,
    WorldError,
    colorize,
    load_world,
    save_world,
)
from mission_sim.world.open_land import _OpenLand
from mission_sim.world.render import _Render
from mission_sim.world.roads import _Roads
from mission_sim.world.styles import (
    _BLOCK_TYPES,
    _GRASS,
    _INDUSTRIAL,
    _PARK,
    _PARKING,
    _PERIMETER,
    _RESIDENTIAL,
    _SOIL,
    _STYLE_IDS,
    _STYLES,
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


class _Generator(_Roads, _Housing, _OpenLand, _Industry, _Details, _Render):
    """One world being drawn: roads, then blocks filled by kind, objects, the image."""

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
    gen.details(np.random.default_rng(np.random.SeedSequence([seed, _STYLE_IDS[style], 1])))
    gen.objects()
    rgb = gen.render()
    labels = gen.cv.lab
    return World(rgb=rgb, labels=labels, resolution_m=float(resolution_m), style=style, seed=seed)
