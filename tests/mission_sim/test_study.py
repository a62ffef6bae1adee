"""`ipp study` without a service: the config file, the grid, the run bookkeeping, runs.csv,
the plots and Table I."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from mission_sim.study.claims import start_key
from mission_sim.study.config import StudyConfig, StudyConfigError, load_study_config
from mission_sim.study.grid import RunSpec, expand, run_profile
from mission_sim.study.provenance import code_version
from mission_sim.study.results import write_runs_csv
from mission_sim.study.rundir import (
    DONE,
    RunRecord,
    StaleRunError,
    fresh_run_dir,
    read_done,
    run_dir,
    write_done,
)
from mission_sim.study.runner import other_starts, write_summary
from mission_sim.study.summary import plot_miou, stat, table_one

REPO = Path(__file__).resolve().parents[2]


def _config(**changes: Any) -> StudyConfig:
    values: dict[str, Any] = {
        "name": "t",
        "profile": "tiny",
        "world_seeds": [3, 4],
        "grids": [
            {"human_strategy": ["dense", "random"], "pseudo_strategy": ["none"]},
            {"human_strategy": ["random"], "pseudo_strategy": ["none", "random"]},
        ],
    }
    values.update(changes)
    return StudyConfig.model_validate(values)


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "study.yaml"
    path.write_text(text)
    return path


# --- config ------------------------------------------------------------------------------


def test_shipped_studies_load_and_expand() -> None:
    for name in ("tiny", "quick", "bench", "paper"):
        config = load_study_config(REPO / "studies" / f"{name}.yaml")
        assert config.name == name and config.profile == name
        runs = expand(config)  # every claim picks out one configuration of the grid
        assert len({r.run_id for r in runs}) == len(runs) > 1
        assert {r.world_seed for r in runs} == set(config.world_seeds)


def test_the_bench_study_reuses_the_calibrations_baseline_runs() -> None:
    """Its dense and random runs on the calibration's worlds are the calibration's own: the
    same run ids and profiles, so their done.json count as finished in results/bench."""
    bench = expand(load_study_config(REPO / "studies" / "bench.yaml"))
    calibration = expand(load_study_config(REPO / "studies" / "bench-calibration.yaml"))
    by_id = {r.run_id: r for r in bench}
    assert all(by_id[r.run_id].fields == r.fields for r in calibration)
    assert len(bench) == 30 and len(calibration) == 6
    assert {r.world_seed for r in bench} - {r.world_seed for r in calibration} == {23}


def test_the_same_start_follow_up_is_the_bench_study_in_another_folder() -> None:
    """Same runs, profiles, claims and rule as studies/bench.yaml: only its name and results
    folder differ, so bench's done.json copied into it count as finished there."""
    bench = load_study_config(REPO / "studies" / "bench.yaml")
    again = load_study_config(REPO / "studies" / "bench-same-start.yaml")
    assert again.output_dir == Path("results/bench-same-start")
    assert again.model_dump(exclude={"name", "output_dir"}) == bench.model_dump(
        exclude={"name", "output_dir"}
    )
    assert [(r.run_id, r.fields) for r in expand(again)] == [
        (r.run_id, r.fields) for r in expand(bench)
    ]


def test_the_same_start_follow_up_re_flew_only_the_six_baselines_and_from_the_study_start() -> None:
    """results/bench-same-start holds bench's runs copied byte for byte, except the six
    calibration baselines on worlds 21 and 22, which it flew again: each of those starts
    where every copied run on its world starts (docs/study.md, "The study's verdicts")."""
    bench = REPO / "results" / "bench" / "runs"
    again = REPO / "results" / "bench-same-start" / "runs"
    runs = expand(load_study_config(REPO / "studies" / "bench-same-start.yaml"))
    baselines = {
        r.run_id
        for r in runs
        if r.axis("pseudo_strategy") == "none"
        and r.axis("human_strategy") in ("dense", "random")
        and r.axis("planner") == "frontier"
        and r.world_seed in (21, 22)
    }
    assert len(baselines) == 6

    def start(done: Path) -> tuple[str, str]:
        first = json.loads(done.read_text())["history"][0]
        return start_key(first["miou"], first["accuracy"])

    starts: dict[int, set[tuple[str, str]]] = {}
    for run in runs:
        done = again / run.run_id / DONE
        assert done.is_file(), run.run_id  # every run of the grid has finished there
        if run.run_id not in baselines:
            assert done.read_bytes() == (bench / run.run_id / DONE).read_bytes(), run.run_id
            starts.setdefault(run.world_seed, set()).add(start(done))
    assert all(len(s) == 1 for s in starts.values())  # one start per world among the copies
    for run in runs:
        if run.run_id in baselines:
            assert {start(again / run.run_id / DONE)} == starts[run.world_seed]
            assert start(bench / run.run_id / DONE) not in starts[run.world_seed]


def test_study_runs_train_the_full_budgets() -> None:
    """The demo trains the quick preset's fast budget by default; a study's runs train the
    full one, so the committed runs still match the configuration they were flown with."""
    config = load_study_config(REPO / "studies" / "quick.yaml")
    runs = expand(config)
    full = (1200, 25, 6)  # quick's pretraining steps, epochs and patience
    assert all((r.fields["pretrain_steps"], r.fields["max_epochs"], r.fields["patience"]) == full
               for r in runs)
    assert run_profile(config, runs[0]).training_budget == "full"
    assert all(r.fields["fast_share"] is None for r in runs)  # one budget: the one it ran
    # read_done raises for a committed run of another configuration than the study's
    done = [r for r in runs if read_done(REPO / "results" / "quick", r) is not None]
    assert len(runs) == 22 and len(done) >= 12  # docs/study.md says which are finished
    shorter = config.model_copy(update={"overrides": {"max_epochs": 10}})
    assert {r.fields["max_epochs"] for r in expand(shorter)} == {10}


def test_quick_study_covers_the_three_claims_on_two_worlds() -> None:
    runs = expand(load_study_config(REPO / "studies" / "quick.yaml"))
    points = {
        (r.axis("human_strategy"), r.axis("pseudo_strategy"), r.axis("planner")) for r in runs
    }
    for human in ("dense", "random", "impurity_random"):
        assert (human, "none", "frontier") in points
    for pseudo in ("uncertainty_random", "random", "dist_align"):
        assert ("impurity_random", pseudo, "frontier") in points
    assert {p for h, s, p in points if (h, s) == ("impurity_random", "uncertainty_random")} >= {
        "frontier",
        "coverage",
    }
    alphas = {(r.axis("human_strategy"), r.axis("alpha_per_400")) for r in runs}
    small = min(a for _h, a in alphas)
    assert ("random", small) in alphas and ("impurity_random", small) in alphas
    assert len({a for _h, a in alphas}) > 1
    for config_id in {r.config_id for r in runs}:
        assert len({r.world_seed for r in runs if r.config_id == config_id}) >= 2
    # Eq. 3 as written and the reference's joint mean, for the full method
    full = {(r.axis("loss"), r.axis("pseudo_strategy")) for r in runs}
    assert {("eq3", "uncertainty_random"), ("joint", "uncertainty_random")} <= full
    # the paper's planner comparisons: dense labels by frontier and by coverage
    assert {p for h, s, p in points if (h, s) == ("dense", "none")} >= {"frontier", "coverage"}
    assert len(runs) == 22


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("name: x\nprofile: huge\nworld_seeds: [1]\ngrids: [{}]\n", "profile"),
        ("name: x\nprofile: tiny\nworld_seeds: [1]\ngrids: [{}]\nwat: 1\n", "wat"),
        ("name: x\nprofile: tiny\nworld_seeds: [1]\ngrids: [{planner: [zigzag]}]\n", "zigzag"),
        ("name: x\nprofile: tiny\nworld_seeds: [1, 1]\ngrids: [{}]\n", "repeat a seed"),
        ("name: x\nprofile: tiny\nworld_seeds: []\ngrids: [{}]\n", "world_seeds"),
        (
            "name: x\nprofile: tiny\nworld_seeds: [1]\ngrids: [{fields: {world_seed: [2]}}]\n",
            "world_seed",
        ),
        (
            "name: x\nprofile: tiny\nworld_seeds: [1]\ngrids: [{alpha_per_400: [-5]}]\n",
            "alpha_per_400",
        ),
        (
            "name: x\nprofile: tiny\nworld_seeds: [1]\ngrids: [{fields: {planner: [a]}}]\n",
            "own keys",
        ),
        ("name: x\nprofile: tiny\nworld_seeds: [1]\ngrids: [{}]\noverrides: {name: q}\n", "name"),
        (
            "name: x\nprofile: tiny\nworld_seeds: [1]\ngrids: [{}]\n"
            "missions: 2\noverrides: {missions: 3}\n",
            "either",
        ),
        ("name: ../up\nprofile: tiny\nworld_seeds: [1]\ngrids: [{}]\n", "name"),
        ("- just\n- a list\n", "mapping"),
        ("name: [unclosed\n", "not valid YAML"),
    ],
)
def test_bad_study_files_name_the_problem(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(StudyConfigError, match=message) as info:
        load_study_config(_write(tmp_path, text))
    assert str(tmp_path / "study.yaml") in str(info.value)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"overrides": {"max_epoch": 3}}, "max_epoch"),
        ({"overrides": {"max_epochs": 0}}, "max_epochs"),
        ({"grids": [{"fields": {"beta": [0.1, 2.0]}}]}, "beta"),
        ({"grids": [{"fields": {"no_such_field": [1]}}]}, "no_such_field"),
    ],
)
def test_bad_profile_values_fail_when_the_runs_are_resolved(
    changes: dict[str, Any], message: str
) -> None:
    # Checked by the service's own profile model (`ipp profile show`), before any run starts.
    with pytest.raises(StudyConfigError, match=message):
        expand(_config(**changes))


def test_missing_study_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(StudyConfigError, match="cannot be read"):
        load_study_config(tmp_path / "nope.yaml")


def test_results_dir_defaults_to_results_name(tmp_path: Path) -> None:
    assert _config().results_dir(tmp_path) == tmp_path / "results" / "t"
    assert _config(output_dir="elsewhere").results_dir(tmp_path) == tmp_path / "elsewhere"
    assert _config(output_dir=str(tmp_path / "abs")).results_dir() == tmp_path / "abs"


def test_table_missions_default_to_thirds_and_the_last() -> None:
    assert _config().missions_for_table(10) == [3, 6, 10]
    assert _config().missions_for_table(3) == [1, 2, 3]
    assert _config().missions_for_table(1) == [1]
    assert _config(table_missions=[3, 2, 3, 9]).missions_for_table(3) == [2, 3]


# --- grid --------------------------------------------------------------------------------


def test_grid_is_the_union_of_products_times_seeds_and_repeats() -> None:
    runs = expand(_config(repeats=2, missions=3, overrides={"max_epochs": 2}))
    # (dense, random) x none, then random x (none, random): random+none is shared -> 3 points
    assert len({r.config_id for r in runs}) == 3
    assert len(runs) == 3 * 2 * 2
    for r in runs:
        assert r.values["world_seed"] == r.fields["world_seed"] == r.world_seed
        assert r.values["missions"] == r.fields["missions"] == 3
        assert r.values["max_epochs"] == r.fields["max_epochs"] == 2
        assert r.fields["human_strategy"] == r.axis("human_strategy")
        assert r.fields["planner"] == r.axis("planner") == "frontier"  # the profile's default
        assert r.fields["camera_px"] == 48  # the tiny preset's, untouched
        assert r.mission_seed == 1000 * r.repeat
        assert r.run_id == f"{r.config_id}--w{r.world_seed}--r{r.repeat}"
    assert expand(_config(repeats=2)) == expand(_config(repeats=2))  # stable order and ids
    # the service reads a run's profile exactly as the study expects it to
    config = _config(missions=3, overrides={"max_epochs": 2})
    run = expand(config)[-1]
    resolved = run_profile(config, run)
    assert resolved.fields == run.fields
    assert resolved.alpha == max(1, round(run.fields["alpha_per_400"] * (48 / 400) ** 2))


def test_extra_profile_fields_are_axes_too() -> None:
    config = _config(grids=[{"human_strategy": ["random"], "fields": {"beta": [0.05, 0.1]}}, {}])
    runs = expand(config)
    betas = {r.config_id: r.fields["beta"] for r in runs}
    assert sorted(betas.values()) == [0.05, 0.05, 0.1]  # the bare grid takes the profile's β
    assert all(dict(r.axes)["beta"] == r.fields["beta"] for r in runs)
    assert {g for r in runs for g in r.grids} == {"grid 1", "grid 2"}
    assert len(set(betas)) == 3


# --- bookkeeping -------------------------------------------------------------------------


def _history(missions: int, *, miou0: float = 0.3, step: float = 0.1) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = [
        {
            "mission_id": None,
            "mission_index": None,
            "model_version": 0,
            "miou": miou0,
            "accuracy": 0.5,
            "per_class_iou": {"1": 0.5, "2": 0.1},
            "human_pixels": 0,
            "pseudo_pixels": 0,
            "waypoint_frames": 0,
            "mission_started_at": None,
            "evaluated_at": "2026-12-16T10:00:00",
        }
    ]
    for k in range(1, missions + 1):
        rows.append(
            {
                "mission_id": 10 + k,
                "mission_index": k,
                "model_version": k,
                "miou": miou0 + step * k,
                "accuracy": 0.5 + step * k,
                "per_class_iou": {"1": 0.5 + step * k, "2": 0.1 * k, "6": 0.05},
                "human_pixels": 400 * k,
                "pseudo_pixels": 100 * k,
                "waypoint_frames": 5,
                "mission_started_at": f"2026-12-16T10:0{k}:00",
                "evaluated_at": f"2026-12-16T10:0{k}:30",
            }
        )
    return rows


def _record(run: RunSpec, history: list[dict[str, Any]], seconds: float = 60.0) -> RunRecord:
    return RunRecord(
        run_id=run.run_id,
        config_id=run.config_id,
        axes=dict(run.axes),
        world_seed=run.world_seed,
        repeat=run.repeat,
        mission_seed=run.mission_seed,
        profile=run.fields,
        camera_px=run.fields["camera_px"],
        alpha_px=10,
        seconds=seconds,
        finished_at="2026-12-16T11:00:00",
        class_names={"1": "impervious surfaces", "2": "building", "6": "clutter"},
        history=history,
        campaign=[
            {"mission_index": h["mission_index"], "in_between_frames": 7}
            for h in history
            if h["mission_index"]
        ],
    )


def test_a_run_that_started_from_another_pretrained_model_is_told_apart() -> None:
    runs = expand(_config(repeats=2))
    on_3 = [r for r in runs if r.world_seed == 3]
    first, same, other = (_record(r, _history(2)) for r in on_3[:3])
    rebuilt = _record(on_3[3], _history(2, miou0=0.31))  # a rebuilt cache: another model
    elsewhere = _record(next(r for r in runs if r.world_seed == 4), _history(2, miou0=0.31))
    records = [first, same, other, rebuilt, elsewhere, None]
    assert other_starts(first, records) == [rebuilt]
    assert other_starts(rebuilt, records) == [first, same, other]
    assert other_starts(elsewhere, records) == []  # another world is no pair
    unknown = _record(on_3[4], _history(2)[1:])  # no mission 0: nothing to tell apart
    assert other_starts(unknown, [*records, unknown]) == []
    assert other_starts(first, [*records, unknown]) == [rebuilt]


def test_done_json_marks_a_finished_run_and_anything_else_is_wiped(tmp_path: Path) -> None:
    run = expand(_config())[0]
    assert read_done(tmp_path, run) is None
    directory = fresh_run_dir(tmp_path, run)
    (directory / "data").mkdir()
    (directory / "data" / "half.sqlite3").write_bytes(b"killed midway")
    directory = fresh_run_dir(tmp_path, run)  # the killed attempt's files are gone
    assert list(directory.iterdir()) == []
    record = _record(run, _history(2))
    write_done(tmp_path, record)
    assert read_done(tmp_path, run) == record
    assert [p.name for p in directory.iterdir()] == [DONE]  # no temporary file left
    with pytest.raises(RuntimeError, match="finished already"):
        fresh_run_dir(tmp_path, run)


def test_a_run_finished_under_another_profile_is_refused_not_discarded(tmp_path: Path) -> None:
    old = expand(_config(overrides={"max_epochs": 2}))[0]
    write_done(tmp_path, _record(old, _history(1)))
    new = expand(_config(overrides={"max_epochs": 4}))[0]
    assert new.run_id == old.run_id
    with pytest.raises(StaleRunError, match=r"max_epochs"):
        read_done(tmp_path, new)
    assert (run_dir(tmp_path, new) / DONE).exists()


def test_a_run_finished_before_a_field_was_added_reads_as_its_old_value(tmp_path: Path) -> None:
    run = expand(_config())[0]
    record = _record(run, _history(1))
    older = {k: v for k, v in record.profile.items() if k not in ("world_style",
             "pretraining_view")}  # fmt: skip
    write_done(tmp_path, record.model_copy(update={"profile": older}))
    assert read_done(tmp_path, run) is not None  # it flew the target world, nadir-pretrained
    bench = expand(_config(overrides={"world_style": "bench"}))[0]
    with pytest.raises(StaleRunError, match=r"world_style"):
        read_done(tmp_path, bench)


# --- runs.csv ----------------------------------------------------------------------------


def test_runs_csv_has_a_row_per_run_and_mission(tmp_path: Path) -> None:
    runs = expand(_config(missions=2))[:2]
    history = _history(2)
    # a retried training re-evaluated mission 2: the later evaluation wins
    history.append({**history[-1], "miou": 0.77, "miou_ci_low": 0.7, "miou_ci_high": 0.8})
    records = [_record(runs[0], history), _record(runs[1], _history(2, miou0=0.2))]
    rows = write_runs_csv(tmp_path / "runs.csv", records)
    with (tmp_path / "runs.csv").open() as handle:
        read = list(csv.DictReader(handle))
    assert len(read) == len(rows) == 6
    assert [r["mission"] for r in read] == ["0", "1", "2"] * 2
    first = read[:3]
    camera = runs[0].fields["camera_px"]
    assert first[2]["miou"] == "0.77" and first[2]["miou_ci_low"] == "0.7"
    assert first[1]["miou_ci_low"] == ""  # no interval in that history row
    assert [r["waypoint_frames_total"] for r in first] == ["0", "5", "10"]
    assert float(first[2]["labelled_share"]) == pytest.approx(800 / (10 * camera**2))
    assert float(first[0]["labelled_share"]) == 0.0
    assert first[0]["iou_clutter"] == "" and first[1]["iou_clutter"] == "0.05"
    assert first[1]["iou_building"] == "0.1"
    assert float(first[1]["mission_wall_s"]) == 30.0 and first[0]["mission_wall_s"] == ""
    assert first[1]["in_between_frames"] == "7"
    assert first[1]["human_strategy"] == runs[0].axis("human_strategy")
    assert first[1]["world_seed"] == str(runs[0].world_seed)
    assert first[1]["alpha_px"] == "10"
    header = list(read[0])
    assert (
        header.index("iou_impervious_surfaces")
        < header.index("iou_building")
        < header.index("iou_clutter")
    )


# --- plots and Table I -------------------------------------------------------------------


def test_stat_is_mean_and_sample_std_ignoring_blanks() -> None:
    s = stat([0.5, None, 0.7, float("nan")])
    assert s is not None and s.n == 2
    assert s.mean == pytest.approx(0.6) and s.std == pytest.approx(0.1414213, rel=1e-5)
    single = stat([0.4])
    assert single is not None and single.std == 0.0
    assert stat([None]) is None


def _study_rows(tmp_path: Path) -> tuple[list[dict[str, Any]], list[str]]:
    config = _config(missions=2)
    records = []
    for i, run in enumerate(expand(config)):
        dense = run.axis("human_strategy") == "dense"
        records.append(
            _record(
                run,
                _history(
                    2,
                    miou0=0.3 + 0.02 * (run.world_seed - 3),
                    step=0.2 if dense else 0.1 + 0.01 * i,
                ),
            )
        )
    axes = ["human_strategy", "pseudo_strategy", "planner", "alpha_per_400"]
    return write_runs_csv(tmp_path / "runs.csv", records), axes


def test_table_one_has_a_block_per_mission_with_dense_last(tmp_path: Path) -> None:
    rows, axes = _study_rows(tmp_path)
    table = table_one(rows, axes, [1, 2])
    lines = table.splitlines()
    assert lines[0].startswith(
        "| Method | Mission | impervious surfaces | building | clutter | mIoU | runs"
    )
    body = lines[2:]
    assert len(body) == 2 * 3  # two missions x three configurations
    assert body[0].split("|")[2].strip() == "1" and body[3].split("|")[2].strip() == "2"
    assert body[1].split("|")[2].strip() == ""
    assert body[2].startswith("| *dense") and body[5].startswith("| *dense")
    # dense at mission 2: mIoU 0.3 + 0.4 (+0.02 on world 4): mean 71.0, std 1.4 over 2 runs
    cells = [c.strip() for c in body[5].split("|")]
    assert cells[-3] == "71.0 ± 1.4" and cells[-2] == "2"
    # the best sparse mIoU at mission 2 is bold, and only one cell per column is
    sparse = [[c.strip() for c in line.split("|")] for line in body[3:5]]
    assert sum(cells[-3].startswith("**") for cells in sparse) == 1
    assert "human only" in body[0] and "+ pseudo random" in table


def test_table_md_judges_the_claims_the_study_file_names(tmp_path: Path) -> None:
    claims = [
        {"name": "dense beats random pixels", "better": {"human_strategy": "dense"},
         "than": {"human_strategy": "random", "pseudo_strategy": "none"}, "min_gain": 5},
        {"name": "random pseudo labels beat none", "min_gain": 1, "mission": 1,
         "better": {"pseudo_strategy": "random"},
         "than": {"human_strategy": "random", "pseudo_strategy": "none"}},
    ]  # fmt: skip
    config = _config(missions=2, claims=claims)
    runs = expand(config)
    records = {}
    for i, run in enumerate(runs):
        dense = run.axis("human_strategy") == "dense"
        step = 0.2 if dense else 0.1 + 0.01 * i
        records[run.run_id] = _record(run, _history(2, miou0=0.3 + 0.02 * (run.world_seed - 3),
                                                    step=step))  # fmt: skip
    write_summary(config, tmp_path, runs, records)
    table = (tmp_path / "table.md").read_text()
    assert "## Claims, judged by the study's pre-registered rule" in table
    line = next(x for x in table.splitlines() if x.startswith("| dense beats random pixels"))
    # mission 2: dense 70 / 72 %, random 54 / 58 %: d = 16 / 14, t_{0.975,1} = 12.706
    assert "w3: +16.0 (70.0 / 54.0); w4: +14.0 (72.0 / 58.0)" in line
    assert "+15.0 [+2.3, +27.7]" in line and "**holds**" in line
    line = next(x for x in table.splitlines() if x.startswith("| random pseudo labels"))
    # mission 1: random+random 44 / 47 %, random+none 42 / 45 %: d = 2 / 2 on both worlds
    assert "| 1 |" in line and "+2.0 [+2.0, +2.0]" in line and "**holds**" in line


def test_table_md_states_each_campaigns_machine_time_and_the_studys(tmp_path: Path) -> None:
    config = _config(missions=2)
    runs = expand(config)  # 3 configurations x worlds 3, 4
    minutes = {"dense": [20, 30], "random+none": [10, 12], "random+random": [15, 15]}
    records = {}
    for run in runs:
        key = "dense" if run.axis("human_strategy") == "dense" else run.config_id.split("--")[0]
        seconds = 60.0 * minutes[key][run.world_seed - 3]
        records[run.run_id] = _record(run, _history(2), seconds=seconds)
    write_summary(config, tmp_path, runs, records)
    table = (tmp_path / "table.md").read_text()
    section = table.split("## Machine time", 1)[1]
    lines = {x.split("|")[1].strip(): x for x in section.splitlines() if x.startswith("| ")}
    # dense: 20 and 30 minutes: mean 25:00, sample sd 7:04, 50 minutes in all
    assert "| 0:25:00 ± 0:07:04 | 0:20:00 – 0:30:00 | 2 | 0:50:00 |" in lines["dense, human only"]
    assert "| 0:15:00 ± 0:00:00 |" in lines["random, + pseudo random"]
    assert lines["whole study"].endswith("| 6 | 1:42:00 |")  # 50 + 22 + 30 minutes


def test_the_summary_rewrites_the_study_file_it_summarises(tmp_path: Path) -> None:
    """--summary-only (write_summary alone) records the study file the summary is of: a grid
    that lost a configuration must not be summarised beside the old file."""
    (tmp_path / "study.yaml").write_text("name: stale\n")
    config = _config(missions=2)
    runs = expand(config)
    write_summary(config, tmp_path, runs, {r.run_id: None for r in runs})
    written = yaml.safe_load((tmp_path / "study.yaml").read_text())
    assert written == config.model_dump(mode="json")
    assert StudyConfig.model_validate(written) == config


@pytest.mark.parametrize(
    ("claim", "message"),
    [
        ({"better": {"beta": 0.1}, "than": {"human_strategy": "dense"}}, "not axes of the study"),
        ({"better": {"human_strategy": "dense"}, "than": {"human_strategy": "dense"}},
         "with itself"),
        ({"better": {"human_strategy": "impurity_random"}, "than": {"human_strategy": "dense"}},
         "matches no configuration"),
        ({"better": {"human_strategy": "random"}, "than": {"human_strategy": "dense"}},
         "matches 2 configurations"),
    ],
)  # fmt: skip
def test_a_claim_must_pick_out_one_configuration_each_side(
    tmp_path: Path, claim: dict[str, Any], message: str
) -> None:
    text = yaml.safe_dump(
        {**_config().model_dump(mode="json"), "claims": [{"name": "c", "min_gain": 1, **claim}]}
    )
    with pytest.raises(StudyConfigError, match=message):
        expand(load_study_config(_write(tmp_path, text)))


def test_plot_writes_a_png(tmp_path: Path) -> None:
    rows, axes = _study_rows(tmp_path)
    plot_miou(rows, axes, tmp_path / "miou.png", title="t")
    assert (tmp_path / "miou.png").read_bytes().startswith(b"\x89PNG")
    assert (tmp_path / "miou.png").stat().st_size > 20_000


def test_done_record_round_trips_through_json(tmp_path: Path) -> None:
    run = expand(_config())[0]
    record = _record(run, _history(1))
    path = write_done(tmp_path, record)
    assert json.loads(path.read_text())["run_id"] == run.run_id


# --- the command -------------------------------------------------------------------------


def _ipp(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "COLUMNS": "200"},
        check=False,
    )


def test_ipp_study_is_a_plugin_command_that_lists_runs(tmp_path: Path) -> None:
    listed = _ipp("study", str(REPO / "studies" / "tiny.yaml"), "--list", cwd=tmp_path)
    assert listed.returncode == 0, listed.stdout + listed.stderr
    for run in expand(load_study_config(REPO / "studies" / "tiny.yaml")):
        assert run.run_id in listed.stdout
    assert not (tmp_path / "results").exists()  # listing runs nothing and writes nothing


def test_ipp_study_refuses_a_bad_file_with_exit_2(tmp_path: Path) -> None:
    bad = _write(tmp_path, "name: x\nprofile: tiny\nworld_seeds: [1]\ngrids: [{planner: [up]}]\n")
    done = _ipp("study", str(bad), cwd=tmp_path)
    assert done.returncode == 2
    assert "'up'" in done.stdout and "planner" in done.stdout


def test_the_demo_report_names_its_training_budget() -> None:
    from mission_sim.demo import resolve_profile
    from mission_sim.report import budget_line as _budget_line

    fast = _budget_line(resolve_profile("quick"), 450)
    assert fast.startswith("Training budget `fast` (`--budget full` trains")
    assert "pretraining at most 450 steps, re-training at most 9 epochs" in fast
    full = _budget_line(resolve_profile("quick", budget="full"), None)
    assert full.startswith("Training budget `full`: pretraining from the cache")
    assert "at most 25 epochs per mission (patience 6)" in full


@given(st.integers(0, 40), st.integers(1, 9))
def test_the_shards_of_a_study_cover_every_run_exactly_once(count: int, n: int) -> None:
    from mission_sim.study.grid import shard_of

    runs = [f"run-{i}" for i in range(count)]
    flown = [run for k in range(1, n + 1) for run in shard_of(runs, (k, n))]  # type: ignore[arg-type]
    assert sorted(flown) == sorted(runs)
    assert shard_of(runs, None) == runs  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("text", "needle"), [("3/2", "K must be 1..N"), ("0/2", "K must be 1..N"), ("a/b", "not K/N"),
                         ("1", "not K/N"), ("1/2/3", "not K/N")],
)
def test_a_bad_shard_is_refused_naming_it(text: str, needle: str, tmp_path: Path) -> None:
    from mission_sim.study.grid import parse_shard

    with pytest.raises(ValueError, match=needle):
        parse_shard(text)
    done = _ipp("study", str(REPO / "studies" / "tiny.yaml"), "--shard", text, cwd=tmp_path)
    assert done.returncode == 2 and repr(text) in done.stdout


def test_list_shows_one_shards_runs(tmp_path: Path) -> None:
    runs = expand(load_study_config(REPO / "studies" / "tiny.yaml"))
    listed = _ipp(
        "study", str(REPO / "studies" / "tiny.yaml"), "--list", "--shard", "2/2", cwd=tmp_path
    )
    assert listed.returncode == 0, listed.stdout + listed.stderr
    assert "0 of 1 runs finished" in listed.stdout and "(shard 2/2)" in listed.stdout
    assert runs[1].run_id in listed.stdout and runs[0].run_id not in listed.stdout


# --- provenance --------------------------------------------------------------------------


def _git(root: Path, *args: str) -> str:
    done = subprocess.run(
        ["git", "-C", str(root), "-c", "user.name=t", "-c", "user.email=t@example.org", *args],
        capture_output=True,
        text=True,
        check=True,
    )
    return done.stdout.strip()


def test_a_run_names_the_commit_it_flew_and_whether_its_code_differed(tmp_path: Path) -> None:
    (tmp_path / "service").mkdir()
    (tmp_path / "service" / "profiles.py").write_text("EPOCHS = 20\n")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "runs.csv").write_text("run_id\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "commit", "-q", "-m", "frozen")
    commit = _git(tmp_path, "rev-parse", "HEAD")
    assert code_version(tmp_path) == commit
    (tmp_path / "results" / "runs.csv").write_text("run_id\nr0\n")  # a study writing results
    (tmp_path / "results" / "new.png").write_bytes(b"png")
    assert code_version(tmp_path) == commit
    (tmp_path / "service" / "profiles.py").write_text("EPOCHS = 30\n")
    assert code_version(tmp_path) == f"{commit}+dirty"
    _git(tmp_path, "checkout", "-q", "--", "service")
    (tmp_path / "service" / "helper.py").write_text("X = 1\n")  # a new module counts too
    assert code_version(tmp_path) == f"{commit}+dirty"


def test_without_its_own_checkout_a_run_names_the_installed_version(tmp_path: Path) -> None:
    installed = code_version(tmp_path)  # no repository at all
    assert installed is not None and installed.startswith("ipp-ground-station ")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "commit", "-q", "--allow-empty", "-m", "someone else's project")
    (tmp_path / "venv" / "site-packages").mkdir(parents=True)
    # a package installed into an environment that lives inside some other checkout
    assert code_version(tmp_path / "venv" / "site-packages") == installed


def test_runs_csv_names_each_runs_code(tmp_path: Path) -> None:
    runs = expand(_config(missions=1))[:2]
    records = [
        _record(runs[0], _history(1)).model_copy(update={"code": "abc123"}),
        _record(runs[1], _history(1)),  # finished before runs recorded their code
    ]
    write_runs_csv(tmp_path / "runs.csv", records)
    with (tmp_path / "runs.csv").open() as handle:
        read = list(csv.DictReader(handle))
    assert [r["code"] for r in read] == ["abc123", "abc123", "", ""]
