"""The simulated UAV: fly one mission against the ground station over REST (docs/design.md §2).

The vehicle knows nothing about maps or planning; it captures, uploads, and asks where to go.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt

from mission_sim.camera import Camera, in_between_points
from mission_sim.client import FrameKind, GroundStation, JSONObject, Pose
from mission_sim.world import World

__all__ = [
    "FlightEvent",
    "FlightLog",
    "FlightRefused",
    "HumanStrategy",
    "MissionSpec",
    "Planner",
    "PseudoStrategy",
    "encode_png",
    "fly_mission",
]

# The choices the service accepts (its MissionCreate); checked here so a typo fails early.
Planner = Literal["frontier", "coverage", "random"]
HumanStrategy = Literal[
    "impurity_random", "impurity_top", "uncertainty_random", "random_uncertainty", "random", "dense"
]
PseudoStrategy = Literal["uncertainty_random", "random", "dist_align", "none"]


class FlightRefused(ValueError):
    """The mission named to fly is not one this vehicle can fly (another area's, not flying,
    or flown already)."""


@dataclass(frozen=True)
class MissionSpec:
    """What the operator asks of a mission; sent as the body of ``POST .../missions``.

    Defaults are the paper's configuration (docs/design.md §6); ``None`` leaves a value to the
    service (which scales α with the camera resolution, for instance)."""

    planner: Planner = "frontier"
    budget_s: float = 1800.0
    altitude_m: float = 30.0
    camera_px: int = 400
    half_fov_deg: float = 45.0
    v_max: float = 2.0
    a_max: float = 2.0
    capture_spacing_m: float = 20.0
    human_strategy: HumanStrategy = "impurity_random"
    pseudo_strategy: PseudoStrategy = "uncertainty_random"
    seed: int = 0
    human_alpha: int | None = None
    human_beta: float | None = None
    pseudo_alpha: int | None = None
    pseudo_beta: float | None = None
    lane_spacing_m: float | None = None
    step_px: int | None = None
    c_u: float | None = None
    repeat_share: float | None = None  # None: the service's default (IPP_REPEAT_SHARE, 0)
    extra: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> JSONObject:
        body = {k: v for k, v in asdict(self).items() if k != "extra" and v is not None}
        body.update(self.extra)
        return body


@dataclass(frozen=True)
class FlightEvent:
    """One uploaded frame, for progress displays."""

    mission_id: int
    seq: int
    kind: FrameKind
    pose: Pose
    budget_s: float
    budget_left_s: float


@dataclass
class FlightLog:
    mission_id: int
    start_pose: Pose
    waypoints: list[Pose] = field(default_factory=list)  # granted waypoints, start excluded
    waypoint_frames: int = 0
    in_between_frames: int = 0
    budget_s: float = 0.0
    budget_used_s: float = 0.0
    done_reason: str | None = None
    retries: int = 0  # requests the client had to repeat (dropped connections, 5xx)
    mission: JSONObject = field(default_factory=dict)  # the record after completion

    @property
    def frames(self) -> int:
        return self.waypoint_frames + self.in_between_frames


def encode_png(image: npt.NDArray[np.uint8]) -> bytes:
    """PNG bytes of an RGB (H, W, 3) or class-id (H, W) uint8 array."""
    if image.ndim == 3:
        image = np.ascontiguousarray(image[:, :, ::-1])  # OpenCV writes BGR
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"PNG encoding failed for an array of shape {image.shape}")
    return bytes(buf.tobytes())


def fly_mission(
    client: GroundStation,
    env_id: int,
    world: World,
    mission_spec: MissionSpec,
    *,
    progress: Callable[[FlightEvent], None] | None = None,
    mission_id: int | None = None,
) -> FlightLog:
    """Create a mission (or take ``mission_id``, one an operator started, unflown), fly it
    until the planner says done, complete it; return the log. The camera and the spacing of
    the in-between frames are the mission's, as the service stored them.

    A dropped connection or a 5xx is retried by the client with the same seq and bytes; a
    4xx raises :class:`~mission_sim.client.ServiceError` with the service's message (the
    mission stays ``flying`` so an operator can inspect it)."""
    if mission_id is None:
        mission = client.create_mission(env_id, mission_spec.to_json())
    else:
        mission = _unflown(client.get_mission(mission_id), env_id)
    mission_id = int(mission["id"])
    camera = Camera(int(mission["camera_px"]), float(mission["half_fov_deg"]))
    spacing_m = float(mission["capture_spacing_m"])
    log = FlightLog(
        mission_id=mission_id,
        start_pose=Pose.from_json(mission["start_pose"]),
        budget_s=float(mission.get("budget_s", mission_spec.budget_s)),
    )
    retried_before = client.retried
    seq = 0
    budget_left = log.budget_s

    def capture(pose: Pose, kind: FrameKind) -> None:
        nonlocal seq
        rgb, _labels = camera.capture(world, pose.x, pose.y, pose.z)
        # Encoded once: a retry inside the client resends these very bytes under this seq,
        # which is what lets the service recognise it as a repeat.
        client.upload_frame(mission_id, image_png=encode_png(rgb), seq=seq, kind=kind, pose=pose)
        if kind == "waypoint":
            log.waypoint_frames += 1
        else:
            log.in_between_frames += 1
        if progress is not None:
            progress(FlightEvent(mission_id, seq, kind, pose, log.budget_s, budget_left))
        seq += 1

    try:
        # The service plans only once it has seen the start pose.
        here = log.start_pose
        capture(here, "waypoint")
        while True:
            step = client.next_waypoint(mission_id)
            budget_left = step.budget_left_s
            if step.done or step.pose is None:
                log.done_reason = step.reason
                break
            target = step.pose
            log.waypoints.append(target)
            # The altitude is constant within a mission; the segment's images take the
            # target's, so every frame of the hop sees the ground at the same scale.
            for x, y in in_between_points((here.x, here.y), (target.x, target.y), spacing_m):
                capture(Pose(float(x), float(y), target.z), "in_between")
            capture(target, "waypoint")
            here = target
        log.mission = client.complete_mission(mission_id)
    except Exception as exc:
        exc.add_note(f"mission {mission_id}: stopped after {seq} frame(s) were stored")
        raise
    finally:
        log.retries = client.retried - retried_before
    log.budget_used_s = float(log.mission.get("budget_used_s", log.budget_s - budget_left))
    return log


def _unflown(mission: JSONObject, env_id: int) -> JSONObject:
    """The mission to fly: of ``env_id``, flying, and without a frame yet (a flight that
    was started elsewhere is not resumed here)."""
    mission_id = mission["id"]
    if int(mission["environment_id"]) != env_id:
        raise FlightRefused(
            f"mission {mission_id} belongs to environment {mission['environment_id']}, not {env_id}"
        )
    if mission["status"] != "flying":
        raise FlightRefused(
            f"mission {mission_id} is {mission['status']!r}; only a flying mission can be flown"
        )
    if int(mission["frames"]) > 0:
        raise FlightRefused(
            f"mission {mission_id} has {mission['frames']} frame(s) already: a flight started "
            "elsewhere is not resumed; complete or abort it (console, or POST "
            f"/missions/{mission_id}/complete or /abort)"
        )
    return mission
