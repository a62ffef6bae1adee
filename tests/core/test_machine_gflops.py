"""The machine's fp32 GFLOP/s, by which the quick profile scales its budgets, is the setting
``machine_gflops`` (IPP_MACHINE_GFLOPS): measured once by the process that needs it where it is
unset, and handed on to child processes with the other settings (``as_env()``)."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from service import profiles
from service.core.settings import Settings
from service.perception import hardware
from service.profiles import PROFILES, machine_settings, scaled_to_machine, settings_profile

VAR = "IPP_MACHINE_GFLOPS"


@pytest.fixture(autouse=True)
def _environ() -> Iterator[None]:
    """The test process's environment as it was, whatever a test wrote there."""
    saved = dict(os.environ)
    os.environ.pop(VAR, None)
    yield
    os.environ.clear()
    os.environ.update(saved)


@pytest.fixture
def measured(monkeypatch: pytest.MonkeyPatch) -> list[float]:
    """fp32_gflops() answers 77 and records each call (no second of matmuls)."""
    calls: list[float] = []

    def fake() -> float:
        calls.append(77.0)
        return 77.0

    monkeypatch.setattr(hardware, "fp32_gflops", fake)
    return calls


@pytest.mark.parametrize("given", ["", "fast", "0", "-3", "nan"])
def test_anything_but_a_positive_number_leaves_it_to_be_measured(given: str) -> None:
    os.environ[VAR] = given
    assert Settings().machine_gflops is None


def test_a_figure_travels_exactly_to_a_child() -> None:
    assert VAR not in Settings().as_env()
    env = Settings(machine_gflops=123.456789).as_env()
    os.environ.update(env)
    assert Settings().machine_gflops == 123.456789


def test_a_profile_without_a_reference_never_measures(measured: list[float]) -> None:
    tiny = Settings(profile="tiny")
    assert PROFILES["tiny"].reference_gflops is None
    assert machine_settings(tiny) is tiny
    assert settings_profile(tiny) == PROFILES["tiny"]
    assert measured == []


def test_the_setting_stands_in_for_the_measurement(measured: list[float]) -> None:
    given = Settings(profile="quick", machine_gflops=50.0)
    assert machine_settings(given) is given
    assert settings_profile(given) == scaled_to_machine(PROFILES["quick"], 50.0)
    assert measured == []


def test_unset_it_is_measured_and_handed_on(measured: list[float]) -> None:
    quick = Settings(profile="quick")
    filled = machine_settings(quick)
    assert filled.machine_gflops == 77.0 and quick.machine_gflops is None
    assert filled.as_env()[VAR] == "77.0"
    assert settings_profile(quick) == scaled_to_machine(PROFILES["quick"], 77.0)
    assert profiles.settings_profile(filled) == settings_profile(quick)


def test_measuring_writes_no_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(hardware, "matmul_gflops", lambda **_: 42.0)
    hardware.fp32_gflops.cache_clear()
    try:
        assert hardware.fp32_gflops() == 42.0
        assert VAR not in os.environ
    finally:
        hardware.fp32_gflops.cache_clear()


def test_a_job_hands_its_figure_to_its_ddp_ranks(
    monkeypatch: pytest.MonkeyPatch, measured: list[float]
) -> None:
    """Lightning starts a DDP fit's other ranks with the job process's environment: the
    figure this rank sized its budgets by is there, so theirs are the same."""
    from service.jobs import run

    ran: list[Settings] = []
    monkeypatch.setattr(run, "watch_parent", lambda *_: False)
    monkeypatch.setattr(run, "keep_freed_memory", lambda: False)
    monkeypatch.setattr(run, "run_job", lambda settings, *_: ran.append(settings) or 0)
    monkeypatch.setattr("sys.argv", ["run", "7", "w"])
    os.environ["IPP_PROFILE"] = "quick"
    with pytest.raises(SystemExit) as exited:
        run.main()
    assert exited.value.code == 0
    assert ran[0].machine_gflops == 77.0 and os.environ[VAR] == "77.0"
    assert Settings().machine_gflops == 77.0  # what a rank started now reads
    assert measured == [77.0]
