"""The whole loop on the tiny profile: a real `ipp serve` (uvicorn on loopback, with its
embedded worker process), two missions flown by the simulator, oracle annotation over REST,
two trainings, and a history whose numbers are the stored evaluations."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from mission_sim.demo import resolve_profile, run_demo
from service.cli import app as ipp_app
from service.core.db import make_engine, make_sessionmaker
from service.core.models import Evaluation, Job, Mission, ModelVersion, PixelQuery


@pytest.mark.slow
def test_tiny_demo_runs_the_loop_twice(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("IPP_CACHE_DIR", str(tmp_path / "cache"))
    result = run_demo(resolve_profile("tiny", missions=2), tmp_path / "out")
    assert [r.status for r in result.rows] == ["done", "done"]
    engine = make_engine(f"sqlite:///{tmp_path / 'out' / 'data' / 'ipp.sqlite3'}")
    with make_sessionmaker(engine)() as session:
        evaluations = session.scalars(select(Evaluation).order_by(Evaluation.id)).all()
        missions = session.scalars(select(Mission).order_by(Mission.id)).all()
        jobs = session.scalars(select(Job)).all()
        trains = [j for j in jobs if j.kind == "train"]
        versions = session.scalars(select(ModelVersion).order_by(ModelVersion.version)).all()
        answered = session.scalars(select(PixelQuery).where(PixelQuery.answered)).all()
    engine.dispose()
    assert [m.status for m in missions] == ["done", "done"]
    assert len(trains) == 2 and all(t.status == "succeeded" for t in trains)
    assert [v.version for v in versions] == [0, 1, 2]  # pretrained, then one per mission
    # version 0 was pretrained on the dataset the simulator uploaded over REST
    pretrain = [j for j in jobs if j.kind == "pretrain"]
    assert len(pretrain) == 1 and pretrain[0].status == "succeeded"
    assert pretrain[0].result["init"] == "dataset"
    uploaded = tmp_path / "out" / "data" / "pretraining" / "env-1" / "train" / "images"
    assert len(list(uploaded.glob("*.png"))) == 256
    mission_evals = [e for e in evaluations if e.mission_id is not None]
    assert [e.mission_id for e in mission_evals] == [m.id for m in missions]
    for row, evaluation in zip(result.rows, mission_evals, strict=True):
        assert row.miou == pytest.approx(evaluation.miou)
        assert row.human_pixels == evaluation.human_pixels
        assert row.pseudo_pixels == evaluation.pseudo_pixels
    # the second training used the first mission's labels too
    assert mission_evals[1].human_pixels > mission_evals[0].human_pixels > 0
    assert mission_evals[1].human_pixels == sum(q.class_id is not None for q in answered)
    report = result.report.read_text()
    assert "| 1 |" in report and "| 2 |" in report
    # The wait from each mission's last answer to its model, step by step, in order.
    for row in [h for h in result.history if h["mission_id"] is not None]:
        wait = row["wait"]
        steps = [wait[k] for k in ("queued_s", "started_s", "first_epoch_s", "promoted_s",
                                   "maps_rebuilt_s")]
        assert all(s is not None for s in steps), wait
        assert 0 <= steps[0] <= steps[1] <= steps[2] <= steps[3] <= steps[4] < 600, wait
    assert "| mission | queued | started | first epoch | promoted | maps rebuilt |" in report
    monkeypatch.setenv("IPP_DATA_DIR", str(tmp_path / "out" / "data"))
    shown = CliRunner().invoke(ipp_app, ["history", "1"])
    said = " ".join(shown.output.split())
    assert shown.exit_code == 0, shown.output
    assert "seconds from a mission's last answer to its model: m1 " in said and ", m2 " in said
    # tiny has one budget; the report names the budget and what the service trained with
    assert "Training budget `fast`" in report
    assert "re-training at most 3 epochs per mission (patience 2)" in report
    for mission in (1, 2):
        for layer in ("semantics", "uncertainty", "coverage"):
            picture = result.report.parent / "maps" / f"mission{mission}-{layer}.png"
            assert picture.read_bytes().startswith(b"\x89PNG")
        # the report shows one figure per mission: the maps with their keys and the truth
        assert f"(maps/mission{mission}-maps.png)" in report
        assert (result.report.parent / "maps" / f"mission{mission}-maps.png").stat().st_size
    assert "uncertainty: mutual information of the MC-dropout samples, in nats" in report
    assert (result.report.parent / "miou.png").stat().st_size > 1000


@pytest.mark.slow
def test_a_bench_world_pretrained_on_oblique_views_starts_with_a_new_head(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The benchmark's zero-shot start through the real service: the simulator uploads its
    oblique street-taxonomy set with its class table over REST, and version 0 is the
    pretrained network with every area head row re-initialised."""
    monkeypatch.setenv("IPP_CACHE_DIR", str(tmp_path / "cache"))
    config = tmp_path / "bench.yaml"
    config.write_text("world_style: bench\npretraining_view: oblique\n")
    result = run_demo(resolve_profile("tiny", config=config, missions=1), tmp_path / "out")
    assert [r.status for r in result.rows] == ["done"]
    engine = make_engine(f"sqlite:///{tmp_path / 'out' / 'data' / 'ipp.sqlite3'}")
    with make_sessionmaker(engine)() as session:
        pretrain = session.scalars(select(Job).where(Job.kind == "pretrain")).one()
    engine.dispose()
    assert pretrain.status == "succeeded"
    classes = pretrain.result["classes"]
    assert classes["mapped"] == {} and len(classes["reinitialised"]) == 6
    assert "sky" in classes["unused"]
    assert "synthetic bench style" in result.report.read_text()
