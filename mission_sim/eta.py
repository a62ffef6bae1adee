"""How long a demo still takes: the pretraining steps left at their rate, and the missions
left at the mean of those done (or a prior in pretraining steps before any is done)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence

from rich.console import Console

from mission_sim.campaign import CampaignRow

# Before any mission has finished, one mission (flight, fusion, re-training, evaluation) is
# priced in pretraining steps: 6 per re-training epoch plus 25, fitted to two demo runs (25
# epochs: a mission took about 180 pretraining steps' time; 6 epochs: about 60). Measured
# missions replace it.
STEPS_PER_EPOCH_PRIOR = 6.0
STEPS_PER_MISSION_PRIOR = 25.0


def estimate_remaining_s(
    *,
    missions_left: int,
    mission_seconds: Sequence[float] = (),
    steps_done: int = 0,
    max_steps: int = 0,
    elapsed_s: float = 0.0,
    retrain_epochs: int = 0,
) -> float | None:
    """Seconds the demo still needs: the pretraining steps left at the rate so far (an upper
    bound: the plateau may stop it sooner) plus the missions left, each priced at the mean of
    the missions done, or before any is done at the prior in pretraining steps. None while
    neither a step rate nor a finished mission is known."""
    per_step = elapsed_s / steps_done if steps_done > 0 and elapsed_s > 0 else None
    per_mission: float
    if mission_seconds:
        per_mission = statistics.fmean(mission_seconds)
    elif per_step is not None:
        per_mission = per_step * (STEPS_PER_EPOCH_PRIOR * retrain_epochs + STEPS_PER_MISSION_PRIOR)
    else:
        return None if missions_left > 0 else 0.0
    pretraining = 0.0
    if max_steps > steps_done:
        if per_step is None:
            return None
        pretraining = (max_steps - steps_done) * per_step
    return pretraining + max(0, missions_left) * per_mission


def format_duration(seconds: float | None) -> str:
    """``about 4 min 10 s`` (``unknown`` for None)."""
    if seconds is None:
        return "unknown"
    total = max(0, round(seconds))
    minutes, secs = divmod(total, 60)
    return f"about {minutes} min {secs:02d} s" if minutes else f"about {secs} s"


class MissionClock:
    """Times the missions as the campaign reports them and estimates the time left."""

    def __init__(self, missions: int, console: Console) -> None:
        self.missions = missions
        self.console = console
        self.last = time.monotonic()
        self.seconds: list[float] = []

    def __call__(self, rows: Sequence[CampaignRow]) -> str:
        now = time.monotonic()
        self.seconds.append(now - self.last)
        self.last = now
        left = estimate_remaining_s(
            missions_left=self.missions - len(rows), mission_seconds=self.seconds
        )
        return f"mission {len(rows)} took {self.seconds[-1]:.0f} s; {format_duration(left)} left"
