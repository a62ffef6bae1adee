"""Baseline planners: the coverage lawnmower and the random planner (pure numpy)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from service.missions.flight_time import PlanResult, check_dynamics, flight_times, max_hop_distance

_MAX_ENUMERATE = 1 << 20  # random_waypoint enumerates reachable cells exactly below this

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def _centre_range(size: int, footprint_cells: int) -> tuple[int, int]:
    """Inclusive range of centre cells whose footprint fits into ``size`` cells."""
    if not 0 < footprint_cells <= size:
        raise ValueError(f"footprint of {footprint_cells} cells does not fit into {size}")
    half = footprint_cells // 2
    return half, size - footprint_cells + half


def start_pose_rc(height: int, width: int, footprint_cells: int) -> tuple[int, int]:
    """Centre of a footprint placed in the top-left corner (the paper starts near a corner)."""
    r, _ = _centre_range(height, footprint_cells)
    c, _ = _centre_range(width, footprint_cells)
    return r, c


def _lane_positions(size: int, footprint_cells: int, spacing: int) -> list[int]:
    lo, hi = _centre_range(size, footprint_cells)
    positions = list(range(lo, hi, spacing))
    return [*positions, hi]  # the last lane touches the far edge, so nothing is left out


# The authors' coverage baseline flies 30, 50 and 70 m lanes under a 60 m footprint: as fractions
# of the footprint side, the default where no spacings are configured.
PAPER_LANE_FRACTIONS = (0.5, 5 / 6, 7 / 6)


def coverage_pattern(mission_index: int, lane_spacings: Sequence[float]) -> tuple[float, bool]:
    """Lane spacing and orientation (True: lanes along columns) of mission ``mission_index``.

    As the authors' coverage baseline: with the 0-based mission id i = ``mission_index`` - 1,
    the spacing is ``lane_spacings[i % n]`` and the lanes run along columns when i is odd, so
    the baseline flies a different lawnmower each mission and every campaign the same ones.
    """
    if not lane_spacings or min(lane_spacings) <= 0:
        raise ValueError(f"need positive lane spacings, got {list(lane_spacings)}")
    if mission_index < 1:
        raise ValueError(f"mission indices start at 1, got {mission_index}")
    i = mission_index - 1
    return float(lane_spacings[i % len(lane_spacings)]), i % 2 == 1


def coverage_waypoints(
    height: int,
    width: int,
    footprint_cells: int,
    lane_spacing_cells: int,
    start_rc: tuple[int, int],
    *,
    along_columns: bool = False,
) -> list[tuple[int, int]]:
    """Lawnmower (boustrophedon) baseline: lanes along rows (or columns), ``lane_spacing_cells``
    apart.

    Waypoints are also ``lane_spacing_cells`` apart along each lane and the outermost lanes touch
    the area's edges, so with spacing <= footprint the footprints cover the whole area (wider
    spacings leave gaps, as the authors' 70 m lanes do). The pattern starts in the corner
    closest to ``start_rc``; every footprint is inside.
    """
    if lane_spacing_cells <= 0:
        raise ValueError(f"lane spacing must be positive, got {lane_spacing_cells}")
    if along_columns:
        transposed = coverage_waypoints(
            width, height, footprint_cells, lane_spacing_cells, (start_rc[1], start_rc[0])
        )
        return [(r, c) for c, r in transposed]
    lanes = _lane_positions(height, footprint_cells, lane_spacing_cells)
    along = _lane_positions(width, footprint_cells, lane_spacing_cells)
    if abs(start_rc[0] - lanes[-1]) < abs(start_rc[0] - lanes[0]):
        lanes.reverse()
    if abs(start_rc[1] - along[-1]) < abs(start_rc[1] - along[0]):
        along.reverse()
    path: list[tuple[int, int]] = []
    for i, r in enumerate(lanes):
        cols = along if i % 2 == 0 else along[::-1]
        path.extend((r, c) for c in cols)
    return path


def random_waypoint(
    height: int,
    width: int,
    footprint_cells: int,
    current_rc: tuple[int, int],
    budget_left_s: float,
    resolution_m: float,
    v_max: float,
    a_max: float,
    rng: np.random.Generator,
) -> PlanResult | None:
    """Random baseline: a uniformly random cell other than the current one whose footprint is
    inside and whose hop fits the budget; None when there is none. ``score`` is 0 (unscored).
    """
    check_dynamics(v_max, a_max)
    r_lo, r_hi = _centre_range(height, footprint_cells)
    c_lo, c_hi = _centre_range(width, footprint_cells)
    # Bounding box of the reachable disc (one cell of slack against rounding), inside the area.
    reach = max_hop_distance(budget_left_s, v_max, a_max) / resolution_m + 1.0
    cr, cc = current_rc
    r0, r1 = max(r_lo, math.floor(cr - reach)), min(r_hi, math.ceil(cr + reach))
    c0, c1 = max(c_lo, math.floor(cc - reach)), min(c_hi, math.ceil(cc + reach))
    if r0 > r1 or c0 > c1:
        return None

    def accept(rows: IntArray, cols: IntArray) -> tuple[BoolArray, FloatArray]:
        eta = flight_times(np.hypot(rows - cr, cols - cc) * resolution_m, v_max, a_max)
        ok = (eta <= budget_left_s) & ((rows != cr) | (cols != cc))
        return np.asarray(ok, np.bool_), eta

    n_box = (r1 - r0 + 1) * (c1 - c0 + 1)
    if n_box <= _MAX_ENUMERATE:
        # Small box: enumerate it, so tiny reachable sets are handled exactly.
        rr, cc_ = np.divmod(np.arange(n_box, dtype=np.int64), c1 - c0 + 1)
        rows, cols = rr + r0, cc_ + c0
        ok, eta = accept(rows, cols)
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return None
        pick = int(idx[rng.integers(idx.size)])
        return PlanResult(int(rows[pick]), int(cols[pick]), 0.0, float(eta[pick]))
    # Large box: the disc fills a good fraction of it, so rejection sampling ends quickly.
    for _ in range(64):
        rows = rng.integers(r0, r1 + 1, size=4096)
        cols = rng.integers(c0, c1 + 1, size=4096)
        ok, eta = accept(rows, cols)
        idx = np.flatnonzero(ok)
        if idx.size:
            i = int(idx[0])
            return PlanResult(int(rows[i]), int(cols[i]), 0.0, float(eta[i]))
    return None
