"""Semantic map of one area: per-class log-odds, mean uncertainty and hit counts (pure numpy/cv2).

Geometry follows the README's Conventions: cell (row, col), origin top-left, x along columns.

Storage (per cell, K classes), chosen so that a 6000 x 6000 map with K = 7 stays under 1 GiB:

* semantics: int16 fixed-point *evidence* e_k = (l_k - max_j l_j) * 1600 in a [K, H, W] array,
  where l_k is the per-class binary log-odds of the paper's occupancy-grid update (prior
  l0 = logit(1/K), l_k += logit(p_k) - l0). Every fusion adds the same -l0 to all classes of a
  cell, so only the offsets from the cell's leader carry information about which class it is:
  we keep those. The leader sits at exactly 0 and the others are negative, so two classes that
  both keep gaining evidence (both predicted above 1/K) never meet at a cap: their gap grows
  instead. int16 saturation at -32768 (20.48 nat below the leader) is the customary log-odds
  clamp, at the bottom only, where ties among hopeless classes do not matter; it keeps a
  confident cell able to change its mind after a bounded number of contrary measurements.
  A fresh map (every class at the prior) is all zeros (np.zeros), and fixed point gives a
  uniform resolution of 1/1600 nat.
* uncertainty: float32 running mean of the per-pixel measurements (maximum likelihood).
* hits (M_hits) and training hits (M_T): uint16, saturating.

That is 7*2 + 4 + 2 + 2 = 22 bytes per cell: 792 MB (755 MiB) for 6000 x 6000.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

EVIDENCE_SCALE = 1600.0  # fixed-point units per nat of log-odds
_EVIDENCE_FLOOR = -32768.0  # int16 minimum: 20.48 nat below the cell's leader
_P_MIN, _P_MAX = 0.01, 0.99  # measurement clipping before renormalisation (DESIGN.md section 6)
_CHUNK_ROWS = 512  # row block for whole-map reductions: bounds temporaries to a few tens of MB
_FORMAT_VERSION = 2  # 1: evidence as the offset from the prior (converted on load)

_F32 = npt.NDArray[np.float32]
_Buffers = tuple[_F32, _F32, _F32]  # clipped probabilities, logits, per-cell sums


@dataclass(frozen=True)
class Window:
    """Rows [row0, row0 + rows) x cols [col0, col0 + cols) of a grid; may extend beyond it."""

    row0: int
    col0: int
    rows: int
    cols: int

    def inside(self, shape: tuple[int, ...]) -> bool:
        """True when the window lies completely inside a grid of ``shape[:2]``."""
        return (
            self.row0 >= 0
            and self.row0 + self.rows <= shape[0]
            and self.col0 >= 0
            and self.col0 + self.cols <= shape[1]
        )


def footprint_window(
    x: float, y: float, z: float, half_fov_deg: float, resolution_m: float
) -> Window:
    """Square nadir-camera footprint of a pose (x, y, z) in metres (README, Conventions)."""
    side_c = round(2.0 * z * math.tan(math.radians(half_fov_deg)) / resolution_m)
    col0 = round(x / resolution_m - side_c / 2)
    row0 = round(y / resolution_m - side_c / 2)
    return Window(row0=row0, col0=col0, rows=side_c, cols=side_c)


def centred_window(row: int, col: int, side_cells: int) -> Window:
    """Square window of ``side_cells`` whose centre cell is (row, col): starts at -side // 2."""
    half = side_cells // 2
    return Window(row0=row - half, col0=col - half, rows=side_cells, cols=side_cells)


def footprint_center_xy(
    row: int, col: int, side_cells: int, resolution_m: float
) -> tuple[float, float]:
    """Metric (x, y) whose footprint_window (of that side) is ``centred_window(row, col, side)``.

    For an even side the centre is the cell corner, for an odd side the cell centre, so the
    rounding in footprint_window never hits a .5 tie.
    """
    offset = side_cells / 2 - side_cells // 2
    return (col + offset) * resolution_m, (row + offset) * resolution_m


def _clip_window(
    window: Window, height: int, width: int
) -> tuple[tuple[slice, slice], tuple[slice, slice]] | None:
    """(map slices, window-local slices) of the part of ``window`` inside the map, or None."""
    r0, c0 = max(window.row0, 0), max(window.col0, 0)
    r1 = min(window.row0 + window.rows, height)
    c1 = min(window.col0 + window.cols, width)
    if r0 >= r1 or c0 >= c1:
        return None
    map_sl = (slice(r0, r1), slice(c0, c1))
    local_sl = (
        slice(r0 - window.row0, r1 - window.row0),
        slice(c0 - window.col0, c1 - window.col0),
    )
    return map_sl, local_sl


def _resize(img: npt.NDArray[Any], rows: int, cols: int) -> npt.NDArray[Any]:
    """Resize a 2D array to (rows, cols): area averaging when shrinking, bilinear when enlarging."""
    if img.shape == (rows, cols):
        return img
    shrinking = rows * cols < img.shape[0] * img.shape[1]
    interp = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    return np.asarray(cv2.resize(img, (cols, rows), interpolation=interp))


class SemanticMap:
    """One 2D semantic map of an area (see the module docstring for the layers)."""

    def __init__(
        self, height: int, width: int, num_classes: int, *, preallocate: bool = True
    ) -> None:
        """Empty map (prior everywhere).

        ``preallocate`` touches all layers now (about 0.3 s for 6000 x 6000): otherwise the OS
        zeroes the pages on the first fusion into each region, which makes those fusions ~6x
        slower. Pass False for short-lived or mostly empty maps.
        """
        if height <= 0 or width <= 0:
            raise ValueError(f"map size must be positive, got {height} x {width}")
        if num_classes < 2:
            raise ValueError(f"need at least 2 classes, got {num_classes}")
        self.height = height
        self.width = width
        self.num_classes = num_classes
        # logit(1/K) = log(1 / (K - 1)): the uniform prior every cell starts from.
        self.prior_log_odds = math.log(1.0 / (num_classes - 1))
        # np.zeros maps fresh zero pages, so an untouched map costs (almost) no resident memory.
        self.evidence = np.zeros((num_classes, height, width), np.int16)
        self.uncertainty = np.zeros((height, width), np.float32)
        self.hits = np.zeros((height, width), np.uint16)
        self.train_hits = np.zeros((height, width), np.uint16)
        if preallocate:
            for layer in (self.evidence, self.uncertainty, self.hits, self.train_hits):
                layer.fill(0)
        self._buffers: dict[tuple[int, ...], _Buffers] = {}

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, self.width

    @property
    def nbytes(self) -> int:
        """Bytes held by all layers together."""
        layers = (self.evidence, self.uncertainty, self.hits, self.train_hits)
        return int(sum(a.nbytes for a in layers))

    @property
    def observed(self) -> npt.NDArray[np.bool_]:
        """Cells hit by at least one measurement."""
        return self.hits > 0

    # -- update ------------------------------------------------------------------------------

    def fuse(
        self,
        window: Window,
        probs: npt.NDArray[np.floating[Any]],
        uncertainty: npt.NDArray[np.floating[Any]],
        *,
        training: bool,
    ) -> None:
        """Fuse one prediction (probs [K, h, w], uncertainty [h, w]) into ``window`` only.

        The prediction is resized to the window's cell size; the part of a window outside the
        map is dropped. ``training`` marks frames that get human labels (counted in M_T).
        """
        k, h, w = probs.shape
        if k != self.num_classes:
            raise ValueError(f"expected {self.num_classes} classes, got {k}")
        if uncertainty.shape != (h, w):
            raise ValueError(f"uncertainty shape {uncertainty.shape} != probs {(h, w)}")
        clipped = _clip_window(window, self.height, self.width)
        if clipped is None:
            return
        map_sl, local_sl = clipped

        # Resize per class to the window's cells (cv2.resize handles at most 4 channels), crop to
        # the map, then clip each cell's measurement.
        if (h, w) != (window.rows, window.cols):
            probs = np.stack([_resize(probs[i], window.rows, window.cols) for i in range(k)])
        u = _resize(np.asarray(uncertainty, np.float32), window.rows, window.cols)[local_sl]
        p, logit, s = self._scratch(u.shape)
        np.clip(probs[(slice(None), *local_sl)], _P_MIN, _P_MAX, out=p)

        # Renormalised p_k = p_k / s, so logit(p_k) = log(p_k / (s - p_k)): one log per value.
        np.sum(p, axis=0, out=s)
        np.subtract(s, p, out=logit)
        np.divide(p, logit, out=logit)
        np.log(logit, out=logit)
        # Per-class binary log-odds (Elfes; the paper's Sec. III-A): l_k += logit(p_k) - l0. The
        # common -l0 cancels in the offsets from the leader, e_k = S * (l_k - max_j l_j).
        ev = self.evidence[(slice(None), *map_sl)]
        for i in range(k):  # logit_i <- e_i + S * logit_i, and s <- the running max
            cv2.addWeighted(
                ev[i], 1.0, logit[i], EVIDENCE_SCALE, 0.0, dst=logit[i], dtype=cv2.CV_32F
            )
            if i == 0:
                np.copyto(s, logit[0])
            else:
                np.maximum(s, logit[i], out=s)
        for i in range(k):  # e_i <- logit_i - max: the leader at exactly 0, rounded, saturated
            cv2.addWeighted(logit[i], 1.0, s, -1.0, 0.0, dst=ev[i], dtype=cv2.CV_16S)

        # Counts saturate at 65535 (numpy, not cv2.add: a 1 x 1 array would be taken as a scalar).
        hits = self.hits[map_sl]
        np.add(hits, 1, out=hits, where=hits < np.iinfo(np.uint16).max)
        if training:
            train = self.train_hits[map_sl]
            np.add(train, 1, out=train, where=train < np.iinfo(np.uint16).max)
        # Running mean (maximum likelihood estimate of the per-cell uncertainty).
        mean = self.uncertainty[map_sl]
        delta = u - mean
        delta /= hits
        mean += delta

    def _scratch(self, shape: tuple[int, ...]) -> _Buffers:
        # Reused per-frame buffers: fresh multi-MB temporaries would be page-faulted in on every
        # call, which costs about as much as the arithmetic. A map has one writer at a time.
        key = (self.num_classes, *shape)
        cached = self._buffers.get(key)
        if cached is None:
            cached = (
                np.empty(key, np.float32),
                np.empty(key, np.float32),
                np.empty(shape, np.float32),
            )
            self._buffers = {key: cached}  # keep one size: frames of a mission share it
        return cached

    # -- queries -------------------------------------------------------------------------------

    def log_odds(self, window: Window) -> npt.NDArray[np.float32]:
        """Per-class log-odds relative to the cell's leader, l_k - max_j l_j [K, rows, cols].

        0 for the leader (for every class where unobserved or outside the map), negative for the
        others, at least -20.48 nat.
        """
        out = np.zeros((self.num_classes, window.rows, window.cols), np.float32)
        clipped = _clip_window(window, self.height, self.width)
        if clipped is not None:
            map_sl, local_sl = clipped
            out[(slice(None), *local_sl)] = self.evidence[(slice(None), *map_sl)]
        out *= 1.0 / EVIDENCE_SCALE
        return out

    def probabilities(self, window: Window) -> npt.NDArray[np.float32]:
        """Class distribution [K, rows, cols]: exp(l_k - max_j l_j), normalised to sum 1.

        The ratio of two classes is the odds ratio exp(l_a - l_b) of their binary posteriors, so
        the order of the log-odds is kept strictly: normalised sigmoids would tend to equal
        shares for every class that keeps gaining evidence. Uniform where unobserved.
        """
        p = self.log_odds(window)  # in [-20.48, 0]: exp never underflows
        np.exp(p, out=p)
        p /= p.sum(axis=0, keepdims=True)
        return p

    def _argmax_block(self, rows: slice, cols: slice, first_class: int) -> npt.NDArray[np.uint8]:
        # Running max over the K class layers (K vectorised passes): np.argmax(axis=0) would copy
        # the transposed block. Strict '>' keeps the lowest class on ties, like np.argmax.
        ev = self.evidence
        best = ev[first_class, rows, cols].copy()
        labels = np.full(best.shape, first_class, np.uint8)
        for k in range(first_class + 1, self.num_classes):
            layer = ev[k, rows, cols]
            better = layer > best
            np.copyto(labels, np.uint8(k), where=better)
            np.maximum(best, layer, out=best)
        labels[self.hits[rows, cols] == 0] = 0
        return labels

    def argmax(self, *, real_classes_only: bool = False) -> npt.NDArray[np.uint8]:
        """Most likely class per cell [H, W] (0 = void where unobserved).

        With ``real_classes_only`` channel 0 (void) never wins, as the README's Conventions ask
        wherever a real class is needed (e.g. pseudo labels).
        """
        first = 1 if real_classes_only else 0
        out = np.empty((self.height, self.width), np.uint8)
        for r0 in range(0, self.height, _CHUNK_ROWS):
            rows = slice(r0, min(r0 + _CHUNK_ROWS, self.height))
            out[rows] = self._argmax_block(rows, slice(None), first)
        return out

    def render(
        self, window: Window, out_px: int, *, real_classes_only: bool = False
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
        """Labels, uncertainty and observed mask over ``window`` at out_px x out_px (nearest).

        Labels are 0 (void) and uncertainty 0 where unobserved or outside the map; used to
        render pseudo labels over a frame's footprint at image resolution.
        """
        labels = np.zeros((window.rows, window.cols), np.uint8)
        unc = np.zeros((window.rows, window.cols), np.float32)
        seen = np.zeros((window.rows, window.cols), np.uint8)
        clipped = _clip_window(window, self.height, self.width)
        if clipped is not None:
            (rows, cols), local_sl = clipped
            labels[local_sl] = self._argmax_block(rows, cols, 1 if real_classes_only else 0)
            unc[local_sl] = self.uncertainty[rows, cols]
            seen[local_sl] = self.hits[rows, cols] > 0
        size = (out_px, out_px)
        # Same nearest-neighbour rule as the simulator's label images (the README's Conventions).
        nearest = cv2.INTER_NEAREST
        out_labels = np.asarray(cv2.resize(labels, size, interpolation=nearest), np.uint8)
        out_unc = np.asarray(cv2.resize(unc, size, interpolation=nearest), np.float32)
        out_seen = np.asarray(cv2.resize(seen, size, interpolation=nearest), np.bool_)
        return out_labels, out_unc, out_seen

    # -- persistence -------------------------------------------------------------------------

    def copy(self) -> SemanticMap:
        new = SemanticMap.__new__(SemanticMap)
        new.height, new.width, new.num_classes = self.height, self.width, self.num_classes
        new.prior_log_odds = self.prior_log_odds
        new.evidence = self.evidence.copy()
        new.uncertainty = self.uncertainty.copy()
        new.hits = self.hits.copy()
        new.train_hits = self.train_hits.copy()
        new._buffers = {}
        return new

    def to_npz_bytes(self) -> bytes:
        """Compressed snapshot of all layers (np.savez_compressed)."""
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            version=np.int64(_FORMAT_VERSION),
            evidence_scale=np.float64(EVIDENCE_SCALE),
            evidence=self.evidence,
            uncertainty=self.uncertainty,
            hits=self.hits,
            train_hits=self.train_hits,
        )
        return buf.getvalue()

    @classmethod
    def from_npz_bytes(cls, data: bytes) -> SemanticMap:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            if int(z["version"]) not in (1, _FORMAT_VERSION) or float(z["evidence_scale"]) != (
                EVIDENCE_SCALE
            ):
                raise ValueError("unsupported semantic map snapshot format")
            version = int(z["version"])
            evidence = np.asarray(z["evidence"], np.int32)
            if version == 1:  # offsets from the prior: re-express relative to the leader
                evidence = np.maximum(evidence - evidence.max(axis=0), int(_EVIDENCE_FLOOR))
            k, h, w = evidence.shape
            new = cls.__new__(cls)
            new.height, new.width, new.num_classes = int(h), int(w), int(k)
            new.prior_log_odds = math.log(1.0 / (k - 1))
            new.evidence = np.ascontiguousarray(evidence, np.int16)
            new.uncertainty = np.ascontiguousarray(z["uncertainty"], np.float32)
            new.hits = np.ascontiguousarray(z["hits"], np.uint16)
            new.train_hits = np.ascontiguousarray(z["train_hits"], np.uint16)
            new._buffers = {}
        for name in ("uncertainty", "hits", "train_hits"):
            if getattr(new, name).shape != (h, w):
                raise ValueError(f"snapshot layer {name} has the wrong shape")
        return new
