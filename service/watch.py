"""``ipp watch ENV``: follow an area's events (``GET /events``) in the terminal.

One line per event (time, kind, a short summary), progress bars for labelling (answered of
the queries, per mission) and training (epochs, per job), and a reconnection with
``Last-Event-ID`` after a dropped connection, so nothing is missed or printed twice.
``once`` prints what is there (the JSON pages) and returns.
"""

from __future__ import annotations

import datetime as dt
import json
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import httpx
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn

RECONNECT_S = (0.5, 1.0, 2.0, 5.0)  # waits before the reconnections after a dropped stream


class WatchError(Exception):
    """The service refused (a 4xx names why): no point in reconnecting."""


def parse_sse(lines: Iterable[str]) -> Iterator[dict[str, Any]]:
    """The events of a server-sent event stream (comments and ``retry`` skipped)."""
    data: list[str] = []
    for line in lines:
        if line == "":
            if data:
                event: dict[str, Any] = json.loads("\n".join(data))
                yield event
            data = []
        elif line.startswith("data:"):
            data.append(line[5:].removeprefix(" "))


def _pose(pose: dict[str, float]) -> str:
    return f"({pose['x']:.1f}, {pose['y']:.1f}, {pose['z']:.1f})"


# Where an event names a model version by its id (the rest carry its number too).
VERSION_ID_KEYS = (
    "map_version",
    "model_version_id",
    "previous_model_version_id",
    "current_model_version_id",
)


def _model(version_id: int | None, versions: Mapping[int, int]) -> str:
    """A model version as the console names it (v3), by its id."""
    if version_id is None:
        return "the initial model"
    number = versions.get(version_id)
    return f"v{number}" if number is not None else f"model version id {version_id}"


def _miou(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f} %"


def summary(event: dict[str, Any], versions: Mapping[int, int] | None = None) -> str:
    """One line about an event; ``versions`` maps model version ids to their numbers."""
    kind, d = event["kind"], event["data"]
    versions = versions or {}
    job = f"job {d.get('job_id')} ({d.get('job_kind')})"
    if kind == "frame.stored":
        return (
            f"mission {d['mission_id']}: frame {d['frame_id']} (seq {d['seq']}, {d['frame_kind']})"
        )
    if kind == "frame.fused":
        ids = d["frame_ids"]
        which = f"frame {ids[0]}" if len(ids) == 1 else f"frames {ids[0]}..{ids[-1]}"
        return (
            f"mission {d['mission_id']}: {which} fused with "
            f"{_model(d.get('map_version'), versions)}"
        )
    if kind == "waypoint.planned":
        if d.get("done"):
            return f"mission {d['mission_id']}: no next waypoint ({d['budget_left_s']:.1f} s left)"
        return (
            f"mission {d['mission_id']}: next waypoint {_pose(d['pose'])} in {d['eta_s']:.1f} s,"
            f" {d['budget_left_s']:.1f} s left"
        )
    if kind == "mission.status":
        return f"mission {d['mission_id']} is {d['status']}"
    if kind == "tasks.created":
        return f"mission {d['mission_id']}: {d['tasks']} labelling tasks, {d['queries']} queries"
    if kind == "labeling.progress":
        return (
            f"mission {d['mission_id']}: {d['answered']}/{d['total']} queries answered, "
            f"{d['tasks_done']}/{d['tasks']} tasks done"
        )
    if kind == "job.queued":
        return f"{job} queued" + (" again" if d.get("retry") else "")
    if kind == "job.started":
        return f"{job} started (attempt {d.get('attempt')})"
    if kind == "job.epoch":
        of = f"/{d['epochs']}" if d.get("epochs") else ""
        at = f"epoch {d['epoch'] + 1}{of}"
        if d.get("step") is not None and d.get("max_steps"):  # pretraining counts steps
            at = f"step {d['step']}/{d['max_steps']} ({at})"
        return f"job {d['job_id']}: {at}, val mIoU {_miou(d.get('val_miou'))}"
    if kind in ("job.finished", "job.failed", "job.cancelled"):
        said = kind.split(".")[1]
        return f"{job} {said}" + (f": {d['error']}" if d.get("error") else "")
    if kind == "model.promoted":
        by = f" by job {d['job_id']}" if d.get("job_id") is not None else ""
        return f"v{d['version']} is current (promoted{by}), val mIoU {_miou(d.get('val_miou'))}"
    if kind == "model.activated":
        before = d.get("previous_model_version_id")
        was = "no model" if before is None else _model(before, versions)
        how = "rolled back from" if d.get("reason") == "rollback" else "activated; was"
        return (
            f"v{d['version']} is current: {how} {was} by an operator; the maps are rebuilt "
            f"with it (job {d['job_id']})"
        )
    if kind == "maps.rebuilt":
        model = _model(d.get("model_version_id"), versions)
        return f"maps rebuilt with {model} (job {d['job_id']})"
    if kind == "maps.superseded":
        return (
            f"rebuild with {_model(d.get('model_version_id'), versions)} dropped: "
            f"{_model(d.get('current_model_version_id'), versions)} is current "
            f"(job {d['job_id']})"
        )
    return json.dumps(d)


def line(event: dict[str, Any], versions: Mapping[int, int] | None = None) -> str:
    at = dt.datetime.fromisoformat(event["created_at"]).astimezone().strftime("%H:%M:%S")
    return f"{at}  {event['kind']:<18} {summary(event, versions)}"


def _now() -> str:
    return dt.datetime.now().astimezone().strftime("%H:%M:%S")


@dataclass
class Bars:
    """Labelling (per mission) and training (per job) progress bars."""

    progress: Progress
    labelling: dict[int, TaskID] = field(default_factory=dict)
    training: dict[int, TaskID] = field(default_factory=dict)

    def update(self, event: dict[str, Any]) -> None:
        kind, d = event["kind"], event["data"]
        if kind == "labeling.progress":
            task = self.labelling.get(d["mission_id"])
            if task is None:
                task = self.progress.add_task(f"labelling mission {d['mission_id']}")
                self.labelling[d["mission_id"]] = task
            self.progress.update(task, completed=d["answered"], total=d["total"] or None)
        elif kind == "mission.status" and d["status"] != "labelling":
            task = self.labelling.pop(d["mission_id"], None)
            if task is not None:
                self.progress.remove_task(task)
        elif kind == "job.epoch":
            task = self.training.get(d["job_id"])
            if task is None:
                what = "pretraining" if d.get("job_kind") == "pretrain" else "training"
                task = self.progress.add_task(f"{what} job {d['job_id']}")
                self.training[d["job_id"]] = task
            self.progress.update(task, completed=d["epoch"] + 1, total=d.get("epochs"))
        elif kind in ("job.finished", "job.failed", "job.cancelled"):
            task = self.training.pop(d["job_id"], None)
            if task is not None:
                self.progress.remove_task(task)


@dataclass
class Watcher:
    url: str
    token: str
    environment_id: int
    console: Console
    after: int = 0  # the last event id seen
    client: httpx.Client = field(init=False)
    versions: dict[int, int] = field(default_factory=dict)  # model version id -> number
    asked: set[int] = field(default_factory=set)  # ids looked up in the area's versions

    def __post_init__(self) -> None:
        self.client = httpx.Client(
            base_url=self.url.rstrip("/"),
            headers={"Authorization": f"Bearer {self.token}"},
            # The stream sends a keepalive every 15 s: a read waiting longer is a dead link.
            timeout=httpx.Timeout(10.0, read=45.0),
        )

    def close(self) -> None:
        self.client.close()

    def _params(self) -> dict[str, Any]:
        return {"environment_id": self.environment_id}

    def _check(self, response: httpx.Response) -> None:
        if 400 <= response.status_code < 500:
            response.read()
            try:
                body = response.json()
                said = f"{body['error']}: {body['detail']}"
            except (ValueError, KeyError, TypeError):
                said = response.text[:200]
            raise WatchError(f"{response.status_code} {said}")
        response.raise_for_status()

    def _line(self, event: dict[str, Any]) -> str:
        """The event's line, its model versions named by number (v3), not by id."""
        d = event["data"]
        if event["kind"] in ("model.promoted", "model.activated"):
            self.versions[d["model_version_id"]] = d["version"]
        unknown = {d[k] for k in VERSION_ID_KEYS if d.get(k) is not None} - set(self.versions)
        if unknown - self.asked:
            self.asked |= unknown  # asked once: an id the area does not list stays an id
            self._learn_versions()
        return line(event, self.versions)

    def _learn_versions(self) -> None:
        """Read the area's versions (an event before ``--after`` promoted them)."""
        try:
            response = self.client.get(
                f"/environments/{self.environment_id}/model-versions", params={"limit": 1000}
            )
        except httpx.TransportError:
            return  # named by id this once; the stream's own error follows
        if response.status_code == 200:
            self.versions.update({v["id"]: v["version"] for v in response.json()})

    def once(self) -> int:
        """Print every event after ``after`` (JSON pages) and return how many."""
        printed = 0
        while True:
            response = self.client.get(
                "/events", params={**self._params(), "after": self.after, "format": "json"}
            )
            self._check(response)
            page = response.json()
            for event in page["events"]:
                self.console.print(self._line(event), highlight=False, markup=False)
            printed += len(page["events"])
            done = page["last_id"] == self.after or not page["events"]
            self.after = page["last_id"]
            if done:
                return printed

    def follow(self, *, max_reconnects: int | None = None, max_events: int | None = None) -> None:
        """Print events as they come, with progress bars, until interrupted (or
        ``max_events`` were printed); a dropped connection is resumed from the last event
        seen."""
        printed = 0
        columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn())
        with Progress(*columns, console=self.console, transient=True) as progress:
            bars = Bars(progress)
            failures = 0
            lost_at: float | None = None  # when the outage began, said once

            def back() -> None:
                nonlocal lost_at
                if lost_at is not None:
                    progress.console.print(
                        f"{_now()}  connection back after {time.monotonic() - lost_at:.0f} s",
                        style="green",
                        markup=False,
                        highlight=False,
                    )
                lost_at = None

            while True:
                try:
                    for event in self._stream(on_open=back):
                        failures = 0
                        progress.console.print(self._line(event), highlight=False, markup=False)
                        bars.update(event)
                        printed += 1
                        if max_events is not None and printed >= max_events:
                            return
                except httpx.TransportError as exc:
                    reason = f"{type(exc).__name__}: {exc}"
                else:
                    reason = "the server ended the stream"
                if max_reconnects is not None and failures >= max_reconnects:
                    raise WatchError(f"gave up after {failures} reconnections ({reason})")
                wait = RECONNECT_S[min(failures, len(RECONNECT_S) - 1)]
                if lost_at is None:  # once per outage, not at every retry
                    lost_at = time.monotonic()
                    progress.console.print(
                        f"{_now()}  connection lost ({reason}); reconnecting, from event "
                        f"{self.after} on",
                        style="yellow",
                        markup=False,
                        highlight=False,
                    )
                failures += 1
                time.sleep(wait)

    def _stream(self, on_open: Callable[[], None] = lambda: None) -> Iterator[dict[str, Any]]:
        headers = {"Accept": "text/event-stream", "Last-Event-ID": str(self.after)}
        with self.client.stream("GET", "/events", params=self._params(), headers=headers) as r:
            self._check(r)
            on_open()
            for event in parse_sse(r.iter_lines()):
                self.after = int(event["id"])
                yield event
