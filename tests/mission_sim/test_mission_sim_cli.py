"""The ``mission-sim`` CLI: its commands are split by domain but form one app, and the
flight options written once reach both ``fly`` and ``campaign`` as one MissionSpec."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from mission_sim.cli import app
from mission_sim.cli.common import FLIGHT_OPTIONS, _mission_spec, parse_noise
from mission_sim.world import NUM_CLASSES
from service.learning.datasets import read_class_table, read_dataset


def test_every_command_is_registered() -> None:
    names = {c.name or c.callback.__name__ for c in app.registered_commands if c.callback}
    assert names == {"world", "dataset", "env", "evalset", "fly", "annotate", "campaign"}


@pytest.mark.parametrize("command", ["fly", "campaign"])
def test_flight_options_reach_the_command(command: str) -> None:
    result = CliRunner().invoke(app, [command, "--help"], terminal_width=200)
    assert result.exit_code == 0
    for option in ("--planner", "--budget", "--camera-px", "--human-strategy", "--seed"):
        assert option in result.output


def test_flight_options_make_one_spec() -> None:
    values = {p.name: p.default for p in FLIGHT_OPTIONS}
    values.update(budget_s=321.0, camera_px=64, capture_spacing_m=7.5)
    spec = _mission_spec(values)
    assert (spec.budget_s, spec.camera_px, spec.capture_spacing_m) == (321.0, 64, 7.5)
    assert spec.planner == "frontier" and spec.seed == 0


def test_dataset_command_writes_a_readable_dataset(tmp_path: Path) -> None:
    out = tmp_path / "set"
    args = ["dataset", "--out", str(out), "--size", "96", "--resolution", "0.6",
            "--crop-px", "32", "--train", "4", "--val", "2"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    data = read_dataset(out, set(range(NUM_CLASSES)))
    assert (len(data.train), len(data.val)) == (4, 2)
    too_big = CliRunner().invoke(app, [*args[:3], "--size", "16", "--crop-px", "32"])
    assert too_big.exit_code == 2
    # Oblique views carry their own taxonomy: the service reads them with their table.
    oblique = tmp_path / "oblique"
    result = CliRunner().invoke(app, [*args[:1], "--out", str(oblique), *args[3:], "--view",
                                      "oblique"])  # fmt: skip
    assert result.exit_code == 0, result.output
    table = read_class_table(oblique)
    assert table is not None and "sky" in {c.name for c in table.classes}
    assert len(read_dataset(oblique, table.label_ids).train) == 4


def test_repeat_share_and_per_annotator_noise_reach_the_commands(tmp_path: Path) -> None:
    values = {p.name: p.default for p in FLIGHT_OPTIONS}
    assert _mission_spec(values).to_json().get("repeat_share") is None  # the service's default
    values.update(repeat_share=0.5)
    assert _mission_spec(values).to_json()["repeat_share"] == 0.5
    assert parse_noise("0.2") == [0.2] and parse_noise("0,0,0.3") == [0.0, 0.0, 0.3]
    for command in ("annotate", "campaign"):
        shown = CliRunner().invoke(app, [command, "--help"], terminal_width=200).output
        assert "--noise" in shown
    # A malformed list is refused before anything is contacted (exit 2, naming it).
    world = tmp_path / "world"
    world.mkdir()  # no world in it: a refusal for the noise must come first
    refused = CliRunner().invoke(
        app,
        ["annotate", "--oracle", "--url", "http://127.0.0.1:9", "--world", str(world),
         "--token", "t", "--noise", "0,x"],
    )
    assert refused.exit_code == 2
    assert "'0,x' is not a number" in refused.output
