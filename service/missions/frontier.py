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

from service.maps.score_tables import TILE as _TILE
from service.maps.score_tables import ScoreTables, active_tiles
from service.missions.flight_time import PlanResult, check_dynamics, flight_times

_TIE_RTOL = 1e-9  # scores this close (relative to the sums involved) count as ties

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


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
    prefix = ScoreTables(known, uncertainty, train_count, c_u, active_tiles(known, _TILE))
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
    return _frontier_points(known, active_tiles(known, _TILE), step_px, _TILE)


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
    active = active_tiles(known, _TILE) if tables is None else tables.active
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
