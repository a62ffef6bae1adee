"""Objects and rendering of a synthetic world: cars and crowns in painter's order, then
the RGB image from the label layers (texture, relief, shadows, illumination, noise)."""

from __future__ import annotations

import math
from statistics import NormalDist

import cv2
import numpy as np

from mission_sim.world.classes import (
    CAR,
    TREE,
)
from mission_sim.world.drawing import (
    _rect,
)
from mission_sim.world.generator import _State
from mission_sim.world.model import (
    F32,
    U8,
)
from mission_sim.world.styles import (
    _CAR_M,
    _GLASS,
    _GRASS,
    _TEX_COARSE,
    _TEX_FINE,
    _TEX_HUE,
    _TEX_MED,
    _TREE_M,
)


class _Render(_State):
    # ------------------------------------------------------------------ objects
    def objects(self) -> None:
        """Cars, then crowns over them: the label is what is seen from above."""
        cv, rng = self.cv, self.rng
        lengths = self.st.car_length_m
        for c, hd, col in self.cars:
            if lengths is None:
                ln, wd = 4.5 * rng.uniform(0.92, 1.08), 1.8 * rng.uniform(0.95, 1.05)
            else:  # small cars to vans, wider as they grow
                ln = rng.uniform(*lengths)
                wd = (1.45 + 0.12 * ln) * rng.uniform(0.95, 1.05)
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

    def patches(self, scale_m: float, share: float, soft: float = 0.5) -> F32:
        """A soft 0..1 mask of smooth patches of about ``scale_m`` covering ``share`` of the
        area (a thresholded unit-variance noise, ramping over ``soft`` of its sd)."""
        threshold = NormalDist().inv_cdf(1.0 - share)
        out = self.noise(scale_m)
        out -= np.float32(threshold)
        out *= np.float32(1.0 / soft)
        np.clip(out, 0.0, 1.0, out=out)
        return out

    def dry_weight(self) -> F32 | None:
        """Per-pixel blend towards the dry colour: lawns in dry patches fully, crowns half
        (None where the style has no dry patches)."""
        if not self.st.veg_dry:
            return None
        weight = self.patches(40.0, self.st.veg_dry)
        mat = self.cv.mat
        weight *= np.where(mat == _GRASS, np.float32(0.8), np.float32(0.0)) + np.where(
            mat == _TREE_M, np.float32(0.45), np.float32(0.0)
        )
        return weight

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
        if st.cloud_dark:  # cloud shadows: soft, large, across every boundary
            cloud = self.patches(60.0, st.cloud_cover, soft=0.8)
            cloud *= np.float32(-st.cloud_dark)
            cloud += np.float32(1.0)
            mult *= cloud
            del cloud
        dry = self.dry_weight()
        hue = self.noise(25.0)
        hue *= _TEX_HUE[cv.mat]
        shadow = self.shadows()
        levels = np.arange(256, dtype=np.float32) / np.float32(255.0)
        out = np.empty((n, n, 3), np.uint8)
        for ch in range(3):
            x = cv.col[..., ch].astype(np.float32)
            if dry is not None:  # x + w (dry - x)
                x += dry * (np.float32(st.veg_dry_colour[ch]) - x)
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
