"""`ipp study` against the real service: studies/tiny.yaml's two campaigns, each a real
`ipp serve` with its worker on loopback, flown by two shards at once and merged; run again,
nothing is redone; a run without its done.json is redone from scratch; SIGTERM leaves no
service or worker behind."""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rich.console import Console

from mission_sim.study.config import load_study_config
from mission_sim.study.grid import expand
from mission_sim.study.provenance import code_version
from mission_sim.study.runner import run_study

REPO = Path(__file__).resolve().parents[2]


def _quiet() -> Console:
    return Console(file=io.StringIO(), width=120)


def _processes_using(directory: Path) -> list[int]:
    """Our processes whose IPP_DATA_DIR lies under ``directory`` (service, worker, job)."""
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            environ = (proc / "environ").read_bytes().split(b"\0")
            state = (proc / "stat").read_text().split(") ")[-1][0]
        except OSError:
            continue
        if state == "Z":
            continue
        for entry in environ:
            if entry.startswith(b"IPP_DATA_DIR=") and entry[13:].decode().startswith(
                str(directory)
            ):
                found.append(int(proc.name))
    return found


def _fly_in_two_shards(study: Path, out: Path, env: dict[str, str]) -> list[str]:
    """`--shard K/N` as a cluster's job array would run it: two processes at once on one
    results folder, each flying its half; then `--summary-only` merges what they wrote.
    Returns the shards' outputs."""
    shards = [
        subprocess.Popen(
            [sys.executable, "-m", "service.cli", "study", str(study), "--shard", f"{k}/2"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for k in (1, 2)
    ]
    outputs = [proc.communicate(timeout=1800)[0] for proc in shards]
    assert [proc.returncode for proc in shards] == [0, 0], outputs
    merged = subprocess.run(
        [sys.executable, "-m", "service.cli", "study", str(study), "--summary-only"],
        env=env, capture_output=True, text=True, timeout=300, check=False,
    )
    assert merged.returncode == 0, merged.stdout + merged.stderr
    return outputs


@pytest.mark.slow
@pytest.mark.timeout(2400)  # three tiny campaigns; minutes alone, far more on a busy machine
def test_tiny_study_flies_in_shards_resumes_and_redoes_a_killed_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("IPP_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "results"
    study = tmp_path / "study.yaml"
    study.write_text((REPO / "studies" / "tiny.yaml").read_text() + f"output_dir: {out}\n")
    config = load_study_config(study)
    runs = expand(config)
    assert len(runs) == 2
    env = {**os.environ, "COLUMNS": "200"}

    outputs = _fly_in_two_shards(study, out, env)
    # Each shard flew its own run and only that one.
    assert "1 run(s) flown" in outputs[0] and "1 run(s) flown" in outputs[1]
    assert f"finished {runs[0].run_id}" in outputs[0] and runs[0].run_id not in outputs[1]
    assert f"finished {runs[1].run_id}" in outputs[1]
    with (out / "runs.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert {r["run_id"] for r in rows} == {r.run_id for r in runs}
    assert {r["code"] for r in rows} == {code_version()}  # each run names the code it flew
    assert len(rows) == 2 * 3  # two runs x (pretrained + two missions)
    for run in runs:
        done = json.loads((out / "runs" / run.run_id / "done.json").read_text())
        mine = [r for r in rows if r["run_id"] == run.run_id]
        assert [r["mission"] for r in mine] == ["0", "1", "2"]
        assert [r["world_seed"] for r in mine] == [str(run.world_seed)] * 3
        evaluations = {h["mission_index"] or 0: h for h in done["history"]}
        for row in mine:
            evaluation = evaluations[int(row["mission"])]
            assert float(row["miou"]) == pytest.approx(evaluation["miou"], rel=1e-5)
            assert int(row["human_pixels"]) == evaluation["human_pixels"]
        pixels = [int(r["human_pixels"]) for r in mine]
        assert pixels[0] == 0 < pixels[1] < pixels[2]
        shares = [float(r["labelled_share"]) for r in mine[1:]]
        assert all(0 < s < 0.5 for s in shares)  # sparse labels: a small share of the pixels
        assert float(mine[1]["mission_wall_s"]) > 0
        assert not (out / "runs" / run.run_id / "data").exists()  # the bulk is dropped
    assert {r["human_strategy"] for r in rows} == {"impurity_random"}
    table = (out / "table.md").read_text()
    assert "| Method | Mission |" in table and "| 2 |" in table
    assert (out / "miou.png").read_bytes().startswith(b"\x89PNG")
    assert (out / "plots" / "method.png").read_bytes().startswith(b"\x89PNG")

    # Again, in one process: every run finished, nothing is flown, the results stay.
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/done.json")}
    again = run_study(config, out=out, console=_quiet())
    assert not again.failed and not again.interrupted
    assert again.ran == [] and sorted(again.skipped) == sorted(r.run_id for r in runs)
    assert {p: p.stat().st_mtime_ns for p in out.glob("runs/*/done.json")} == stamps
    assert (out / "runs.csv").read_text().count("\n") == 1 + 6

    # A run killed midway leaves a directory without done.json: it is redone from scratch.
    kept, killed = runs
    victim = out / "runs" / killed.run_id
    (victim / "done.json").unlink()
    (victim / "half-written.sqlite3").write_bytes(b"left by a killed run")
    third = run_study(config, out=out, console=_quiet())
    assert not third.failed and not third.interrupted
    assert third.ran == [killed.run_id] and third.skipped == [kept.run_id]
    assert not (victim / "half-written.sqlite3").exists() and (victim / "done.json").exists()
    kept_done = out / "runs" / kept.run_id / "done.json"
    assert kept_done.stat().st_mtime_ns == stamps[kept_done]
    with (out / "runs.csv").open() as handle:
        assert len(list(csv.DictReader(handle))) == 6


@pytest.mark.slow
def test_sigterm_ends_the_runs_service_and_worker(tmp_path: Path) -> None:
    study = tmp_path / "study.yaml"
    study.write_text(
        (REPO / "studies" / "tiny.yaml").read_text() + f"output_dir: {tmp_path / 'results'}\n"
    )
    env = {**os.environ, "IPP_CACHE_DIR": str(tmp_path / "cache")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "study", str(study)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    runs = tmp_path / "results" / "runs"
    deadline = time.monotonic() + 300
    # Wait for the first run's service and its worker (two processes on its data dir).
    while len(_processes_using(runs)) < 2:
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
        assert time.monotonic() < deadline, "the study's service never started"
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    output, _ = proc.communicate(timeout=180)
    assert proc.returncode == 130, output
    assert b"interrupted" in output
    assert _processes_using(runs) == []
    assert not list(runs.glob("*/done.json"))  # the interrupted run is not finished
