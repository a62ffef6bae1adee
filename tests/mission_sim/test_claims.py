"""A study's claims judged by its pre-registered rule: paired by world, a Student-t interval
over worlds, holds / does not hold / not shown."""

from __future__ import annotations

from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from mission_sim.study.claims import claims_markdown, judge, matches, t_quantile_975

OURS = {"human_strategy": "impurity_random", "alpha_per_400": 100}
RANDOM = {"human_strategy": "random", "alpha_per_400": 100}


def _rows(ours: dict[int, list[float]], random: dict[int, list[float]], mission: int = 10):
    """runs.csv-shaped rows: per world seed, one run per repeat, mIoU in % at ``mission``
    (and a misleading mission 3 beside it)."""
    rows: list[dict[str, Any]] = []
    for side, by_world in ((OURS, ours), (RANDOM, random)):
        for world, values in by_world.items():
            for repeat, value in enumerate(values):
                for m, miou in ((3, 0.0), (mission, value / 100)):
                    rows.append(
                        {**side, "pseudo_strategy": "none", "world_seed": world,
                         "repeat": repeat, "mission": m, "miou": miou}
                    )  # fmt: skip
    return rows


def test_t_quantiles_match_the_tables() -> None:
    assert t_quantile_975(1) == 12.706 and t_quantile_975(2) == 4.303
    assert t_quantile_975(30) == 2.042
    assert t_quantile_975(60) == pytest.approx(2.000, abs=1e-3)
    assert t_quantile_975(120) == pytest.approx(1.980, abs=1e-3)
    assert t_quantile_975(100_000) == pytest.approx(1.960, abs=1e-3)
    with pytest.raises(ValueError, match="0"):
        t_quantile_975(0)


def test_a_gain_on_every_world_with_an_interval_above_zero_holds() -> None:
    rows = _rows({21: [40.0], 22: [44.0], 23: [39.0]}, {21: [35.0], 22: [38.5], 23: [35.0]})
    j = judge("ours beats random", OURS, RANDOM, rows, mission=10, min_gain=2.0)
    assert [w for w, _a, _b in j.worlds] == [21, 22, 23]
    assert j.differences == pytest.approx([5.0, 5.5, 4.0])
    assert j.mean == pytest.approx(14.5 / 3)
    low, high = j.interval or (0.0, 0.0)
    half = 4.303 * 0.7637626 / 3**0.5  # t_{0.975,2} * sd / sqrt(n)
    assert (low, high) == pytest.approx((14.5 / 3 - half, 14.5 / 3 + half), abs=1e-4)
    assert j.verdict == "holds"


def test_an_interval_below_the_claimed_gain_does_not_hold() -> None:
    # random pixels as good as ours, tightly: a gain of 2 points is excluded
    rows = _rows({21: [40.0], 22: [44.2], 23: [39.1]}, {21: [40.1], 22: [44.0], 23: [39.2]})
    j = judge("ours beats random", OURS, RANDOM, rows, mission=10, min_gain=2.0)
    assert j.verdict == "does not hold"
    assert "below the claimed 2 points" in j.why


def test_a_mixed_or_wide_result_is_not_shown() -> None:
    rows = _rows({21: [45.0], 22: [38.0], 23: [44.0]}, {21: [40.0], 22: [40.0], 23: [40.0]})
    j = judge("ours beats random", OURS, RANDOM, rows, mission=10, min_gain=2.0)
    assert j.verdict == "not shown"
    assert "better on 2 of 3 worlds" in j.why


def test_one_world_is_not_enough_and_unpaired_worlds_are_left_out() -> None:
    rows = _rows({21: [45.0], 22: [50.0]}, {21: [40.0], 23: [30.0]})
    j = judge("ours beats random", OURS, RANDOM, rows, mission=10, min_gain=2.0)
    assert [w for w, _a, _b in j.worlds] == [21]
    assert j.interval is None and j.verdict == "not shown"
    assert "flown on 1 world by both" in j.why
    nothing = judge("none yet", OURS, RANDOM, rows[:1], mission=10, min_gain=2.0)
    assert nothing.worlds == () and nothing.mean is None and nothing.verdict == "not shown"
    # A claim whose sides have not both flown says so, not "flown on 0 worlds".
    assert nothing.why == "not flown yet: no world has finished runs of both sides"
    line = claims_markdown([nothing]).splitlines()[-1]
    assert line.count("not flown yet") == 2 and "0 world" not in line


def test_repeats_are_averaged_within_a_world_before_pairing() -> None:
    rows = _rows({21: [40.0, 44.0], 22: [41.0]}, {21: [40.0], 22: [39.0, 39.0]})
    j = judge("c", OURS, RANDOM, rows, mission=10, min_gain=1.0)
    assert j.differences == pytest.approx([2.0, 2.0])
    assert j.interval == pytest.approx((2.0, 2.0))  # no spread over worlds
    assert j.verdict == "holds"


def test_the_claim_is_judged_at_its_mission() -> None:
    rows = _rows({21: [45.0], 22: [46.0], 23: [45.5]}, {21: [40.0], 22: [40.0], 23: [40.0]}, 6)
    assert judge("c", OURS, RANDOM, rows, mission=6, min_gain=1.0).verdict == "holds"
    at_three = judge("c", OURS, RANDOM, rows, mission=3, min_gain=1.0)
    assert at_three.differences == [0.0] * 3 and at_three.verdict == "does not hold"


def test_a_side_matches_its_axes_whatever_their_types() -> None:
    row = {"human_strategy": "random", "alpha_per_400": "100", "planner": "frontier"}
    assert matches({"human_strategy": "random", "alpha_per_400": 100}, row)
    assert not matches({"human_strategy": "random", "alpha_per_400": 1000}, row)
    assert not matches({"beta": 0.05}, row)  # an axis the row lacks


worlds = st.dictionaries(
    st.integers(1, 50),
    st.tuples(st.floats(0, 100), st.floats(0, 100)),
    min_size=2,
    max_size=6,
)


@given(worlds, st.floats(0.1, 10))
def test_a_claim_and_its_reverse_are_never_both_shown(
    values: dict[int, tuple[float, float]], gain: float
) -> None:
    ours = {w: [a] for w, (a, _b) in values.items()}
    rows = _rows(ours, {w: [b] for w, (_a, b) in values.items()})
    forward = judge("f", OURS, RANDOM, rows, mission=10, min_gain=gain)
    reverse = judge("r", RANDOM, OURS, rows, mission=10, min_gain=gain)
    assert forward.differences == pytest.approx([-d for d in reverse.differences])
    assert forward.verdict in ("holds", "does not hold", "not shown")
    assert not (forward.verdict == "holds" and reverse.verdict == "holds")
    if forward.verdict == "holds":  # its reverse's interval lies below 0 < any claimed gain
        assert reverse.verdict == "does not hold"
    interval = forward.interval
    mean = forward.mean
    assert interval is not None and mean is not None
    assert interval[0] - 1e-9 <= mean <= interval[1] + 1e-9


def _start(rows: list[dict[str, Any]], side: dict[str, Any], world: int, miou: float) -> None:
    """Mission 0 (the pretrained model) of ``side``'s runs on ``world``."""
    rows.append(
        {**side, "pseudo_strategy": "none", "world_seed": world, "repeat": 0, "mission": 0,
         "miou": miou, "accuracy": 0.2}
    )  # fmt: skip


def test_a_world_whose_sides_started_from_different_pretrained_models_is_named() -> None:
    # World 21's random run was flown from an earlier pretrained model (mission 0 differs):
    # paired by world, not by start. The pre-registered verdict stands; the flag says so.
    rows = _rows({21: [40.0], 22: [44.0], 23: [39.0]}, {21: [35.0], 22: [38.5], 23: [35.0]})
    for world, ours, random in ((21, 0.0836, 0.0879), (22, 0.0838, 0.0838), (23, 0.0864, 0.0864)):
        _start(rows, OURS, world, ours)
        _start(rows, RANDOM, world, random)
    j = judge("ours beats random", OURS, RANDOM, rows, mission=10, min_gain=2.0)
    assert j.mixed_starts == (21,)
    assert j.verdict == "holds"
    assert "different pretrained models on w21" in j.why
    assert "different pretrained models on w21" in claims_markdown([j])
    same = _rows({21: [40.0], 22: [44.0]}, {21: [35.0], 22: [38.5]})
    for world in (21, 22):
        _start(same, OURS, world, 0.08)
        _start(same, RANDOM, world, 0.08)
    paired = judge("c", OURS, RANDOM, same, mission=10, min_gain=2.0)
    assert paired.mixed_starts == () and "pretrained" not in paired.why
