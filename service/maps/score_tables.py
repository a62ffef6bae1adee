"""Eq. 2's per-cell information value summed over the map: exact sparse prefix sums (pure numpy).

The planner scores a candidate footprint by the sum of c_u over unknown cells and M_U / M_T
over observed ones (Eq. 2). These summed-area tables give that sum in O(1) per footprint;
the live map keeps them beside its layers and updates the tile rows a fused batch touched.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

TILE = 128  # tile side in cells for the sparse prefix sums and the contour crops

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def tile_grid(height: int, width: int, tile: int) -> tuple[int, int]:
    return -(-height // tile), -(-width // tile)


def active_tiles(known: BoolArray, tile: int) -> BoolArray:
    """(nR, nC) mask of the tiles that contain at least one known cell."""
    height, width = known.shape
    n_rows, n_cols = tile_grid(height, width, tile)
    full = height // tile
    bands = np.zeros((n_rows, n_cols * tile), np.bool_)
    if full:
        # OR over the rows of each band: vectorised along the contiguous last axis.
        bands[:full, :width] = np.logical_or.reduce(
            known[: full * tile].reshape(full, tile, width), axis=1
        )
    if full < n_rows:
        bands[full, :width] = np.logical_or.reduce(known[full * tile :], axis=0)
    return np.asarray(bands.reshape(n_rows, n_cols, tile).any(axis=2), np.bool_)


class ScoreTables:
    """Exact prefix sums S(r, c) = sum_{y<r, x<c} w[y, x] of w = known * (M_U / max(M_T, 1) - c_u).

    w vanishes outside active tiles (those with a known cell), so only they are read. With
    r = R*T + a and c = C*T + b (tile indices R, C; offsets a, b):

        S(r, c) = band[r, C]                       sum_{y<r, x<C*T}         (tile-column prefix)
                + col[R, c] - col[R, C*T]          sum_{y<R*T, C*T<=x<c}    (tile-row prefix)
                + local_R[a, b'] - local_R[a, b0]  sum_{R*T<=y<r, C*T<=x<c} (inside tile R, C)

    ``band`` is (H+1, nC+1), ``col`` (nR+1, W+1); ``local_R`` is the float64 summed-area table of
    tile row R's active tiles packed side by side (b0 = packed start of tile C, b' = b0 + b).
    Building costs one pass over the active cells; a query costs O(1).
    """

    def __init__(
        self,
        known: BoolArray,
        uncertainty: npt.NDArray[Any],
        train_count: npt.NDArray[Any],
        c_u: float,
        active: BoolArray | None = None,
        tile: int = TILE,
    ) -> None:
        """The tables over the ``active`` tiles (default: every tile with an observed cell,
        the whole map's tables)."""
        if active is None:
            active = active_tiles(known, tile)
        height, width = known.shape
        n_rows, n_cols = active.shape
        self.tile, self.c_u, self.shape = tile, c_u, (height, width)
        self.active = active
        self.row_sums = np.zeros((height, n_cols), np.float64)  # w summed along a row in a tile
        self.col_sums = np.zeros((n_rows, width), np.float64)  # w summed along a column in a tile
        self.packed_start = np.full((n_rows, n_cols), -1, np.int64)
        self.local: list[FloatArray] = [np.zeros((0, 0))] * n_rows  # inactive rows stay empty
        for big_r in range(n_rows):
            self._build_row(big_r, known, uncertainty, train_count)
        self._finish()

    def tile_rows(self, row0: int, row1: int) -> range:
        """The tile rows that map rows [row0, row1) fall in (clipped to the map)."""
        first, last = max(row0, 0), min(row1, self.shape[0])
        return range(first // self.tile, (last - 1) // self.tile + 1) if last > first else range(0)

    def update(
        self,
        known: BoolArray,
        uncertainty: npt.NDArray[Any],
        train_count: npt.NDArray[Any],
        tile_rows: set[int],
    ) -> None:
        """Rebuild the tables after the cells of ``tile_rows`` changed (the rest must not have):
        the same tables a fresh build gives, at the cost of those tile rows."""
        tile = self.tile
        height = self.shape[0]
        for big_r in sorted(tile_rows):
            y0, y1 = big_r * tile, min(height, (big_r + 1) * tile)
            self.active[big_r] = active_tiles(known[y0:y1], tile)[0]
            self._build_row(big_r, known, uncertainty, train_count)
        if tile_rows:
            self._finish()

    def _build_row(
        self,
        big_r: int,
        known: BoolArray,
        uncertainty: npt.NDArray[Any],
        train_count: npt.NDArray[Any],
    ) -> None:
        tile, c_u = self.tile, self.c_u
        height, width = self.shape
        y0, y1 = big_r * tile, min(height, (big_r + 1) * tile)
        self.row_sums[y0:y1] = 0.0
        self.col_sums[big_r] = 0.0
        self.packed_start[big_r] = -1
        self.local[big_r] = np.zeros((0, 0))
        tiles = np.flatnonzero(self.active[big_r])
        if tiles.size == 0:
            return
        starts = tiles * tile
        widths = np.minimum(starts + tile, width) - starts
        packed = np.concatenate(([0], np.cumsum(widths)))
        # Columns of the active tiles, packed: repeat each tile start, add 0..width-1.
        cols = np.repeat(starts - packed[:-1], widths) + np.arange(packed[-1])
        w = np.empty((y1 - y0, int(packed[-1])), np.float32)
        # Runs of adjacent active tiles are read through slices (fancy-index gathers of three
        # layers cost more than computing the values).
        breaks = np.flatnonzero(np.diff(tiles) != 1) + 1
        for first, last in zip(
            np.concatenate(([0], breaks)), np.concatenate((breaks, [tiles.size])), strict=True
        ):
            x0, x1 = int(starts[first]), int(starts[last - 1] + widths[last - 1])
            p0 = int(packed[first])
            self._values(
                known[y0:y1, x0:x1],
                uncertainty[y0:y1, x0:x1],
                train_count[y0:y1, x0:x1],
                c_u,
                out=w[:, p0 : p0 + x1 - x0],
            )
        sat = np.asarray(cv2.integral(w, sdepth=cv2.CV_64F), np.float64)
        self.local[big_r] = sat
        self.packed_start[big_r, tiles] = packed[:-1]
        at_tile_edges = sat[:, packed]  # (rows + 1, tiles + 1): prefix over whole tiles
        self.row_sums[y0:y1, tiles] = np.diff(np.diff(at_tile_edges, axis=1), axis=0)
        self.col_sums[big_r, cols] = np.diff(sat[-1])

    def _finish(self) -> None:
        height, width = self.shape
        n_rows, n_cols = self.active.shape
        band = np.zeros((height + 1, n_cols + 1), np.float64)
        np.cumsum(np.cumsum(self.row_sums, axis=1), axis=0, out=band[1:, 1:])
        col = np.zeros((n_rows + 1, width + 1), np.float64)
        np.cumsum(np.cumsum(self.col_sums, axis=0), axis=1, out=col[1:, 1:])
        self.band = band
        self.col = col

    @staticmethod
    def _values(
        known: BoolArray,
        unc: npt.NDArray[Any],
        train: npt.NDArray[Any],
        c_u: float,
        out: npt.NDArray[np.float32],
    ) -> None:
        # Eq. 2 per observed cell, M_U / M_T (M_U where M_T = 0), minus the unknown-cell c_u
        # that the caller adds back for every cell of a window.
        np.divide(unc, np.maximum(train, 1), out=out, casting="unsafe")
        out -= np.float32(c_u)
        out *= known

    def prefix(self, r: IntArray, c: IntArray) -> FloatArray:
        """S(r, c) for arrays of corners with 0 <= r <= H, 0 <= c <= W."""
        tile = self.tile
        big_r, a = np.divmod(r, tile)
        big_c, b = np.divmod(c, tile)
        out: FloatArray = np.asarray(
            self.band[r, big_c] + self.col[big_r, c] - self.col[big_r, big_c * tile], np.float64
        )
        # Corners on a tile edge (a or b = 0) have no in-tile part; neither do inactive tiles.
        inner = (a > 0) & (b > 0)
        inner[inner] = self.packed_start[big_r[inner], big_c[inner]] >= 0
        for band_r in np.unique(big_r[inner]):
            sel = np.flatnonzero(inner & (big_r == band_r))
            sat = self.local[band_r]
            b0 = self.packed_start[band_r, big_c[sel]]
            out[sel] += sat[a[sel], b0 + b[sel]] - sat[a[sel], b0]
        return out

    def box_sums(self, r0: IntArray, r1: IntArray, c0: IntArray, c1: IntArray) -> FloatArray:
        """sum of w over rows [r0, r1) x cols [c0, c1) for arrays of boxes inside the map."""
        r = np.concatenate([r1, r0, r1, r0])
        c = np.concatenate([c1, c1, c0, c0])
        s11, s01, s10, s00 = np.split(self.prefix(r, c), 4)
        return np.asarray(s11 - s01 - s10 + s00, np.float64)

    def magnitude(self) -> float:
        """Upper bound on |S| (for tie tolerances)."""
        return float(max(np.abs(self.band).max(), np.abs(self.col).max()))
