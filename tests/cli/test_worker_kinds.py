"""`ipp worker --kinds`: a worker that claims only some job kinds (`ipp serve` runs one for
completions beside its worker of every kind); a kind that does not exist is refused, naming
it and the kinds there are."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from service.cli import app
from service.core import queue
from service.core.db import make_engine, make_sessionmaker, unit_of_work
from service.core.lifecycle import JOB_KINDS
from service.core.migrate import upgrade
from service.core.models import Job
from service.jobs.tasks import HANDLERS
from tests.support.seed import seed_labelled_area


def test_every_job_kind_has_its_handler() -> None:
    assert set(JOB_KINDS) == set(HANDLERS)


@pytest.mark.parametrize("kinds", ["complete,train_maps", ",", "Complete"])
def test_an_unknown_kind_is_refused_by_name(
    kinds: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("IPP_DATA_DIR", str(tmp_path))
    result = CliRunner().invoke(app, ["worker", "--kinds", kinds], terminal_width=200)
    assert result.exit_code == 2, result.output
    said = " ".join(result.output.split())
    assert f"--kinds {kinds!r}" in said
    assert "the kinds are complete, train, rebuild_maps, pretrain" in said
    assert not (tmp_path / "ipp.sqlite3").exists()


def test_a_worker_of_one_kind_leaves_the_others_queued(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("IPP_DATA_DIR", str(tmp_path))
    url = f"sqlite:///{tmp_path / 'ipp.sqlite3'}"
    upgrade(url)
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    with unit_of_work(sessions) as session:
        seeded = seed_labelled_area(session, frames=1, queries=5)
        train = queue.enqueue(session, kind="train", environment_id=seeded.env_id).id
    result = CliRunner().invoke(
        app, ["worker", "--kinds", "complete,pretrain", "--idle-exit", "0.5"]
    )
    assert result.exit_code == 0, result.output
    assert "ran 0 job(s)" in result.output
    with sessions() as session:
        assert session.scalars(select(Job.status).where(Job.id == train)).all() == ["queued"]
    engine.dispose()
