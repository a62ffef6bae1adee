"""The vehicle's flight model (trapezoidal velocity profile) and a planned hop."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PlanResult:
    """Next waypoint (map cell), its information score and its flight time from the current pose."""

    row: int
    col: int
    score: float
    eta_s: float


def check_dynamics(v_max: float, a_max: float) -> None:
    if not (v_max > 0 and a_max > 0):
        raise ValueError(f"v_max and a_max must be positive, got {v_max}, {a_max}")


def flight_times(distance_m: npt.NDArray[Any], v_max: float, a_max: float) -> FloatArray:
    d = np.asarray(distance_m, np.float64)
    if np.any(d < 0):
        raise ValueError("distances must be non-negative")
    # Accelerating to v_max and braking from it together take v_max^2 / a_max metres.
    ramp = v_max * v_max / a_max
    trapezoid = d / v_max + v_max / a_max
    triangle = 2.0 * np.sqrt(d / a_max)
    return np.where(d >= ramp, trapezoid, triangle)


def flight_time(distance_m: float, v_max: float, a_max: float) -> float:
    """Seconds for a straight hop from rest to rest with a trapezoidal velocity profile.

    Triangular (peak speed below v_max) when the hop is shorter than v_max^2 / a_max.
    A 100 m hop at v_max = 2 m/s, a_max = 2 m/s^2 costs 100 / 2 + 2 / 2 = 51 s.
    """
    check_dynamics(v_max, a_max)
    return float(flight_times(np.asarray([distance_m]), v_max, a_max)[0])


def max_hop_distance(time_s: float, v_max: float, a_max: float) -> float:
    """Longest hop (metres) that flight_time allows within ``time_s`` (its inverse)."""
    check_dynamics(v_max, a_max)
    if time_s <= 0:
        return 0.0
    if time_s >= 2.0 * v_max / a_max:
        return v_max * (time_s - v_max / a_max)
    return a_max * time_s * time_s / 4.0
