"""The mIoU plots: against the mission and against the labelled pixels."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from service.core.schemas import HistoryRow

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def mission_axis(rows: Sequence[HistoryRow]) -> list[int]:
    """Each row's place on the mission axis: the pretrained model's row (it has no mission)
    is the starting point, mission 0."""
    return [r.mission_index if r.mission_index is not None else 0 for r in rows]


def plot_history(rows: Sequence[HistoryRow], out: Path) -> None:
    """Write :func:`history_figure` of ``rows`` to ``out`` (PNG)."""
    import matplotlib.pyplot as plt

    fig = history_figure(rows)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def history_figure(rows: Sequence[HistoryRow]) -> Figure:
    """mIoU [%] against the mission (0 = pretrained) and against the labelled pixels the model
    trained on (human, and human + pseudo), one point per row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (by_mission, by_pixels) = plt.subplots(1, 2, figsize=(10, 4))
    missions = mission_axis(rows)
    miou = [100 * r.miou for r in rows]
    by_mission.plot(missions, miou, marker="o")
    by_mission.set_xlabel("mission (0 = pretrained)")
    by_mission.set_xticks(sorted(set(missions)))
    by_mission.set_ylabel("mIoU [%]")
    by_mission.grid(alpha=0.3)
    by_pixels.plot([r.human_pixels for r in rows], miou, marker="o", label="human pixels")
    by_pixels.plot(
        [r.human_pixels + r.pseudo_pixels for r in rows],
        miou,
        marker="s",
        label="human + pseudo pixels",
    )
    by_pixels.set_xlabel("labelled pixels used for training")
    by_pixels.set_ylabel("mIoU [%]")
    by_pixels.legend()
    by_pixels.grid(alpha=0.3)
    fig.tight_layout()
    return fig
