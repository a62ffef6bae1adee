"""The history plot: the pretrained model is mission 0, and the file is written."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

from service.core.schemas import HistoryRow
from service.learning.plots import mission_axis, plot_history


def _row(mission: int | None, miou: float) -> HistoryRow:
    now = dt.datetime.now(dt.UTC)
    return HistoryRow(
        mission_id=mission, mission_index=mission, model_version=mission or 0, miou=miou,
        accuracy=miou, per_class_iou={}, human_pixels=100 * (mission or 0), pseudo_pixels=0,
        human_images=0, pseudo_images=0, waypoint_frames=0, mission_started_at=None,
        mission_completed_at=None, evaluated_at=now,
    )


def test_pretrained_row_is_mission_zero(tmp_path: Path) -> None:
    rows = [_row(None, 0.3), _row(1, 0.5), _row(2, 0.6)]
    assert mission_axis(rows) == [0, 1, 2]
    plot_history(rows, tmp_path / "miou.png")
    assert (tmp_path / "miou.png").read_bytes().startswith(b"\x89PNG")
