"""The simulated vehicle against a real server on loopback: what the server stores, retries
with the same seq after a lost answer or a 503, and a 4xx that stops the flight."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from sqlalchemy import select
from starlette.types import ASGIApp, Receive, Scope, Send

from mission_sim.camera import Camera
from mission_sim.client import GroundStation, Pose, ServiceError
from mission_sim.vehicle import (
    FlightEvent,
    FlightLog,
    FlightRefused,
    MissionSpec,
    encode_png,
    fly_mission,
)
from mission_sim.world import World, generate_world
from service.core.models import Frame
from tests.support.servers import LiveServer, live_server

# One image pixel is one world cell: 48 px over 2 * 14.4 m * tan(45°) = 28.8 m = 48 cells.
RES = 0.6
CAMERA_PX = 48
ALTITUDE = CAMERA_PX * RES / (2 * math.tan(math.radians(45)))
SPACING = 9.0
SPEC = MissionSpec(
    budget_s=60.0,
    altitude_m=ALTITUDE,
    camera_px=CAMERA_PX,
    capture_spacing_m=SPACING,
    step_px=24,
    human_alpha=20,
    seed=5,
)


class FaultInjector:
    """ASGI middleware that answers the next ``frame_503s`` frame uploads with a 503 before
    the app sees them (a proxy or a restarting server would)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self.frame_503s = 0
        self.injected = 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        is_upload = (
            scope["type"] == "http"
            and scope["method"] == "POST"
            and scope["path"].endswith("/frames")
        )
        if not (is_upload and self.frame_503s > 0):
            await self.app(scope, receive, send)
            return
        self.frame_503s -= 1
        self.injected += 1
        while (await receive()).get("more_body", False):
            pass  # drain the body so the connection stays usable
        body = b'{"error":"ServiceUnavailable","detail":"injected by the test"}'
        await send(
            {
                "type": "http.response.start",
                "status": 503,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


class DropResponseOnce(httpx.BaseTransport):
    """Sends the ``nth`` frame upload to the server, then loses its answer (ReadError), as a
    radio link that drops after the server stored the frame."""

    def __init__(self, nth: int) -> None:
        self.inner = httpx.HTTPTransport()
        self.nth, self.uploads = nth, 0
        self.statuses: list[int] = []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = self.inner.handle_request(request)
        if request.method == "POST" and request.url.path.endswith("/frames"):
            response.read()
            self.statuses.append(response.status_code)
            self.uploads += 1
            if self.uploads == self.nth:
                response.close()
                raise httpx.ReadError("connection dropped after the request was sent")
        return response

    def close(self) -> None:
        self.inner.close()


@pytest.fixture(scope="module")
def world() -> World:
    return generate_world(size=192, seed=3, resolution_m=RES)


@pytest.fixture(scope="module")
def faults() -> list[FaultInjector]:
    return []


@pytest.fixture(scope="module")
def server(
    tmp_path_factory: pytest.TempPathFactory, faults: list[FaultInjector]
) -> Iterator[LiveServer]:
    def wrap(app: ASGIApp) -> ASGIApp:
        faults.append(FaultInjector(app))
        return faults[-1]

    with live_server(tmp_path_factory.mktemp("vehicle"), wrap=wrap) as live:
        yield live


def new_env(server: LiveServer, world: World, name: str) -> int:
    with GroundStation(server.base_url, server.token("operator")) as operator:
        env = operator.create_environment(
            name=name, width_m=world.width_m, height_m=world.height_m, resolution_m=RES
        )
    return int(env["id"])


def stored_frames(server: LiveServer, mission_id: int) -> list[Frame]:
    with server.session() as session:
        return list(
            session.scalars(select(Frame).where(Frame.mission_id == mission_id).order_by(Frame.seq))
        )


def window_rgb(world: World, pose: Pose) -> np.ndarray:
    """The world's pixels under a pose, by the README's Conventions (independent of mission_sim)."""
    side = round(2 * pose.z * math.tan(math.radians(45)) / RES)
    col0 = round(pose.x / RES - side / 2)
    row0 = round(pose.y / RES - side / 2)
    assert row0 >= 0 and col0 >= 0
    assert row0 + side <= world.height and col0 + side <= world.width
    return world.rgb[row0 : row0 + side, col0 : col0 + side]


def decode(png: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]


def check_flight_as_stored(server: LiveServer, world: World, log: FlightLog) -> list[Frame]:
    frames = stored_frames(server, log.mission_id)
    # One frame per seq, numbered 0..n-1 without gaps, as many as the vehicle flew.
    assert [f.seq for f in frames] == list(range(len(frames)))
    assert len(frames) == log.frames
    assert sum(f.kind == "waypoint" for f in frames) == log.waypoint_frames
    first = frames[0]
    assert first.kind == "waypoint"
    assert (first.x, first.y, first.z) == (log.start_pose.x, log.start_pose.y, log.start_pose.z)
    # The waypoint frames are the start pose and then the granted waypoints, in order.
    waypoints = [Pose(f.x, f.y, f.z) for f in frames if f.kind == "waypoint"]
    assert waypoints == [log.start_pose, *log.waypoints]
    # Each frame shows the world under the pose it was uploaded with.
    for f in frames:
        assert np.array_equal(decode(f.image_png), window_rgb(world, Pose(f.x, f.y, f.z)))
    return frames


def test_flight_spacing_and_seq_numbering(server: LiveServer, world: World) -> None:
    env_id = new_env(server, world, "spacing")
    events: list[FlightEvent] = []
    with GroundStation(server.base_url, server.token("vehicle")) as vehicle:
        log = fly_mission(vehicle, env_id, world, SPEC, progress=events.append)
        mission = vehicle.get_mission(log.mission_id)

    assert len(log.waypoints) >= 2, "the budget should allow a few hops"
    assert log.in_between_frames > 0
    assert [e.seq for e in events] == list(range(log.frames))
    assert mission["status"] in ("labelling", "training")
    assert [Pose.from_json(p) for p in mission["waypoints"]] == log.waypoints
    assert mission["frames"] == log.frames
    assert log.budget_used_s == pytest.approx(mission["budget_used_s"])
    assert 0 < log.budget_used_s <= SPEC.budget_s

    frames = check_flight_as_stored(server, world, log)
    # Between two waypoint frames: the in-between frames of that hop, on the straight
    # segment at SPACING, 2*SPACING, ... from its start, the end points excluded.
    hops: list[tuple[Frame, list[Frame], Frame]] = []
    start, between = frames[0], []
    for f in frames[1:]:
        if f.kind == "waypoint":
            hops.append((start, between, f))
            start, between = f, []
        else:
            between.append(f)
    assert not between, "the flight must end on a waypoint frame"
    assert len(hops) == len(log.waypoints)
    for a, inner, b in hops:
        length = math.hypot(b.x - a.x, b.y - a.y)
        assert len(inner) == math.ceil(length / SPACING) - 1
        for k, f in enumerate(inner, start=1):
            t = k * SPACING / length
            assert f.x == pytest.approx(a.x + t * (b.x - a.x), abs=1e-6)
            assert f.y == pytest.approx(a.y + t * (b.y - a.y), abs=1e-6)
            assert f.z == pytest.approx(b.z)


def test_a_mission_an_operator_started_is_flown_as_it_was_made(
    server: LiveServer, world: World
) -> None:
    env_id = new_env(server, world, "console-started")
    with GroundStation(server.base_url, server.token("operator")) as operator:
        # Started in the console (over REST): its own budget and spacing, not the vehicle's.
        made = operator.create_mission(
            env_id, {**SPEC.to_json(), "budget_s": 45.0, "capture_spacing_m": 6.0}
        )
    other_env = new_env(server, world, "console-other")
    spec = dataclasses.replace(SPEC, budget_s=500.0, capture_spacing_m=50.0)
    with GroundStation(server.base_url, server.token("vehicle")) as vehicle:
        with pytest.raises(FlightRefused, match="belongs to environment"):
            fly_mission(vehicle, other_env, world, spec, mission_id=made["id"])
        log = fly_mission(vehicle, env_id, world, spec, mission_id=made["id"])
        mission = vehicle.get_mission(made["id"])
        # Flown once: a second vehicle run on it is refused, naming what to do instead.
        with pytest.raises(FlightRefused, match="only a flying mission can be flown"):
            fly_mission(vehicle, env_id, world, spec, mission_id=made["id"])
    assert log.mission_id == made["id"] and log.budget_s == 45.0
    assert 0 < log.budget_used_s <= 45.0
    assert mission["status"] in ("labelling", "training")
    # The planner's reason is the mission's, as the console shows it.
    assert log.done_reason is not None and mission["end_reason"] == log.done_reason
    frames = check_flight_as_stored(server, world, log)
    first_hop = [f for f in frames[1:] if f.kind == "in_between"]
    assert first_hop, "6 m spacing puts in-between frames on every hop"
    gap = math.hypot(first_hop[0].x - frames[0].x, first_hop[0].y - frames[0].y)
    assert gap == pytest.approx(6.0, abs=1e-6)


def test_a_mission_flown_elsewhere_is_not_resumed_but_can_be_aborted(
    server: LiveServer, world: World
) -> None:
    env_id = new_env(server, world, "half-flown")
    with GroundStation(server.base_url, server.token("vehicle")) as vehicle:
        made = vehicle.create_mission(env_id, SPEC.to_json())
        start = Pose.from_json(made["start_pose"])
        rgb, _ = Camera(CAMERA_PX, 45.0).capture(world, start.x, start.y, start.z)
        vehicle.upload_frame(
            made["id"], image_png=encode_png(rgb), seq=0, kind="waypoint", pose=start
        )
        with pytest.raises(FlightRefused, match=r"1 frame\(s\) already.*complete or abort"):
            fly_mission(vehicle, env_id, world, SPEC, mission_id=made["id"])
        aborted = vehicle.abort_mission(made["id"])
    assert aborted["status"] == "aborted"
    assert aborted["end_reason"].startswith("aborted by vehicle")


def test_lost_answer_is_retried_with_the_same_seq(server: LiveServer, world: World) -> None:
    env_id = new_env(server, world, "dropped")
    transport = DropResponseOnce(nth=3)
    client = GroundStation(
        server.base_url, server.token("vehicle"), transport=transport, backoff_s=0.01
    )
    with client:
        log = fly_mission(client, env_id, world, SPEC)

    # The third upload was stored, its answer lost; the repeat found it stored (200).
    assert transport.statuses[:4] == [201, 201, 201, 200]
    assert all(s == 201 for s in transport.statuses[4:])
    assert log.retries == 1
    assert len(log.waypoints) >= 2, "the flight went on after the retry"
    check_flight_as_stored(server, world, log)


def test_503_is_retried_with_the_same_seq(
    server: LiveServer, world: World, faults: list[FaultInjector]
) -> None:
    env_id = new_env(server, world, "unavailable")
    injector = faults[0]
    injector.frame_503s, injector.injected = 0, 0
    armed = False

    def arm(event: FlightEvent) -> None:
        nonlocal armed
        if event.seq == 1 and not armed:  # the upload of seq 2 meets two 503s
            injector.frame_503s, armed = 2, True

    with GroundStation(server.base_url, server.token("vehicle"), backoff_s=0.01) as client:
        log = fly_mission(client, env_id, world, SPEC, progress=arm)

    assert injector.injected == 2
    assert log.retries == 2
    check_flight_as_stored(server, world, log)


def test_4xx_stops_the_flight_with_the_services_message(server: LiveServer, world: World) -> None:
    env_id = new_env(server, world, "refused")
    operator = GroundStation(server.base_url, server.token("operator"))
    vehicle = GroundStation(server.base_url, server.token("vehicle"))
    mission_ids: list[int] = []

    def operator_ends_it(event: FlightEvent) -> None:
        # The operator completes the mission behind the vehicle's back after seq 1.
        mission_ids.append(event.mission_id)
        if event.seq == 1:
            operator.complete_mission(event.mission_id)

    with operator, vehicle, pytest.raises(ServiceError) as refused:
        fly_mission(vehicle, env_id, world, SPEC, progress=operator_ends_it)

    assert refused.value.status == 409
    assert refused.value.error == "Conflict"
    assert "'labelling'" in refused.value.detail  # the service's own words
    assert f"Mission {mission_ids[0]}" in refused.value.detail
    assert any("stopped after 2 frame(s)" in note for note in refused.value.__notes__)
    assert [f.seq for f in stored_frames(server, mission_ids[0])] == [0, 1]


def test_refused_mission_raises_before_flying(server: LiveServer, world: World) -> None:
    env_id = new_env(server, world, "too-high")
    too_high = MissionSpec(budget_s=60.0, altitude_m=200.0, camera_px=CAMERA_PX)
    with GroundStation(server.base_url, server.token("vehicle")) as vehicle:
        with pytest.raises(ServiceError) as refused:
            fly_mission(vehicle, env_id, world, too_high)
        assert refused.value.status == 422
        assert "altitude_m=200.0" in refused.value.detail
        assert "422 Unprocessable" in str(refused.value)


def test_unreachable_service_gives_up_after_bounded_retries(tmp_path: Path) -> None:
    # Nothing listens on this port: connection refused on every try.
    from mission_sim.station import free_port

    client = GroundStation(f"http://127.0.0.1:{free_port()}", "t", retries=3, backoff_s=0.001)
    with client, pytest.raises(httpx.ConnectError):
        client.get_environment(1)
    assert client.retried == 3
