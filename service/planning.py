"""Stable import path of two planner functions (``service.planning.flight_time`` and
``service.planning.information_scores``), kept for code written against it. The planners
live in :mod:`service.missions`: the flight-time model in ``flight_time``, the frontier
planner (Eq. 2) in ``frontier``, the coverage and random baselines in ``baselines``.
"""

from service.missions.flight_time import flight_time
from service.missions.frontier import information_scores

__all__ = ["flight_time", "information_scores"]
