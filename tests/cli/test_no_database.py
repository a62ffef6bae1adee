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
