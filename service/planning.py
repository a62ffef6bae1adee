"""Stable import path of the planners (``service.planning.flight_time`` and friends).

The code lives in :mod:`service.missions`: the flight model in ``flight``, the frontier
planner (Eq. 2) in ``frontier``, the coverage and random baselines in ``baselines``.
"""

from service.missions.baselines import coverage_waypoints, random_waypoint, start_pose_rc
from service.missions.flight_time import PlanResult, flight_time, max_hop_distance
from service.missions.frontier import frontier_candidates, information_scores, plan_next_waypoint

__all__ = [
    "PlanResult",
    "coverage_waypoints",
    "flight_time",
    "frontier_candidates",
    "information_scores",
    "max_hop_distance",
    "plan_next_waypoint",
    "random_waypoint",
    "start_pose_rc",
]
