"""Training budgets are a name (the setting ``training_budget``: fast | full), never a
measurement: the same command trains the same budgets on any machine at any load, and each
job records what it trained with."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from service.core.settings import Settings, TrainingBudget
from service.perception import hardware
from service.profiles import PROFILES, budget_summary, settings_profile, with_budget


@pytest.fixture
def no_probe(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any measurement of the machine fails the test."""

    def refuse(*_args: object, **_kwargs: object) -> float:
        raise AssertionError("the budget was sized by a measurement of the machine")

    monkeypatch.setattr(hardware, "matmul_gflops", refuse)


@pytest.mark.usefixtures("no_probe")
def test_the_same_settings_give_the_same_budgets_without_measuring() -> None:
    quick = Settings(profile="quick")
    assert quick.training_budget is TrainingBudget.fast  # the demo's default
    first, second = settings_profile(quick), settings_profile(Settings(profile="quick"))
    assert first == second
    # Quick's fast budget is 3/8 of its pretraining steps, epochs and patience.
    preset = PROFILES["quick"]
    assert preset.fast_share == 0.375
    assert (first.pretrain_steps, first.max_epochs, first.patience) == (450, 9, 2)
    assert (preset.pretrain_steps, preset.max_epochs, preset.patience) == (1200, 25, 6)
    full = settings_profile(Settings(profile="quick", training_budget="full"))
    assert (full.pretrain_steps, full.max_epochs, full.patience) == (1200, 25, 6)


def test_profiles_with_one_budget_train_it_under_either_name() -> None:
    for name in ("tiny", "paper"):
        assert PROFILES[name].fast_share is None
        fast, full = (with_budget(PROFILES[name], b) for b in ("fast", "full"))
        assert fast == full == PROFILES[name]


def test_a_budget_name_is_checked() -> None:
    with pytest.raises(ValidationError, match="training_budget"):
        Settings(training_budget="quickest")


@given(
    share=st.floats(0.01, 1.0),
    steps=st.integers(1, 5000),
    epochs=st.integers(1, 200),
    patience=st.integers(1, 50),
)
def test_the_fast_budget_is_a_share_within_its_floors_and_resolves_once(
    share: float, steps: int, epochs: int, patience: int
) -> None:
    profile = PROFILES["quick"].model_copy(
        update={
            "fast_share": share,
            "pretrain_steps": steps,
            "max_epochs": epochs,
            "patience": patience,
        }
    )
    fast = with_budget(profile, "fast")
    # Never above the full budget, never below its floor (or the full budget, if lower).
    assert 1 <= min(steps, profile.pretrain_min_steps) <= fast.pretrain_steps <= steps
    assert min(epochs, max(1, profile.min_epochs)) <= fast.max_epochs <= epochs
    assert fast.patience <= patience
    assert fast.fast_share is None
    assert with_budget(fast, "fast") == fast == with_budget(fast, "full")  # applied once
    # The world, α, β and the method stay as they are.
    same = ("world_size_px", "camera_px", "alpha_per_400", "beta", "mc_samples", "missions")
    assert all(getattr(fast, k) == getattr(profile, k) for k in same)


def test_profile_show_prints_the_resolved_budget() -> None:
    shown = {}
    for budget in ("fast", "full"):
        done = subprocess.run(
            [sys.executable, "-m", "service.cli", "profile", "show", "--profile", "quick",
             "--budget", budget],
            capture_output=True, text=True, check=True,
        )
        shown[budget] = json.loads(done.stdout)
    assert shown["fast"]["training_budget"] == "fast"
    assert shown["fast"]["profile"]["pretrain_steps"] == 450
    assert shown["full"]["profile"]["pretrain_steps"] == 1200
    # What it prints is loadable as a profile file, and stays as it is under either budget.
    assert shown["fast"]["profile"]["fast_share"] is None


def test_the_summary_a_job_records() -> None:
    fast = with_budget(PROFILES["quick"], "fast")
    assert budget_summary(fast, "fast") == {
        "name": "fast",
        "pretrain_steps": 450,
        "max_epochs": 9,
        "patience": 2,
    }
