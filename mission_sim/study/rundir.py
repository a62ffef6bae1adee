"""Each run's directory and its ``done.json``: the bookkeeping that makes a study resumable.

A run is finished exactly when ``runs/<run_id>/done.json`` exists; it is written atomically
(temporary file, then rename) as the run's last act. A directory without it belongs to a run
that was killed or failed midway: it is wiped and the run starts again from scratch.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict

from mission_sim.study.grid import RunSpec

__all__ = [
    "DONE",
    "RunRecord",
    "StaleRunError",
    "fresh_run_dir",
    "read_done",
    "run_dir",
    "write_atomically",
    "write_done",
]

DONE = "done.json"
# Profile fields that finished runs recorded and profiles no longer have: the budgets' old
# scaling to the machine, which studies always turned off (reference_gflops null).
RETIRED_FIELDS = frozenset({"reference_gflops", "min_budget_share"})
# Profile fields added since runs finished, with the value those runs flew with.
ADDED_FIELDS: dict[str, Any] = {"world_style": "target", "pretraining_view": "nadir"}


class StaleRunError(RuntimeError):
    """A finished run whose stored configuration differs from the study's."""


class RunRecord(BaseModel):
    """What a finished run leaves behind: its configuration and everything measured."""

    model_config = ConfigDict(extra="forbid")

    run_id: str
    config_id: str
    axes: dict[str, Any]
    world_seed: int
    repeat: int
    mission_seed: int
    profile: dict[str, Any]  # the service's profile fields the run flew with
    camera_px: int
    alpha_px: int  # human pixels asked per image (α scaled to the camera)
    seconds: float  # wall time of the whole run: world, service start, pretraining, missions
    finished_at: str
    class_names: dict[str, str]  # class id (as in per_class_iou) -> name
    history: list[dict[str, Any]]  # the area's GET /environments/{id}/history rows
    campaign: list[dict[str, Any]]  # one CampaignRow per mission, as flown
    # The code it flew (provenance.code_version: a commit, "+dirty" where the code differed
    # from it); None in runs finished before it was recorded.
    code: str | None = None


def run_dir(out: Path, run: RunSpec) -> Path:
    return out / "runs" / run.run_id


def read_done(out: Path, run: RunSpec) -> RunRecord | None:
    """The finished run's record, or None when it has not finished. Raises StaleRunError
    when it finished under another configuration (results are never silently discarded)."""
    path = run_dir(out, run) / DONE
    if not path.is_file():
        return None
    record = RunRecord.model_validate_json(path.read_text())
    wanted = run.fields
    # A field one side lacks reads as what runs flew before it (ADDED_FIELDS), else None.
    keys = (set(wanted) | set(record.profile)) - RETIRED_FIELDS
    had = {**ADDED_FIELDS, **record.profile}
    differ = sorted(k for k in keys if had.get(k) != wanted.get(k, ADDED_FIELDS.get(k)))
    if differ:
        raise StaleRunError(
            f"run {run.run_id} in {path.parent} finished with another configuration "
            f"(profile fields {differ} differ); delete that directory to redo it, or give "
            "the study another output_dir"
        )
    return record


def fresh_run_dir(out: Path, run: RunSpec) -> Path:
    """An empty directory for a run that has not finished: leftovers of a killed attempt
    are removed first."""
    directory = run_dir(out, run)
    if (directory / DONE).exists():
        raise RuntimeError(f"run {run.run_id} has finished already ({directory / DONE})")
    if directory.exists():
        shutil.rmtree(directory)
    directory.mkdir(parents=True)
    return directory


def write_atomically(path: Path, text: str) -> None:
    """Write ``text`` so that ``path`` holds either its old content or all of the new."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_done(out: Path, record: RunRecord) -> Path:
    path = out / "runs" / record.run_id / DONE
    write_atomically(path, json.dumps(record.model_dump(mode="json"), indent=1))
    return path
