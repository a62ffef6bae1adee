"""The history plot: the pretrained model is mission 0, each panel plots the rows' values."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

from service.core.schemas import HistoryRow
import numpy as np

from service.learning.plots import history_figure, mission_axis, plot_history


def _row(mission: int | None, miou: float, pseudo: int = 0) -> HistoryRow:
    now = dt.datetime.now(dt.UTC)
    return HistoryRow(
        mission_id=mission, mission_index=mission, model_version=mission or 0, miou=miou,
        accuracy=miou, per_class_iou={}, human_pixels=100 * (mission or 0), pseudo_pixels=pseudo,
        human_images=0, pseudo_images=0, waypoint_frames=0, mission_started_at=None,
        mission_completed_at=None, evaluated_at=now,
    )


def test_pretrained_row_is_mission_zero(tmp_path: Path) -> None:
    rows = [_row(None, 0.3), _row(1, 0.5), _row(2, 0.6)]
    assert mission_axis(rows) == [0, 1, 2]
    plot_history(rows, tmp_path / "miou.png")
    assert (tmp_path / "miou.png").read_bytes().startswith(b"\x89PNG")


def test_each_panel_plots_the_rows_values() -> None:
    rows = [_row(None, 0.3), _row(1, 0.5, pseudo=40), _row(2, 0.6, pseudo=90)]
    fig = history_figure(rows)
    by_mission, by_pixels = fig.axes
    (line,) = by_mission.get_lines()
    np.testing.assert_allclose(line.get_xdata(), [0, 1, 2])
    np.testing.assert_allclose(line.get_ydata(), [30.0, 50.0, 60.0])  # percent
    assert "mIoU" in by_mission.get_ylabel() and "mission" in by_mission.get_xlabel()
    human, both = by_pixels.get_lines()
    np.testing.assert_allclose(human.get_xdata(), [0, 100, 200])
    np.testing.assert_allclose(both.get_xdata(), [0, 140, 290])
    np.testing.assert_allclose(both.get_ydata(), [30.0, 50.0, 60.0])
    assert [t.get_text() for t in by_pixels.get_legend().get_texts()] == [
        "human pixels",
        "human + pseudo pixels",
    ]
