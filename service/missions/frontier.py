"""The frontier planner on the semantic map (pure numpy/cv2): Eq. 2 scores and frontiers.

The frontier planner follows Rückin et al. (RA-L 2024) §III-A: candidates every ``step_px``
along the frontiers of the observed area, filtered by the budget, scored by Eq. 2 over the
candidate's footprint; the best one wins (Eq. 1 with a one-step horizon).

Scoring uses exact prefix sums so a candidate costs O(1) whatever its footprint size. A dense
float64 summed-area table of a 6000 x 6000 map alone costs ~80 ms (plus ~70 ms for the per-cell
values), so the table is built only where the map has been observed: the per-cell value is
c_u + w with w = 0 on unknown cells, and w is non-zero only inside tiles that hold observed cells
(see ``ScoreTables``). Frontier contours are traced per connected group of such tiles.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from service.missions.flight import PlanResult, check_dynamics, flight_times

_TILE = 128  # tile side in cells for the sparse prefix sums and the contour crops
_TIE_RTOL = 1e-9  # scores this close (relative to the sums involved) count as ties

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


# -- exact window sums ------------------------------------------------------------------------


def _tile_grid(height: int, width: int, tile: int) -> tuple[int, int]:
    return -(-height // tile), -(-width // tile)


def _active_tiles(known: BoolArray, tile: int) -> BoolArray:
    """(nR, nC) mask of the tiles that contain at least one known cell."""
    height, width = known.shape
    n_rows, n_cols = _tile_grid(height, width, tile)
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
        active: BoolArray,
        tile: int = _TILE,
    ) -> None:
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

    @classmethod
    def build(
        cls,
        known: BoolArray,
        uncertainty: npt.NDArray[Any],
        train_count: npt.NDArray[Any],
        c_u: float,
    ) -> ScoreTables:
        """The tables of a whole map (one pass over its observed tiles)."""
        return cls(known, uncertainty, train_count, c_u, _active_tiles(known, _TILE))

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
            self.active[big_r] = _active_tiles(known[y0:y1], tile)[0]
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


def _scores(
    prefix: ScoreTables,
    shape: tuple[int, int],
    centers: IntArray,
    footprint_cells: int,
    c_u: float,
) -> FloatArray:
    height, width = shape
    # The camera's footprint at candidate (row, col): rows [row - F // 2, row - F // 2 + F), the
    # window footprint_window sees from the pose footprint_center_xy flies (README, Conventions).
    top = centers[:, 0] - footprint_cells // 2
    left = centers[:, 1] - footprint_cells // 2
    r0 = np.clip(top, 0, height)
    r1 = np.clip(top + footprint_cells, 0, height)
    c0 = np.clip(left, 0, width)
    c1 = np.clip(left + footprint_cells, 0, width)
    area = (r1 - r0) * (c1 - c0)
    # Eq. 2: sum over the footprint of c_u (unknown) or M_U / M_T (observed) = c_u * area + sum w.
    return c_u * area + prefix.box_sums(r0, r1, c0, c1)


def information_scores(
    unknown: BoolArray,
    uncertainty: npt.NDArray[np.floating[Any]],
    train_count: npt.NDArray[np.integer[Any]],
    centers: npt.NDArray[np.integer[Any]],
    footprint_cells: int,
    c_u: float,
) -> FloatArray:
    """Eq. 2 summed over the F x F footprint of each centre (F = ``footprint_cells``): rows
    [row - F // 2, row - F // 2 + F), the cells the camera sees from there (clipped at the border).

    Per cell: c_u if unknown, else M_U / M_T (M_U where M_T = 0). Exact float64 sums of
    float32 per-cell values; O(1) per centre after one pass over the observed tiles.
    """
    known = np.logical_not(unknown)
    pts = np.asarray(centers, np.int64).reshape(-1, 2)
    prefix = ScoreTables(known, uncertainty, train_count, c_u, _active_tiles(known, _TILE))
    return _scores(prefix, (known.shape[0], known.shape[1]), pts, footprint_cells, c_u)


# -- frontiers --------------------------------------------------------------------------------


def _frontier_points(known: BoolArray, active: BoolArray, step_px: int, tile: int) -> IntArray:
    """Every step_px-th point of every contour of ``known``, as sorted unique (row, col).

    Traces each 8-connected group of active tiles on its own crop: a known component lies inside
    one group, and the cells around a group are unknown, so the crop (zero-padded by OpenCV like
    the map border) yields the same contours as the whole map while skipping empty space.
    """
    if step_px < 1:
        raise ValueError(f"step_px must be >= 1, got {step_px}")
    height, width = known.shape
    n_groups, labels, stats, _ = cv2.connectedComponentsWithStats(
        active.view(np.uint8), connectivity=8
    )
    points: list[IntArray] = []
    for g in range(1, n_groups):
        tx, ty, tw, th = (int(v) for v in stats[g, :4])
        r0, c0 = ty * tile, tx * tile
        r1, c1 = min(height, (ty + th) * tile), min(width, (tx + tw) * tile)
        crop = known[r0:r1, c0:c1].view(np.uint8)
        group = labels[ty : ty + th, tx : tx + tw] == g
        if not group[active[ty : ty + th, tx : tx + tw]].all():
            # Another group's tiles fall inside this bounding box: blank them out.
            cell_mask = np.repeat(np.repeat(group, tile, axis=0), tile, axis=1)
            crop = crop * cell_mask[: r1 - r0, : c1 - c0]
        # RETR_LIST: hole borders are frontiers too. NONE: consecutive contour pixels, so
        # every step_px-th one is step_px steps along the frontier (first point always kept).
        contours, _ = cv2.findContours(crop, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        for contour in contours:
            xy = contour[::step_px, 0, :]
            points.append(np.stack([xy[:, 1] + r0, xy[:, 0] + c0], axis=1).astype(np.int64))
    if not points:
        return np.zeros((0, 2), np.int64)
    return np.unique(np.concatenate(points), axis=0)


def frontier_candidates(known: BoolArray, step_px: int) -> IntArray:
    """Points every step_px along each contour (outer and hole) of the observed area, (N, 2)."""
    known = np.asarray(known, np.bool_)
    return _frontier_points(known, _active_tiles(known, _TILE), step_px, _TILE)


# -- planners ---------------------------------------------------------------------------------


def _footprint_inside(
    rows: IntArray, cols: IntArray, height: int, width: int, footprint_cells: int
) -> BoolArray:
    # Footprint of side F centred on (row, col): rows [row - F // 2, row - F // 2 + F).
    half = footprint_cells // 2
    r0, c0 = rows - half, cols - half
    return np.asarray(
        (r0 >= 0) & (r0 + footprint_cells <= height) & (c0 >= 0) & (c0 + footprint_cells <= width),
        np.bool_,
    )


def plan_next_waypoint(
    *,
    known: BoolArray,
    uncertainty: npt.NDArray[np.floating[Any]],
    train_count: npt.NDArray[np.integer[Any]],
    current_rc: tuple[int, int],
    budget_left_s: float,
    resolution_m: float,
    footprint_cells: int,
    step_px: int = 100,
    c_u: float = 0.2,
    v_max: float = 2.0,
    a_max: float = 2.0,
    rng: np.random.Generator,
    tables: ScoreTables | None = None,
) -> PlanResult | None:
    """Frontier planner: the most informative reachable frontier pose, or None (mission ends).

    Candidates every step_px along the frontiers; dropped when their footprint leaves the area,
    when they equal the current cell or when the hop does not fit the remaining budget; scored
    by Eq. 2 over the F x F footprint the camera sees from there; ties broken uniformly (``rng``).
    ``tables``: the map's Eq. 2 tables for this ``c_u``, kept up to date by the caller
    (:meth:`ScoreTables.update`); built here when not given.
    """
    check_dynamics(v_max, a_max)
    known = np.asarray(known, np.bool_)
    height, width = known.shape
    if tables is not None and (tables.shape != known.shape or tables.c_u != c_u):
        raise ValueError(
            f"tables are for a {tables.shape} map with c_u={tables.c_u}, not {known.shape}, {c_u}"
        )
    active = _active_tiles(known, _TILE) if tables is None else tables.active
    cands = _frontier_points(known, active, step_px, tables.tile if tables else _TILE)
    rows, cols = cands[:, 0], cands[:, 1]
    keep = _footprint_inside(rows, cols, height, width, footprint_cells)
    keep &= (rows != current_rc[0]) | (cols != current_rc[1])
    dist_m = np.hypot(rows - current_rc[0], cols - current_rc[1]) * resolution_m
    eta = flight_times(dist_m, v_max, a_max)
    keep &= eta <= budget_left_s
    if not keep.any():
        return None
    cands, eta = cands[keep], eta[keep]

    prefix = tables or ScoreTables(known, uncertainty, train_count, c_u, active)
    scores = _scores(prefix, (height, width), cands, footprint_cells, c_u)
    best = float(scores.max())
    # Equal scores from different windows can differ by float rounding in the prefix sums.
    tol = _TIE_RTOL * max(1.0, abs(best), prefix.magnitude())
    ties = np.flatnonzero(scores >= best - tol)
    pick = int(ties[rng.integers(ties.size)])
    return PlanResult(
        row=int(cands[pick, 0]),
        col=int(cands[pick, 1]),
        score=float(scores[pick]),
        eta_s=float(eta[pick]),
    )
