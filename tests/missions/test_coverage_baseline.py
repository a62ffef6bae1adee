"""The coverage baseline varies per mission (issue 10, 1.4): lane spacing cycles over the
profile's spacings, the orientation alternates, seeded; through the REST service too."""

from __future__ import annotations

import numpy as np
from fastapi.testclient import TestClient
from hypothesis import given, settings
from hypothesis import strategies as st

from service.missions.baselines import coverage_pattern, coverage_waypoints, start_pose_rc
from service.profiles import PROFILES
from tests.helpers import TINY_ENV, TINY_MISSION, meta, png

Headers = dict[str, str]


@given(seed=st.integers(0, 2**31), first=st.integers(1, 20))
def test_consecutive_missions_cycle_spacings_and_alternate_orientation(
    seed: int, first: int
) -> None:
    spacings = (30.0, 50.0, 70.0)
    plans = [coverage_pattern(first + i, seed, spacings) for i in range(6)]
    assert sorted(p[0] for p in plans[:3]) == sorted(spacings)  # every spacing once in 3
    assert [p[0] for p in plans[:3]] == [p[0] for p in plans[3:]]  # then the cycle repeats
    assert all(plans[i][1] != plans[i + 1][1] for i in range(5))  # orientation alternates
    assert plans == [coverage_pattern(first + i, seed, spacings) for i in range(6)]  # seeded


def test_the_seed_picks_where_the_cycles_start() -> None:
    firsts = {coverage_pattern(1, seed, (30.0, 50.0, 70.0)) for seed in range(40)}
    assert len(firsts) == 6  # every spacing and both orientations start some campaign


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


def _fly_coverage(client: TestClient, env_id: int, operator: Headers, vehicle: Headers,
                  hops: int) -> list[tuple[float, float]]:
    body = {**TINY_MISSION, "planner": "coverage", "seed": 5}
    mission = client.post(f"/environments/{env_id}/missions", json=body, headers=operator).json()
    x0, y0 = mission["start_pose"]["x"], mission["start_pose"]["y"]
    seq = 0
    r = client.post(f"/missions/{mission['id']}/frames", headers=vehicle,
                    files={"image": ("f.png", png(seed=seq), "image/png")},
                    data={"meta": meta(seq, x=x0, y=y0)})
    assert r.status_code == 201, r.text
    poses = []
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
    assert client.post(f"/missions/{mission['id']}/complete", headers=vehicle).status_code == 200
    return poses


def test_the_service_flies_a_different_lawnmower_each_mission(
    client: TestClient, operator: Headers, vehicle: Headers
) -> None:
    assert PROFILES["tiny"].coverage_lane_spacings_m is not None
    env_id = client.post("/environments", json=TINY_ENV, headers=operator).json()["id"]
    paths = [_fly_coverage(client, env_id, operator, vehicle, hops=3) for _ in range(3)]
    assert all(len(p) >= 2 for p in paths)
    assert len({tuple(p) for p in paths}) == 3  # three missions, three different paths
    # Orientation alternates: the first hop of consecutive missions runs along different axes.
    axis = []
    for p in paths:
        (_, y1), (_, y2) = p[0], p[1]
        axis.append("x" if y1 == y2 else "y")
    assert axis[0] != axis[1] and axis[1] != axis[2]
