"""A wrong IPP_DATA_DIR: the `ipp` commands that read the database say in one line where
they looked and what to do (they printed a 150-line traceback, and left an empty SQLite file
behind), with exit status 2."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from service.cli import app


@pytest.mark.parametrize("args", [["history", "1"], ["pretrain", "--env", "1", "--init",
                                                     "random"], ["worker", "--max-jobs", "1"]])
def test_a_missing_database_is_one_line_and_nothing_is_made(
    args: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    wrong = tmp_path / "not-the-data-dir"
    monkeypatch.setenv("IPP_DATA_DIR", str(wrong))
    result = CliRunner().invoke(app, args, terminal_width=80)
    assert result.exit_code == 2, result.output
    assert result.output.splitlines() == [
        f"no database at {wrong / 'ipp.sqlite3'}; run `ipp db upgrade` or check IPP_DATA_DIR"
    ]
    assert not wrong.exists()


def test_an_unmigrated_file_says_so_and_an_upgraded_one_works(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("IPP_DATA_DIR", str(tmp_path))
    (tmp_path / "ipp.sqlite3").write_bytes(b"")  # e.g. made by an older probe
    result = CliRunner().invoke(app, ["history", "1"], terminal_width=80)
    assert result.exit_code == 2
    assert result.output.strip() == (
        f"no migrated database at {tmp_path / 'ipp.sqlite3'}; run `ipp db upgrade` or check "
        "IPP_DATA_DIR")
    assert CliRunner().invoke(app, ["db", "upgrade"]).exit_code == 0
    result = CliRunner().invoke(app, ["history", "1"], terminal_width=80)
    assert result.exit_code == 2 and "Environment 1 does not exist" in result.output
    assert "Traceback" not in result.output


def test_a_finished_pretraining_is_said_in_percent_not_as_a_dict(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`ipp pretrain` printed the job's result dict: test_miou 0.324 where the console says
    32.4 %."""
    from sqlalchemy.orm import Session

    from service.cli.models import _print_job
    from service.core.db import make_engine
    from service.core.models import Environment, Job
    from service.core.settings import Settings

    monkeypatch.setenv("IPP_DATA_DIR", str(tmp_path))
    assert CliRunner().invoke(app, ["db", "upgrade"]).exit_code == 0
    settings = Settings()
    engine = make_engine(settings.effective_database_url)
    with Session(engine) as session:
        env = Environment(name="a", width_m=10, height_m=10, resolution_m=1, classes=[],
                          void_id=0)
        session.add(env)
        session.flush()
        job = Job(kind="pretrain", environment_id=env.id, status="succeeded", payload={},
                  progress={}, result={"model_version": 0, "model_version_id": 1,
                                       "test_miou": 0.3241, "checkpoint": "/d/v0.ckpt"})
        session.add(job)
        session.commit()
        job_id = job.id
    engine.dispose()
    _print_job(settings, job_id)
    assert capsys.readouterr().out.strip() == (
        f"job {job_id} (pretrain): succeeded, model v0, test mIoU 32.4 %, checkpoint /d/v0.ckpt")
