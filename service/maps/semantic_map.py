"""Semantic map of one area: per-class log-odds, mean uncertainty and hit counts (pure numpy/cv2).

Geometry follows the README's Conventions: cell (row, col), origin top-left, x along columns.

Storage (per cell, K classes), chosen so that a 6000 x 6000 map with K = 7 stays within 1.25 GiB:

* semantics: int32 fixed-point *evidence* e_k = S * (l_k - max_j l_j) in a [K, H, W] array, at
  S = 2^16 units per nat, where l_k is the per-class binary log-odds of the paper's occupancy-grid
  update (Sec. III-A: prior l0 = logit(1/K), l_k += logit(p_k) - l0). Every fusion adds the same
  -l0 to all classes of a cell, so only the offsets from the cell's leader say which class it
  is: we keep those, the leader at exactly 0 and the others below it.
  Each view adds round(S * logit(p_k)) to e_k, and re-centring on the new leader subtracts one
  integer from all classes, so e_a - e_b is exactly the sum of the rounded per-view increments
  of a and b: the same views in any order give the same evidence, and after n views the gap
  between two classes is within n * 1.2 / S nat of exact fusion's (0.018 nat after 1000 views).
  There is no clamp near the leader: a class may fall 32 736 nat behind before it is held at
  the floor, which takes over 3 500 maximally confident contrary views (at most 9.2 nat each);
  only such a hopeless class forgets. A fresh map (every class at the prior) is all zeros.
* uncertainty: float32 running mean of the per-pixel measurements (maximum likelihood).
* hits (M_hits) and training hits (M_T): uint16, saturating.

That is 7*4 + 4 + 2 + 2 = 36 bytes per cell: 1.296 GB (1.207 GiB) for 6000 x 6000.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

EVIDENCE_SCALE = 65536.0  # fixed-point units per nat of log-odds (2^16)
# One view moves a class by at most |logit| <= log((0.01 + 0.99 (K - 1)) / 0.01) <= 10.2 nat for
# K <= 256, under 2^20 units; the floor leaves 2^21 units of headroom above int32's minimum, so
# adding a view and re-centring never overflows before the floor is applied.
_EVIDENCE_FLOOR = -(2**31) + 2**21  # -32 736 nat below the cell's leader
_MAX_CLASSES = 256  # labels are uint8
_P_MIN, _P_MAX = 0.01, 0.99  # measurement clipping before renormalisation (docs/design.md §6)
_CHUNK_ROWS = 512  # row block for whole-map reductions: bounds temporaries to a few tens of MB
# 1: int16 offsets from the prior at 1600 units per nat; 2: int16 offsets from the leader at 1600
# units per nat (both converted on load); 3: int32 offsets from the leader at 2^16 units per nat.
_FORMAT_VERSION = 3
_LEGACY_SCALE = 1600.0
_LEGACY_FLOOR = -32768

_F32 = npt.NDArray[np.float32]
_I32 = npt.NDArray[np.int32]
# clipped probabilities, logits, per-cell sums, per-class increments, per-cell leader
_Buffers = tuple[_F32, _F32, _F32, _I32, _I32]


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


def pose_cell(x: float, y: float, resolution_m: float) -> tuple[int, int]:
    """The cell (row, col) that a metric position (x, y) lies in (README, Conventions): a point
    on a cell edge belongs to the cell that starts there. One millionth of a cell of slack
    absorbs the float error of positions made from cells (x = col * resolution_m), so this is
    the inverse of :func:`footprint_center_xy` for either footprint parity."""
    return math.floor(y / resolution_m + 1e-6), math.floor(x / resolution_m + 1e-6)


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
        if not 2 <= num_classes <= _MAX_CLASSES:
            raise ValueError(f"need 2 to {_MAX_CLASSES} classes, got {num_classes}")
        self.height = height
        self.width = width
        self.num_classes = num_classes
        # logit(1/K) = log(1 / (K - 1)): the uniform prior every cell starts from.
        self.prior_log_odds = math.log(1.0 / (num_classes - 1))
        # np.zeros maps fresh zero pages, so an untouched map costs (almost) no resident memory.
        self.evidence = np.zeros((num_classes, height, width), np.int32)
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
        p, logit, s, inc, lead = self._scratch(u.shape)
        np.clip(probs[(slice(None), *local_sl)], _P_MIN, _P_MAX, out=p)

        # Renormalised p_k = p_k / s, so logit(p_k) = log(p_k / (s - p_k)): one log per value.
        np.sum(p, axis=0, out=s)
        np.subtract(s, p, out=logit)
        np.divide(p, logit, out=logit)
        np.log(logit, out=logit)
        # Per-class binary log-odds (Elfes; the paper's Sec. III-A): l_k += logit(p_k) - l0. The
        # common -l0 cancels in the offsets from the leader, e_k = S * (l_k - max_j l_j). The
        # increment is rounded once, to an integer under 2^20 (exact in float32), and everything
        # after it is integer arithmetic: no rounding depends on the evidence already stored.
        np.multiply(logit, EVIDENCE_SCALE, out=logit)
        np.rint(logit, out=logit)
        np.copyto(inc, logit, casting="unsafe")
        ev = self.evidence[(slice(None), *map_sl)]
        np.add(inc, ev, out=inc)
        np.max(inc, axis=0, out=lead)
        np.subtract(inc, lead, out=inc)  # the new leader at exactly 0
        np.maximum(inc, _EVIDENCE_FLOOR, out=ev)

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
                np.empty(key, np.int32),
                np.empty(shape, np.int32),
            )
            self._buffers = {key: cached}  # keep one size: frames of a mission share it
        return cached

    # -- queries -------------------------------------------------------------------------------

    def log_odds(self, window: Window) -> npt.NDArray[np.float32]:
        """Per-class log-odds relative to the cell's leader, l_k - max_j l_j [K, rows, cols].

        0 for the leader (for every class where unobserved or outside the map), negative for the
        others, at least -32 736 nat.
        """
        out = np.zeros((self.num_classes, window.rows, window.cols), np.float32)
        clipped = _clip_window(window, self.height, self.width)
        if clipped is not None:
            map_sl, local_sl = clipped
            out[(slice(None), *local_sl)] = self.evidence[(slice(None), *map_sl)]
        out *= 1.0 / EVIDENCE_SCALE
        return out

    def probabilities(self, window: Window) -> npt.NDArray[np.float64]:
        """Class distribution [K, rows, cols]: exp(l_k - max_j l_j), normalised to sum 1.

        The ratio of two classes is the odds ratio exp(l_a - l_b) of their binary posteriors, so
        the order of the log-odds is kept strictly: normalised sigmoids would tend to equal
        shares for every class that keeps gaining evidence. float64, so that exp keeps every
        class within 700 nat of the leader above zero and in order (float32 underflows past
        100 nat). Uniform where unobserved.
        """
        p = self.log_odds(window).astype(np.float64)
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
            version, scale = int(z["version"]), float(z["evidence_scale"])
            if (version, scale) not in (
                (1, _LEGACY_SCALE),
                (2, _LEGACY_SCALE),
                (_FORMAT_VERSION, EVIDENCE_SCALE),
            ):
                raise ValueError("unsupported semantic map snapshot format")
            evidence = np.asarray(z["evidence"], np.int64)
            if version == 1:  # offsets from the prior: re-express relative to the leader
                evidence = np.maximum(evidence - evidence.max(axis=0), _LEGACY_FLOOR)
            if version < _FORMAT_VERSION:  # int16 at 1600 units per nat: rescale (exact in
                # float64), what was floored at 20.48 nat behind stays there
                evidence = np.rint(evidence * (EVIDENCE_SCALE / _LEGACY_SCALE)).astype(np.int64)
            k, h, w = evidence.shape
            new = cls.__new__(cls)
            new.height, new.width, new.num_classes = int(h), int(w), int(k)
            new.prior_log_odds = math.log(1.0 / (k - 1))
            new.evidence = np.ascontiguousarray(evidence, np.int32)
            new.uncertainty = np.ascontiguousarray(z["uncertainty"], np.float32)
            new.hits = np.ascontiguousarray(z["hits"], np.uint16)
            new.train_hits = np.ascontiguousarray(z["train_hits"], np.uint16)
            new._buffers = {}
        for name in ("uncertainty", "hits", "train_hits"):
            if getattr(new, name).shape != (h, w):
                raise ValueError(f"snapshot layer {name} has the wrong shape")
        return new
