"""Tests for service.missions.planning: flight model, Eq. 2 scores, frontiers, planners."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.maps.semantic_map import footprint_center_xy, footprint_window
from service.missions.baselines import coverage_waypoints, random_waypoint, start_pose_rc
from service.missions.flight_time import PlanResult, flight_time, max_hop_distance
from service.missions.frontier import frontier_candidates, information_scores, plan_next_waypoint

# -- flight time ------------------------------------------------------------------------------


def test_flight_time_reference_hop() -> None:
    assert flight_time(100.0, 2.0, 2.0) == pytest.approx(51.0)
    assert flight_time(0.0, 2.0, 2.0) == 0.0


def test_flight_time_triangular_when_v_max_is_not_reached() -> None:
    # v^2 / a = 2 m are needed to reach 2 m/s and brake again; 1 m peaks at sqrt(2) m/s.
    assert flight_time(1.0, 2.0, 2.0) == pytest.approx(2.0 * np.sqrt(1.0 / 2.0))
    assert flight_time(2.0, 2.0, 2.0) == pytest.approx(2.0)  # both profiles meet here
    with pytest.raises(ValueError):
        flight_time(-1.0, 2.0, 2.0)
    with pytest.raises(ValueError):
        flight_time(1.0, 0.0, 2.0)


@given(
    d1=st.floats(0, 1e4),
    d2=st.floats(0, 1e4),
    v=st.floats(0.1, 20),
    a=st.floats(0.1, 20),
)
def test_flight_time_is_monotone_and_inverted_by_max_hop_distance(
    d1: float, d2: float, v: float, a: float
) -> None:
    lo, hi = sorted((d1, d2))
    assert flight_time(lo, v, a) <= flight_time(hi, v, a)
    t = flight_time(hi, v, a)
    assert max_hop_distance(t, v, a) == pytest.approx(hi, rel=1e-9, abs=1e-9)


# -- information scores -----------------------------------------------------------------------


def brute_scores(
    unknown: np.ndarray,
    unc: np.ndarray,
    tc: np.ndarray,
    centers: np.ndarray,
    side: int,
    c_u: float,
) -> np.ndarray:
    h, w = unknown.shape
    value = np.where(unknown, c_u, unc / np.maximum(tc, 1))
    out = []
    for r, c in centers:
        r0, c0 = r - side // 2, c - side // 2  # the F x F footprint: [r - F // 2, r - F // 2 + F)
        rows = slice(min(max(r0, 0), h), max(min(r0 + side, h), 0))
        cols = slice(min(max(c0, 0), w), max(min(c0 + side, w), 0))
        out.append(value[rows, cols].sum())
    return np.asarray(out)


@st.composite
def small_maps(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # Up to 300 cells so that maps span several 128-cell tiles, with blobs and scattered cells.
    h = draw(st.integers(1, 300))
    w = draw(st.integers(1, 300))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    known = np.zeros((h, w), bool)
    for _ in range(int(rng.integers(0, 6))):
        r, c, s = rng.integers(0, h), rng.integers(0, w), rng.integers(1, 120)
        known[r : r + s, c : c + s] = True
    known |= rng.random((h, w)) < draw(st.sampled_from([0.0, 0.001, 0.3]))
    unc = rng.random((h, w)).astype(np.float32)
    tc = rng.integers(0, 4, (h, w))
    return known, unc, tc


@settings(max_examples=60, deadline=None)
@given(
    maps=small_maps(),
    side=st.integers(1, 320),
    c_u=st.floats(0, 2),
    seed=st.integers(0, 1000),
)
def test_information_scores_equal_brute_force(
    maps: tuple[np.ndarray, np.ndarray, np.ndarray], side: int, c_u: float, seed: int
) -> None:
    known, unc, tc = maps
    h, w = known.shape
    rng = np.random.default_rng(seed)
    centers = np.stack([rng.integers(-3, h + 3, 40), rng.integers(-3, w + 3, 40)], axis=1)
    got = information_scores(~known, unc, tc, centers, side, c_u)
    want = brute_scores(~known, unc, tc, centers, side, c_u)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-3)


def test_information_scores_by_hand() -> None:
    unknown = np.ones((5, 5), bool)
    unknown[1:3, 1:3] = False
    unc = np.zeros((5, 5), np.float32)
    unc[1:3, 1:3] = [[0.4, 0.6], [0.8, 1.0]]
    tc = np.zeros((5, 5), np.uint16)
    tc[1, 1] = 2  # M_U / M_T = 0.2; the others have M_T = 0 -> M_U
    got = information_scores(unknown, unc, tc, np.array([[1, 1], [0, 0], [4, 4]]), 3, 0.5)
    # (1,1): 3x3 window, 5 unknown cells, observed 0.2 + 0.6 + 0.8 + 1.0.
    # (0,0): clipped 2x2 window: 3 unknown + 0.2; (4,4): 2x2 unknown.
    np.testing.assert_allclose(got, [5 * 0.5 + 2.6, 3 * 0.5 + 0.2, 4 * 0.5], rtol=1e-6)
    # An even side F = 2 covers rows [r - 1, r + 1): at (2, 2) the four observed cells.
    even = information_scores(unknown, unc, tc, np.array([[2, 2], [1, 1]]), 2, 0.5)
    np.testing.assert_allclose(even, [2.6, 3 * 0.5 + 0.2], rtol=1e-6)


# -- frontiers --------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(maps=small_maps(), step=st.integers(1, 60))
def test_frontiers_equal_whole_map_contours(
    maps: tuple[np.ndarray, np.ndarray, np.ndarray], step: int
) -> None:
    known = maps[0]
    got = frontier_candidates(known, step)
    contours, _ = cv2.findContours(known.view(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    pts = [c[::step, 0, ::-1] for c in contours]
    want = np.unique(np.concatenate(pts), axis=0) if pts else np.zeros((0, 2), np.int64)
    assert np.array_equal(got, want)
    assert all(known[r, c] for r, c in got)  # frontier points are observed boundary cells


def test_frontiers_include_holes_and_every_contour() -> None:
    known = np.zeros((60, 60), bool)
    known[10:50, 10:50] = True
    known[25:35, 25:35] = False  # a hole
    known[55, 55] = True  # a single cell still yields a point
    pts = {tuple(p) for p in frontier_candidates(known, 1000)}
    assert len(pts) == 3 and (55, 55) in pts
    dense = frontier_candidates(known, 1)
    hole_border = (dense[:, 0] >= 24) & (dense[:, 0] <= 35) & (dense[:, 1] >= 24)
    assert hole_border.any()
    assert frontier_candidates(np.zeros((5, 5), bool), 3).shape == (0, 2)


# -- frontier planner -------------------------------------------------------------------------


def plan(known: np.ndarray, unc: np.ndarray, tc: np.ndarray, **kw: object) -> PlanResult | None:
    args: dict[str, object] = {
        "known": known,
        "uncertainty": unc,
        "train_count": tc,
        "current_rc": (10, 10),
        "budget_left_s": 1e6,
        "resolution_m": 1.0,
        "footprint_cells": 20,
        "step_px": 5,
        "rng": np.random.default_rng(0),
    }
    args.update(kw)
    return plan_next_waypoint(**args)  # type: ignore[arg-type]


def test_planner_picks_the_most_uncertain_frontier() -> None:
    known = np.zeros((100, 100), bool)
    known[20:80, 20:80] = True
    unc = np.zeros((100, 100), np.float32)
    unc[60:80, 60:80] = 1.0  # the lower right corner is uncertain
    tc = np.zeros((100, 100), np.uint16)
    res = plan(known, unc, tc, current_rc=(50, 50))
    assert res is not None
    assert res.row >= 60 and res.col >= 60
    cands = frontier_candidates(known, 5)
    scores = information_scores(~known, unc, tc, cands, 20, 0.2)
    assert res.score == pytest.approx(scores.max())
    assert res.eta_s == pytest.approx(flight_time(np.hypot(res.row - 50, res.col - 50), 2, 2))
    # Labelled data (M_T) discounts that corner: another frontier wins.
    tc[60:80, 60:80] = 100
    res2 = plan(known, unc, tc, current_rc=(50, 50))
    assert res2 is not None and not (res2.row >= 60 and res2.col >= 60)


def test_planner_respects_budget_and_ends_the_mission() -> None:
    known = np.zeros((100, 100), bool)
    known[40:60, 40:60] = True
    unc = np.ones((100, 100), np.float32)
    tc = np.zeros((100, 100), np.uint16)
    assert plan(known, unc, tc, current_rc=(50, 50), budget_left_s=0.5) is None
    res = plan(known, unc, tc, current_rc=(50, 50), budget_left_s=12.0)
    assert res is not None and res.eta_s <= 12.0
    # Footprints must fit: a map barely larger than the footprint leaves few candidates.
    tiny = np.ones((20, 20), bool)
    assert plan(tiny, unc[:20, :20], tc[:20, :20], current_rc=(10, 10)) is None


def test_planner_ties_are_random_but_seeded() -> None:
    # A symmetric map: the four side midpoints score the same (an odd footprint is centred on
    # its cell; an even one reaches one cell further up and left).
    known = np.zeros((101, 101), bool)
    known[30:71, 30:71] = True
    unc = np.zeros((101, 101), np.float32)
    tc = np.zeros((101, 101), np.uint16)
    picks = set()
    for seed in range(30):
        kw = {"current_rc": (50, 50), "step_px": 1, "footprint_cells": 21}
        r1 = plan(known, unc, tc, rng=np.random.default_rng(seed), **kw)
        r2 = plan(known, unc, tc, rng=np.random.default_rng(seed), **kw)
        assert r1 == r2
        assert r1 is not None
        picks.add((r1.row, r1.col))
    assert len(picks) > 1  # several optimal candidates get picked over the seeds


@settings(max_examples=40, deadline=None)
@given(
    maps=small_maps(),
    footprint=st.integers(1, 80),
    budget=st.floats(0, 200),
    res=st.sampled_from([0.15, 1.0, 3.0]),
    cur=st.tuples(st.integers(0, 299), st.integers(0, 299)),
    seed=st.integers(0, 100),
)
def test_planner_is_feasible_and_optimal(
    maps: tuple[np.ndarray, np.ndarray, np.ndarray],
    footprint: int,
    budget: float,
    res: float,
    cur: tuple[int, int],
    seed: int,
) -> None:
    known, unc, tc = maps
    h, w = known.shape
    cur = (cur[0] % h, cur[1] % w)
    out = plan(
        known,
        unc,
        tc,
        current_rc=cur,
        budget_left_s=budget,
        resolution_m=res,
        footprint_cells=footprint,
        step_px=7,
        rng=np.random.default_rng(seed),
    )
    # Brute-force the same selection.
    cands = frontier_candidates(known, 7)
    half = footprint // 2
    r0, c0 = cands[:, 0] - half, cands[:, 1] - half
    inside = (r0 >= 0) & (c0 >= 0) & (r0 + footprint <= h) & (c0 + footprint <= w)
    moved = (cands[:, 0] != cur[0]) | (cands[:, 1] != cur[1])
    eta = np.array([flight_time(float(np.hypot(*(p - cur))) * res, 2, 2) for p in cands])
    ok = inside & moved & (eta <= budget) if len(cands) else np.zeros(0, bool)
    if not ok.any():
        assert out is None
        return
    assert out is not None
    assert out.eta_s <= budget and (out.row, out.col) != cur
    assert out.row - half >= 0 and out.row - half + footprint <= h
    assert out.col - half >= 0 and out.col - half + footprint <= w
    best = brute_scores(~known, unc, tc, cands[ok], footprint, 0.2).max()
    assert out.score == pytest.approx(best, rel=1e-5, abs=1e-3)


# -- baselines --------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    h=st.integers(10, 200),
    w=st.integers(10, 200),
    fp=st.integers(1, 10),
    data=st.data(),
)
def test_coverage_covers_the_area_and_stays_inside(
    h: int, w: int, fp: int, data: st.DataObject
) -> None:
    fp = min(fp * 10, h, w)
    spacing = data.draw(st.integers(1, fp))
    start = data.draw(st.tuples(st.integers(0, h - 1), st.integers(0, w - 1)))
    path = coverage_waypoints(h, w, fp, spacing, start)
    covered = np.zeros((h, w), bool)
    half = fp // 2
    for r, c in path:
        assert r - half >= 0 and r - half + fp <= h and c - half >= 0 and c - half + fp <= w
        covered[r - half : r - half + fp, c - half : c - half + fp] = True
    assert covered.all()
    # Boustrophedon: consecutive waypoints move along one axis only.
    steps = np.diff(np.asarray(path), axis=0)
    assert np.all((steps[:, 0] == 0) | (steps[:, 1] == 0))
    assert len(set(path)) == len(path)


def test_coverage_starts_in_the_nearest_corner() -> None:
    path = coverage_waypoints(100, 100, 20, 20, start_rc=start_pose_rc(100, 100, 20))
    assert path[0] == (10, 10)
    path = coverage_waypoints(100, 100, 20, 20, start_rc=(95, 95))
    assert path[0] == (90, 90)
    with pytest.raises(ValueError):
        coverage_waypoints(100, 100, 20, 0, start_rc=(0, 0))


def test_start_pose_is_the_top_left_footprint_centre() -> None:
    assert start_pose_rc(6000, 6000, 400) == (200, 200)
    assert start_pose_rc(50, 60, 11) == (5, 5)


@settings(max_examples=40, deadline=None)
@given(
    h=st.integers(1, 300),
    w=st.integers(1, 300),
    fp=st.integers(1, 5),
    budget=st.floats(0, 20),
    seed=st.integers(0, 1000),
    data=st.data(),
)
def test_random_waypoint_is_reachable_and_inside(
    h: int, w: int, fp: int, budget: float, seed: int, data: st.DataObject
) -> None:
    fp = min(fp, h, w)
    cur = (data.draw(st.integers(0, h - 1)), data.draw(st.integers(0, w - 1)))
    res = random_waypoint(h, w, fp, cur, budget, 0.5, 2.0, 2.0, np.random.default_rng(seed))
    half = fp // 2
    rows, cols = np.mgrid[half : h - fp + half + 1, half : w - fp + half + 1]
    dist = np.hypot(rows - cur[0], cols - cur[1]) * 0.5
    # v = a = 2: trapezoid from v^2 / a = 2 m on (closed form, independent of the module).
    eta = np.where(dist >= 2.0, dist / 2.0 + 1.0, 2.0 * np.sqrt(dist / 2.0))
    feasible = (eta <= budget) & ((rows != cur[0]) | (cols != cur[1]))
    if res is None:
        assert not feasible.any()
        return
    assert feasible[res.row - half, res.col - half]
    hop = float(np.hypot(res.row - cur[0], res.col - cur[1])) * 0.5
    assert res.eta_s == pytest.approx(flight_time(hop, 2.0, 2.0))


def test_random_waypoint_on_a_large_area_samples_by_rejection() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        res = random_waypoint(6000, 6000, 400, (200, 200), 1800.0, 0.15, 2.0, 2.0, rng)
        assert res is not None and res.eta_s <= 1800.0
        assert 200 <= res.row <= 5800 and 200 <= res.col <= 5800


def test_random_waypoint_is_uniform_and_seeded() -> None:
    pick = [
        random_waypoint(3, 3, 1, (1, 1), 100.0, 1.0, 2.0, 2.0, np.random.default_rng(s))
        for s in range(400)
    ]
    cells = {(p.row, p.col) for p in pick if p is not None}
    assert len(cells) == 8 and (1, 1) not in cells
    again = random_waypoint(3, 3, 1, (1, 1), 100.0, 1.0, 2.0, 2.0, np.random.default_rng(7))
    assert again == pick[7]


def test_planner_reachability_is_in_metres() -> None:
    # Reachability uses the hop length in metres: 1 cell at 0.15 m takes 2 sqrt(0.075) s.
    known = np.zeros((50, 50), bool)
    known[20:30, 20:30] = True
    unc = np.ones((50, 50), np.float32)
    tc = np.zeros((50, 50), np.int64)
    res = plan(
        known,
        unc,
        tc,
        current_rc=(25, 25),
        resolution_m=0.15,
        footprint_cells=10,
        step_px=1,
        budget_left_s=flight_time(0.15 * 5, 2, 2),
    )
    assert res is not None
    assert np.hypot(res.row - 25, res.col - 25) <= 5 + 1e-9


# -- Eq. 2 over exactly the camera's footprint (issue 10, defect 3) ---------------------------


def camera_window_sum(
    value: np.ndarray, row: int, col: int, side: int, res: float, half_fov_deg: float
) -> float:
    """Brute force: the pose the service flies for candidate (row, col) (footprint_center_xy),
    then the window that pose's camera sees (footprint_window), summed cell by cell."""
    z = side * res / (2 * np.tan(np.radians(half_fov_deg)))
    x, y = footprint_center_xy(row, col, side, res)
    win = footprint_window(x, y, z, half_fov_deg, res)
    assert (win.rows, win.cols) == (side, side)
    total = 0.0
    for r in range(win.row0, win.row0 + win.rows):
        for c in range(win.col0, win.col0 + win.cols):
            total += float(value[r, c])
    return total


@settings(max_examples=50, deadline=None)
@given(
    h=st.integers(8, 60),
    w=st.integers(8, 60),
    side=st.integers(1, 16),
    res=st.sampled_from([0.15, 0.5, 1.0]),
    seed=st.integers(0, 2**32 - 1),
)
def test_chosen_candidate_scores_exactly_the_camera_footprint(
    h: int, w: int, side: int, res: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    side = min(side, h, w)
    known = np.zeros((h, w), bool)
    for _ in range(3):
        r, c, s = rng.integers(0, h), rng.integers(0, w), rng.integers(2, 20)
        known[r : r + s, c : c + s] = True
    unc = rng.random((h, w)).astype(np.float32)
    tc = rng.integers(0, 3, (h, w))
    cur = (int(rng.integers(0, h)), int(rng.integers(0, w)))
    out = plan(
        known,
        unc,
        tc,
        current_rc=cur,
        footprint_cells=side,
        step_px=3,
        resolution_m=res,
        rng=np.random.default_rng(seed),
    )
    value = np.where(known, unc / np.maximum(tc, 1), 0.2)
    cands = frontier_candidates(known, 3)
    half = side // 2
    inside = (
        (cands[:, 0] - half >= 0)
        & (cands[:, 1] - half >= 0)
        & (cands[:, 0] - half + side <= h)
        & (cands[:, 1] - half + side <= w)
        & ((cands[:, 0] != cur[0]) | (cands[:, 1] != cur[1]))
    )
    if not inside.any():
        assert out is None
        return
    assert out is not None
    brute = np.array([camera_window_sum(value, r, c, side, res, 45.0) for r, c in cands[inside]])
    assert out.score == pytest.approx(
        camera_window_sum(value, out.row, out.col, side, res, 45.0), rel=1e-5, abs=1e-4
    )
    best = brute.max()
    assert out.score == pytest.approx(best, rel=1e-5, abs=1e-4)
    tied = {tuple(p) for p in cands[inside][brute >= best - 1e-4 * max(1.0, best)]}
    assert (out.row, out.col) in tied
    # information_scores takes the footprint side and scores the same windows.
    got = information_scores(~known, unc, tc, cands[inside], side, 0.2)
    np.testing.assert_allclose(got, brute, rtol=1e-5, atol=1e-4)


@settings(max_examples=40, deadline=None)
@given(maps=small_maps(), seed=st.integers(0, 2**32 - 1), side=st.integers(1, 60))
def test_score_tables_updated_in_place_equal_a_fresh_build(
    maps: tuple[np.ndarray, np.ndarray, np.ndarray], seed: int, side: int
) -> None:
    from service.maps.score_tables import ScoreTables

    known, unc, tc = (a.copy() for a in maps)
    h, w = known.shape
    rng = np.random.default_rng(seed)
    tables = ScoreTables(known, unc, tc, 0.2)
    for _ in range(int(rng.integers(1, 4))):
        # A frame lands: its window becomes observed with new values (as SemanticMap.fuse does).
        r0, c0 = int(rng.integers(-10, h)), int(rng.integers(-10, w))
        r1, c1 = r0 + int(rng.integers(1, 150)), c0 + int(rng.integers(1, 150))
        rows, cols = slice(max(r0, 0), max(r1, 0)), slice(max(c0, 0), max(c1, 0))
        known[rows, cols] = True
        unc[rows, cols] = rng.random(unc[rows, cols].shape)
        tc[rows, cols] += 1
        tables.update(known, unc, tc, set(tables.tile_rows(r0, r1)))
    fresh = ScoreTables(known, unc, tc, 0.2)
    np.testing.assert_array_equal(tables.active, fresh.active)
    centers = np.stack([rng.integers(0, h, 50), rng.integers(0, w, 50)], axis=1)
    box = [centers[:, 0] - side // 2, centers[:, 0] - side // 2 + side]
    r = [np.clip(b, 0, h) for b in box]
    c = [np.clip(centers[:, 1] - side // 2, 0, w), np.clip(centers[:, 1] - side // 2 + side, 0, w)]
    np.testing.assert_array_equal(
        tables.box_sums(r[0], r[1], c[0], c[1]), fresh.box_sums(r[0], r[1], c[0], c[1])
    )
    want = brute_scores(~known, unc, tc, centers, side, 0.2)
    got = plan_next_waypoint(
        known=known, uncertainty=unc, train_count=tc, current_rc=(0, 0), budget_left_s=1e9,
        resolution_m=1.0, footprint_cells=side, step_px=5, rng=np.random.default_rng(0),
        tables=tables,
    )
    alone = plan_next_waypoint(
        known=known, uncertainty=unc, train_count=tc, current_rc=(0, 0), budget_left_s=1e9,
        resolution_m=1.0, footprint_cells=side, step_px=5, rng=np.random.default_rng(0),
    )
    assert got == alone
    np.testing.assert_allclose(
        tables.box_sums(r[0], r[1], c[0], c[1]) + 0.2 * (r[1] - r[0]) * (c[1] - c[0]),
        want, rtol=1e-5, atol=1e-3,
    )
