"""Pretraining stops on the plateau of its val mIoU (every N steps, patience in validations,
never before a minimum step); the quick profile's budgets scale with the machine; the demo's
estimate of the time left."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mission_sim.eta import (
    STEPS_PER_EPOCH_PRIOR,
    STEPS_PER_MISSION_PRIOR,
    estimate_remaining_s,
    format_duration,
)
from service.learning.train import TrainConfig, fit
from tests.support.images import grid_image

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _fit_steps(
    tmp_path: Path,
    *,
    lr: float,
    min_steps: int,
    max_steps: int,
    patience: int = 2,
    progress_every: int | None = None,
) -> tuple[int, list[tuple[int, float | None]]]:
    rng = np.random.default_rng(1)
    images = [grid_image(rng, size=16, cell=8, labelled=0.5) for _ in range(8)]
    config = TrainConfig(
        width="tiny",
        num_classes=6,
        dropout_p=0.1,
        batch_size=2,  # 4 steps an epoch: validations every 5 steps cross epoch boundaries
        max_epochs=max_steps,
        max_steps=max_steps,
        val_every_steps=5,
        patience=patience,
        min_steps=min_steps,
        warmup_epochs=1,
        lr=lr,
        progress_every_steps=progress_every,
        accelerator="cpu",
        devices=1,
    )
    reported: list[tuple[int, float | None]] = []

    def progress(step: int, miou: float | None) -> None:
        reported.append((step, miou))

    result = fit(
        config=config,
        train=images,
        val=images[:2],
        init_checkpoint=None,
        out_dir=tmp_path / f"lr{lr}-min{min_steps}",
        progress=progress,
    )
    return result.steps_run, reported


def _plateau_step(reported: list[tuple[int, float | None]], min_steps: int, patience: int) -> int:
    """Where the rule says to stop: the first validation at or after ``min_steps`` that ends
    ``patience`` validations (from the minimum on) without a gain over the best so far."""
    best, wait = -np.inf, 0
    for step, miou in reported:
        if step < min_steps or miou is None:
            continue
        best, wait = (miou, 0) if miou > best else (best, wait + 1)
        if wait >= patience:
            return step
    return -1


def test_a_plateau_stops_the_fit_before_its_cap_but_never_before_the_minimum(
    tmp_path: Path,
) -> None:
    # A learning rate of ~0: only the batch-norm statistics move the val mIoU, and they settle,
    # so it plateaus within a few dozen steps of a 400-step cap.
    for min_steps in (40, 150):
        steps, reported = _fit_steps(tmp_path, lr=1e-12, min_steps=min_steps, max_steps=400)
        assert [s for s, _ in reported] == list(range(5, steps + 1, 5))  # by step, every 5
        assert min_steps + 2 * 5 <= steps < 400
        assert steps == _plateau_step(reported, min_steps, patience=2)


def test_without_a_plateau_the_cap_ends_the_fit(tmp_path: Path) -> None:
    # Patience longer than the cap allows: the step cap ends it, exactly.
    steps, reported = _fit_steps(
        tmp_path, lr=1e-12, min_steps=0, max_steps=30, patience=50, progress_every=2
    )
    assert steps == 30
    # Every 2 steps and at every validation (5 steps), each step once; no val mIoU before
    # the first validation, then the last one.
    assert [s for s, _ in reported] == sorted({*range(2, 31, 2), *range(5, 31, 5)})
    assert [m is None for s, m in reported if s < 5] == [True, True]
    assert all(m is not None for s, m in reported if s >= 5)


def test_the_estimate_runs_the_steps_left_at_the_rate_so_far_and_prices_missions() -> None:
    # 100 of 300 steps in 50 s: 0.5 s a step, 100 s of pretraining left; a mission at
    # 6 epochs is priced at the prior's steps before one is done.
    per_mission = 0.5 * (STEPS_PER_EPOCH_PRIOR * 6 + STEPS_PER_MISSION_PRIOR)
    left = estimate_remaining_s(
        missions_left=3, steps_done=100, max_steps=300, elapsed_s=50.0, retrain_epochs=6
    )
    assert left == pytest.approx(100.0 + 3 * per_mission)
    # Once missions are done, their mean replaces the prior.
    assert estimate_remaining_s(missions_left=2, mission_seconds=[60.0, 80.0]) == 140.0
    assert estimate_remaining_s(missions_left=0, mission_seconds=[60.0]) == 0.0
    # Nothing measured yet: no estimate.
    assert estimate_remaining_s(missions_left=3) is None
    assert estimate_remaining_s(missions_left=3, steps_done=0, max_steps=300) is None


@given(
    st.integers(1, 2000),
    st.integers(0, 2000),
    st.floats(0.01, 1e4),
    st.integers(0, 10),
    st.integers(1, 50),
)
def test_the_estimate_falls_as_steps_are_done(
    done: int, more: int, elapsed: float, missions: int, epochs: int
) -> None:
    cap = done + more + 1
    rate = elapsed / done
    now = estimate_remaining_s(
        missions_left=missions,
        steps_done=done,
        max_steps=cap,
        elapsed_s=elapsed,
        retrain_epochs=epochs,
    )
    later = estimate_remaining_s(
        missions_left=missions,
        steps_done=done + 1,
        max_steps=cap,
        elapsed_s=elapsed + rate,
        retrain_epochs=epochs,
    )
    assert now is not None and later is not None
    assert later <= now + 1e-6 * max(1.0, now)
    assert now >= (cap - done) * rate * (1 - 1e-9)


def test_durations_read_as_minutes_and_seconds() -> None:
    assert format_duration(None) == "unknown"
    assert format_duration(42.4) == "about 42 s"
    assert format_duration(125.0) == "about 2 min 05 s"
