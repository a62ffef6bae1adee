"""``runs.csv``: one row per run and mission (mission 0 is the pretrained model).

Columns, in order: the run (``run_id``, ``config_id``, the axes, ``world_seed``, ``repeat``),
the mission (``mission``, ``model_version``, ``waypoint_frames`` and ``in_between_frames`` of
that mission, ``waypoint_frames_total`` over all missions so far), the labels used by the
model trained after it (``human_pixels``, ``pseudo_pixels``, cumulative as the service counts
them; ``alpha_px``: human pixels asked per image), ``labelled_share``, the evaluation
(``miou`` with ``miou_ci_low``/``miou_ci_high`` where the service reports a bootstrap
interval, ``accuracy``, ``iou_<class>`` per real class: blank where the class is in neither
the test labels nor the predictions), and the wall time (``mission_wall_s``: mission created
to model evaluated; ``run_wall_s``: the whole run, pretraining included), and ``code``, the
commit the run flew (``provenance.code_version``; blank for runs that did not record it).

``labelled_share`` = human pixels / (waypoint frames flown so far × camera_px²): the share of
the pixels of every image sent to the annotators that a human labelled (1.0 for ``dense``
less void; α / camera_px² for a sparse strategy).
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from mission_sim.study.config import AXES
from mission_sim.study.rundir import RunRecord, write_atomically

__all__ = ["Row", "class_columns", "rows_for", "write_runs_csv"]

Row = dict[str, Any]


def _latest_by_mission(history: Sequence[dict[str, Any]]) -> dict[int, dict[str, Any]]:
    # Ordered by evaluation id: a retried training's later evaluation wins.
    latest: dict[int, dict[str, Any]] = {}
    for h in history:
        latest[int(h["mission_index"] or 0)] = h
    return dict(sorted(latest.items()))


def _ci(h: dict[str, Any]) -> tuple[float | None, float | None]:
    """The bootstrap interval of the mIoU, in whichever shape the history row carries it."""
    if h.get("miou_ci_low") is not None and h.get("miou_ci_high") is not None:
        return float(h["miou_ci_low"]), float(h["miou_ci_high"])
    ci = h.get("miou_ci")
    if isinstance(ci, dict) and ci.get("low") is not None and ci.get("high") is not None:
        return float(ci["low"]), float(ci["high"])
    if isinstance(ci, list | tuple) and len(ci) == 2 and None not in ci:
        return float(ci[0]), float(ci[1])
    return None, None


def _seconds_between(start: str | None, end: str | None) -> float | None:
    if not start or not end:
        return None
    return (dt.datetime.fromisoformat(end) - dt.datetime.fromisoformat(start)).total_seconds()


def class_columns(records: Iterable[RunRecord]) -> list[tuple[str, str]]:
    """(class id, column name) for every real class the runs' areas name, by class id
    (void is not among them: the areas' class names leave it out)."""
    names: dict[str, str] = {}
    for record in records:
        names.update(record.class_names)
    return [(cid, f"iou_{_column(names[cid])}") for cid in sorted(names, key=int)]


def _column(name: str) -> str:
    """A class name as a CSV column suffix: "low vegetation" -> "low_vegetation"."""
    return re.sub(r"[^A-Za-z0-9]+", "_", name).strip("_").lower()


def rows_for(record: RunRecord, classes: Sequence[tuple[str, str]]) -> list[Row]:
    frames = {int(c["mission_index"]): c for c in record.campaign}
    rows: list[Row] = []
    waypoint_total = 0
    for mission, h in _latest_by_mission(record.history).items():
        waypoints = int(h.get("waypoint_frames") or 0)
        waypoint_total += waypoints
        shown = waypoint_total * record.camera_px**2
        low, high = _ci(h)
        per_class = h.get("per_class_iou") or {}
        row: Row = {"run_id": record.run_id, "config_id": record.config_id}
        row.update({k: v for k, v in record.axes.items()})
        row.update(
            {
                "world_seed": record.world_seed,
                "repeat": record.repeat,
                "mission": mission,
                "model_version": h.get("model_version"),
                "waypoint_frames": waypoints,
                "in_between_frames": frames.get(mission, {}).get("in_between_frames", 0),
                "waypoint_frames_total": waypoint_total,
                "alpha_px": record.alpha_px,
                "human_pixels": int(h["human_pixels"]),
                "pseudo_pixels": int(h["pseudo_pixels"]),
                "labelled_share": int(h["human_pixels"]) / shown if shown else 0.0,
                "miou": float(h["miou"]),
                "miou_ci_low": low,
                "miou_ci_high": high,
                "accuracy": float(h["accuracy"]),
            }
        )
        for cid, column in classes:
            value = per_class.get(cid)
            row[column] = None if value is None else float(value)
        row["mission_wall_s"] = _seconds_between(h.get("mission_started_at"), h.get("evaluated_at"))
        row["run_wall_s"] = record.seconds
        row["code"] = record.code
        rows.append(row)
    return rows


def columns(axes: Sequence[str], classes: Sequence[tuple[str, str]]) -> list[str]:
    return [
        "run_id",
        "config_id",
        *axes,
        "world_seed",
        "repeat",
        "mission",
        "model_version",
        "waypoint_frames",
        "in_between_frames",
        "waypoint_frames_total",
        "alpha_px",
        "human_pixels",
        "pseudo_pixels",
        "labelled_share",
        "miou",
        "miou_ci_low",
        "miou_ci_high",
        "accuracy",
        *(column for _cid, column in classes),
        "mission_wall_s",
        "run_wall_s",
        "code",
    ]


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def write_runs_csv(
    path: Path, records: Sequence[RunRecord], extra_axes: Sequence[str] = ()
) -> list[Row]:
    """Write runs.csv (atomically) and return its rows."""
    classes = class_columns(records)
    header = columns([*AXES, *extra_axes], classes)
    rows = [row for record in records for row in rows_for(record, classes)]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=header, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _cell(row.get(k)) for k in header})
    write_atomically(path, buffer.getvalue())
    return rows
