"""The REST shapes the ground-station client parses: a pose, the planner's next waypoint and
a leased labelling task (read leniently: what a vehicle or an annotator needs is required,
the rest is kept). :mod:`mission_sim.client` re-exports them."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

JSONObject = dict[str, Any]
FrameKind = Literal["waypoint", "in_between"]


@dataclass(frozen=True)
class Pose:
    x: float
    y: float
    z: float

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Pose:
        return cls(x=float(data["x"]), y=float(data["y"]), z=float(data["z"]))

    def to_json(self) -> dict[str, float]:
        return {"x": self.x, "y": self.y, "z": self.z}


@dataclass(frozen=True)
class NextWaypoint:
    done: bool
    pose: Pose | None
    eta_s: float | None
    budget_left_s: float
    reason: str | None

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> NextWaypoint:
        pose = data.get("pose")
        done = bool(data.get("done", False)) or pose is None
        eta = data.get("eta_s")
        return cls(
            done=done,
            pose=None if done or pose is None else Pose.from_json(pose),
            eta_s=None if eta is None else float(eta),
            budget_left_s=float(data.get("budget_left_s", 0.0)),
            reason=data.get("reason"),
        )


@dataclass(frozen=True)
class LabelQuery:
    id: int
    row: int
    col: int


@dataclass(frozen=True)
class Lease:
    """A leased labelling task, parsed leniently: only what an annotator needs is required
    (the task id and frame id, the queries); the rest stays in ``raw``."""

    task_id: int
    mission_id: int | None
    frame_id: int
    kind: str  # sparse | dense
    queries: tuple[LabelQuery, ...]
    image_url: str | None
    class_ids: tuple[int, ...]
    void_id: int
    raw: JSONObject

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Lease:
        task = data.get("task", data)
        queries = data.get("queries", task.get("queries", []))
        classes = data.get("classes", task.get("classes", []))
        class_ids = tuple(int(c["id"]) if isinstance(c, Mapping) else int(c) for c in classes)
        mission = task.get("mission_id")
        return cls(
            task_id=int(task["id"]),
            mission_id=None if mission is None else int(mission),
            frame_id=int(task["frame_id"]),
            kind=str(task.get("kind", "sparse")),
            queries=tuple(
                LabelQuery(id=int(q["id"]), row=int(q["row"]), col=int(q["col"])) for q in queries
            ),
            image_url=data.get("image_url", task.get("image_url")),
            class_ids=class_ids,
            void_id=int(data.get("void_id", task.get("void_id", 0))),
            raw=dict(data),
        )
