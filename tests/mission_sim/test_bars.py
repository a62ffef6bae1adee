"""Progress bars print plain lines where no terminal draws them (a log file, CI)."""

from __future__ import annotations

import io

from rich.console import Console
from rich.progress import TextColumn

from mission_sim.bars import Progress


def _console(terminal: bool) -> tuple[Console, io.StringIO]:
    out = io.StringIO()
    return Console(file=out, force_terminal=terminal, width=120), out


def test_a_log_gets_the_first_update_then_every_every_s_and_the_end() -> None:
    console, out = _console(terminal=False)
    with Progress(TextColumn("{task.description}"), console=console, every_s=3600) as bars:
        task = bars.add_task("[bold]flight[/bold]", total=10, info="")
        bars.update(task, completed=1, info="seq [1] waypoint")
        bars.update(task, completed=2)  # within every_s: no line
        bars.advance(task, 3)
        bars.update(task, completed=10, info="done")  # finished: a line
        bars.update(task, completed=10, info="again")  # said already
        lines_before_stop = out.getvalue().splitlines()
    assert len(lines_before_stop) == 2
    first, last = lines_before_stop
    assert first.startswith("flight 1/10 seq [1] waypoint (0:0")  # markup gone, brackets kept
    assert last.startswith("flight 10/10 done (0:0")
    # Stopping prints nothing more: no second line for the finished task, no rich drawing.
    assert out.getvalue().splitlines() == lines_before_stop


def test_an_unfinished_task_says_where_it_ended_when_the_display_stops() -> None:
    console, out = _console(terminal=False)
    with Progress(console=console, every_s=3600) as bars:
        task = bars.add_task("training", total=None, info="")
        bars.update(task, info="epoch 1")
        bars.update(task, info="epoch 7, val mIoU 41 %")
        assert len(out.getvalue().splitlines()) == 1
    lines = out.getvalue().splitlines()
    assert len(lines) == 2
    assert lines[1].startswith("training epoch 7, val mIoU 41 % (0:0")


def test_every_update_prints_with_every_s_zero_and_the_count_is_not_repeated() -> None:
    console, out = _console(terminal=False)
    with Progress(console=console, every_s=0, line_prefix="pretraining") as bars:
        task = bars.add_task("queued", total=None)
        bars.update(task, description="running")
        bars.update(task, total=400, completed=12, description="step 12/400, 9 min left")
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("pretraining running (0:0")
    assert lines[1].startswith("pretraining step 12/400, 9 min left (0:0")  # no second 12/400


def test_a_terminal_gets_rich_bars_and_no_plain_lines() -> None:
    console, out = _console(terminal=True)
    with Progress(TextColumn("{task.description}"), console=console, every_s=0) as bars:
        task = bars.add_task("flight", total=4)
        bars.update(task, completed=2, info="x")
        bars.update(task, completed=4)
    assert "flight" in out.getvalue()
    assert "(0:0" not in out.getvalue()
