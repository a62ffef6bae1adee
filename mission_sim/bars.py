"""Progress bars that also say where they are when nobody watches a terminal.

Rich draws a progress display only on a terminal; written to a file or a pipe (a log, CI,
``nohup``) it shows the bars once, when they stop, so a 30-minute pretraining printed nothing
until it ended. :class:`Progress` keeps rich's display on a terminal and
elsewhere prints each task's state as one plain line: on its first update, at most every
``every_s`` seconds after that, and once when it completes (or, unfinished, when the display
stops), and leaves out rich's final drawing of the bars, which an 80-column file truncates.
"""

from __future__ import annotations

import time
from typing import Any

from rich.progress import Progress as RichProgress
from rich.progress import Task, TaskID
from rich.text import Text


def task_line(task: Task, prefix: str = "") -> str:
    """``prefix description completed/total info (elapsed m:ss)``, without rich's markup; the
    count is left out where the description already says it."""
    description = Text.from_markup(task.description).plain
    parts = [prefix, description] if prefix else [description]
    count = f"{task.completed:.0f}/{task.total:.0f}" if task.total is not None else ""
    if count and count not in description:
        parts.append(count)
    info = task.fields.get("info")
    if info:
        parts.append(Text.from_markup(str(info)).plain)
    elapsed = task.elapsed or 0.0
    minutes, seconds = divmod(int(elapsed), 60)
    return " ".join(parts) + f" ({minutes}:{seconds:02d})"


class Progress(RichProgress):
    """:class:`rich.progress.Progress` that prints plain lines where it can't draw bars."""

    def __init__(
        self, *columns: Any, every_s: float = 30.0, line_prefix: str = "", **kwargs: Any
    ) -> None:
        super().__init__(*columns, **kwargs)
        self.every_s = every_s
        self.line_prefix = line_prefix  # what the columns say beside the description
        self._said_at: dict[TaskID, float] = {}  # when each task's last line was printed
        self._said_done: set[TaskID] = set()
        if not self.console.is_terminal:
            self.live.transient = True  # the lines say it all: no truncated bars at the end

    def stop(self) -> None:
        if self.console.is_terminal:
            super().stop()
            return
        for task in self.tasks:  # where each unfinished task ended up
            if task.id not in self._said_done:
                self._said_done.add(task.id)
                self._print(task)
        self.live.stop()  # without the blank line rich adds for a non-interactive console

    def update(self, task_id: TaskID, **kwargs: Any) -> None:
        super().update(task_id, **kwargs)
        if not self.console.is_terminal:
            self._say(task_id)

    def advance(self, task_id: TaskID, advance: float = 1) -> None:
        super().advance(task_id, advance)
        if not self.console.is_terminal:
            self._say(task_id)

    def _say(self, task_id: TaskID) -> None:
        task = next((t for t in self.tasks if t.id == task_id), None)
        if task is None or task_id in self._said_done:
            return
        now = time.monotonic()
        last = self._said_at.get(task_id)
        if task.finished:
            self._said_done.add(task_id)
        elif last is not None and now - last < self.every_s:
            return
        self._said_at[task_id] = now
        self._print(task)

    def _print(self, task: Task) -> None:
        self.console.print(task_line(task, self.line_prefix), markup=False, highlight=False)
