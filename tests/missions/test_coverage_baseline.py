"""The coverage baseline varies per mission as the authors' does: lane spacing
``spacings[(index - 1) % 3]`` and orientation ``(index - 1) % 2`` by the mission's index in its
area (the reference's 0-based mission id), whatever the mission's seed; through the REST
service too."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from fastapi.testclient import TestClient
from hypothesis import given, settings
from hypothesis import strategies as st

from service.missions.baselines import coverage_pattern, coverage_waypoints, start_pose_rc
from service.profiles import PROFILES
from tests.support.api import TINY_ENV, TINY_MISSION, meta, png

Headers = dict[str, str]


@given(first=st.integers(1, 20))
def test_consecutive_missions_cycle_spacings_and_alternate_orientation(first: int) -> None:
    spacings = (30.0, 50.0, 70.0)
    plans = [coverage_pattern(first + i, spacings) for i in range(6)]
    assert sorted(p[0] for p in plans[:3]) == sorted(spacings)  # every spacing once in 3
    assert [p[0] for p in plans[:3]] == [p[0] for p in plans[3:]]  # then the cycle repeats
    assert all(plans[i][1] != plans[i + 1][1] for i in range(5))  # orientation alternates


def test_the_first_mission_flies_the_first_spacing_along_rows() -> None:
    # The reference's mission 0 (our index 1): step_sizes[0], lanes along x (rows).
    assert [coverage_pattern(i, (30.0, 50.0, 70.0)) for i in (1, 2, 3, 4)] == [
        (30.0, False),
        (50.0, True),
        (70.0, False),
        (30.0, True),
    ]


@settings(max_examples=40, deadline=None)
@given(
    h=st.integers(10, 120),
    w=st.integers(10, 120),
    fp=st.integers(1, 10),
    spacing=st.integers(1, 200),
    data=st.data(),
)
def test_lanes_along_columns_are_the_transposed_pattern(
    h: int, w: int, fp: int, spacing: int, data: st.DataObject
) -> None:
    fp = min(fp * 10, h, w)
    start = data.draw(st.tuples(st.integers(0, h - 1), st.integers(0, w - 1)))
    cols = coverage_waypoints(h, w, fp, spacing, start, along_columns=True)
    rows_t = coverage_waypoints(w, h, fp, spacing, (start[1], start[0]))
    assert cols == [(r, c) for c, r in rows_t]
    half = fp // 2
    covered = np.zeros((h, w), bool)
    for r, c in cols:  # inside, and covering everything when the spacing allows it
        assert r - half >= 0 and r - half + fp <= h and c - half >= 0 and c - half + fp <= w
        covered[r - half : r - half + fp, c - half : c - half + fp] = True
    assert covered.all() or spacing > fp
    steps = np.diff(np.asarray(cols), axis=0)
    if len({r for r, _ in cols}) > 1:  # the first hop runs along a column (rows change)
        assert steps[0, 1] == 0


def test_wider_lanes_than_the_footprint_leave_gaps_like_the_authors_70_m() -> None:
    path = coverage_waypoints(400, 400, 60, 70, start_pose_rc(400, 400, 60))
    covered = np.zeros((400, 400), bool)
    for r, c in path:
        covered[r - 30 : r + 30, c - 30 : c + 30] = True
    assert 0.5 < covered.mean() < 1.0


def _fly_coverage(client: TestClient, complete: Callable[..., Any], env_id: int,
                  operator: Headers, vehicle: Headers, hops: int,
                  seed: int = 5) -> list[tuple[float, float]]:
    body = {**TINY_MISSION, "planner": "coverage", "seed": seed}
    mission = client.post(f"/environments/{env_id}/missions", json=body, headers=operator).json()
    x0, y0 = mission["start_pose"]["x"], mission["start_pose"]["y"]
    poses = [(x0, y0)]
    seq = 0
    r = client.post(f"/missions/{mission['id']}/frames", headers=vehicle,
                    files={"image": ("f.png", png(seed=seq), "image/png")},
                    data={"meta": meta(seq, x=x0, y=y0)})
    assert r.status_code == 201, r.text
    for _ in range(hops):
        nxt = client.get(f"/missions/{mission['id']}/next-waypoint", headers=vehicle).json()
        if nxt["done"]:
            break
        seq += 1
        x, y = nxt["pose"]["x"], nxt["pose"]["y"]
        poses.append((x, y))
        r = client.post(f"/missions/{mission['id']}/frames", headers=vehicle,
                        files={"image": ("f.png", png(seed=seq), "image/png")},
                        data={"meta": meta(seq, x=x, y=y)})
        assert r.status_code == 201, r.text
    complete(mission["id"], vehicle)
    return poses


def test_the_service_flies_a_different_lawnmower_each_mission(
    client: TestClient, operator: Headers, vehicle: Headers, complete: Callable[..., Any]
) -> None:
    assert PROFILES["tiny"].coverage_lane_spacings_m is not None
    env_id = client.post("/environments", json=TINY_ENV, headers=operator).json()["id"]
    paths = [_fly_coverage(client, complete, env_id, operator, vehicle, hops=3) for _ in range(3)]
    assert all(len(p) >= 2 for p in paths)
    assert len({tuple(p) for p in paths}) == 3  # three missions, three different paths
    # Orientation alternates: the first hop of consecutive missions runs along different axes.
    axis = []
    for p in paths:
        (_, y1), (_, y2) = p[0], p[1]
        axis.append("x" if y1 == y2 else "y")
    assert axis[0] != axis[1] and axis[1] != axis[2]


def test_a_campaign_flies_each_spacing_and_alternates_by_mission_index(
    client: TestClient, operator: Headers, vehicle: Headers, complete: Callable[..., Any]
) -> None:
    # A campaign gives mission k the seed base + k: the pattern must follow the index alone.
    spacings = PROFILES["tiny"].coverage_lane_spacings_m
    assert spacings is not None and len(set(spacings)) == 3
    env_id = client.post("/environments", json=TINY_ENV, headers=operator).json()["id"]
    flown = []
    for k in range(4):
        (x0, y0), (x1, y1), *_ = _fly_coverage(client, complete, env_id, operator, vehicle,
                                               hops=2, seed=11 + k)
        along_x = y1 == y0  # lanes along rows: the first hop moves along x
        flown.append((round(abs(x1 - x0) + abs(y1 - y0), 6), along_x))
    assert flown == [
        (spacings[0], True),
        (spacings[1], False),
        (spacings[2], True),
        (spacings[0], False),
    ]
