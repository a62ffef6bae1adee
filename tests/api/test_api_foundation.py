"""Environments, missions and the frame store over REST, with every refusal of issue 2.

Runs on SQLite and, when IPP_TEST_DATABASE_URL is set, on PostgreSQL (the ``client``
fixture is parametrised by backend)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from tests.support.api import TINY_ENV, TINY_MISSION, assert_error, db_state, meta, png

Headers = dict[str, str]


@pytest.fixture
def mission(client: TestClient, operator: Headers, env_id: int) -> dict[str, Any]:
    r = client.post(f"/environments/{env_id}/missions", json=TINY_MISSION, headers=operator)
    assert r.status_code == 201, r.text
    body: dict[str, Any] = r.json()
    return body


def post_frame(client: TestClient, headers: Headers, mission_id: int, image: bytes,
               meta_json: str) -> Any:
    return client.post(f"/missions/{mission_id}/frames", headers=headers,
                       files={"image": ("f.png", image, "image/png")}, data={"meta": meta_json})


def test_health_needs_no_token(client: TestClient) -> None:
    assert client.get("/health").json() == {"status": "ok"}


def test_environment_create_list_get(client: TestClient, operator: Headers, env_id: int) -> None:
    got = client.get(f"/environments/{env_id}", headers=operator).json()
    assert got["rows"] == got["cols"] == 192
    assert got["void_id"] == 0 and len(got["classes"]) == 7
    assert got["classes"][2] == {"id": 2, "name": "building", "color": [0, 0, 255]}
    assert [e["id"] for e in client.get("/environments", headers=operator).json()] == [env_id]


def test_environment_refusals(client: TestClient, operator: Headers, env_id: int,
                              db_session: Session) -> None:
    before = db_state(db_session)
    assert_error(client.post("/environments", json=TINY_ENV, headers=operator), 409, "field")
    assert_error(client.post("/environments", json={**TINY_ENV, "name": "b", "width_m": -3},
                             headers=operator), 422, "width_m", "-3")
    assert_error(client.post("/environments", json={**TINY_ENV, "name": "c", "void_id": 9},
                             headers=operator), 422, "void_id 9")
    assert_error(client.get("/environments/999", headers=operator), 404, "999")
    assert db_state(db_session) == before


def test_mission_has_start_pose_inside(client: TestClient, mission: dict[str, Any]) -> None:
    pose = mission["start_pose"]
    assert pose == {"x": 14.4, "y": 14.4, "z": 14.4}  # footprint at the top-left corner
    assert mission["status"] == "flying" and mission["budget_left_s"] == 150.0
    assert mission["human_alpha"] == round(1000 * (48 / 400) ** 2)


def test_frame_upload_is_idempotent_per_seq(
    client: TestClient, vehicle: Headers, mission: dict[str, Any]
) -> None:
    image = png(seed=1)
    first = post_frame(client, vehicle, mission["id"], image, meta(0))
    assert first.status_code == 201, first.text
    again = post_frame(client, vehicle, mission["id"], image, meta(0))
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    other = post_frame(client, vehicle, mission["id"], png(seed=2), meta(0))
    assert_error(other, 409, "seq 0")
    stored = client.get(first.json()["image_url"], headers=vehicle)
    assert stored.status_code == 200 and stored.content == image
    assert stored.headers["content-type"] == "image/png"
    frame = client.get(f"/frames/{first.json()['id']}", headers=vehicle).json()
    assert frame["pose"] == {"x": 14.4, "y": 14.4, "z": 14.4} and frame["kind"] == "waypoint"


def test_frame_refusals_store_nothing(
    client: TestClient, vehicle: Headers, operator: Headers, annotator: Headers,
    mission: dict[str, Any], db_session: Session,
) -> None:
    mid = mission["id"]
    good = png()
    before = db_state(db_session)
    assert_error(post_frame(client, vehicle, mid, b"not a png at all", meta(1)), 422, "PNG")
    assert_error(post_frame(client, vehicle, mid, good[: len(good) // 2], meta(1)), 422,
                 "truncated")
    assert_error(post_frame(client, vehicle, mid, png(size=40), meta(1)), 422, "40x40")
    assert_error(post_frame(client, vehicle, mid, good, meta(1, x=500.0)), 422, "x=500.0")
    assert_error(post_frame(client, vehicle, mid, good, meta(1, z=-1.0)), 422, "z=-1.0")
    assert_error(post_frame(client, vehicle, mid, good, meta(1, kind="sideways")), 422,
                 "sideways")
    assert_error(post_frame(client, vehicle, mid, good, "{not json"), 422, "not JSON")
    assert_error(post_frame(client, vehicle, 999, good, meta(1)), 404, "999")
    assert_error(post_frame(client, {}, mid, good, meta(1)), 401, "Authorization")
    assert_error(post_frame(client, {"Authorization": "Bearer nope"}, mid, good, meta(1)), 401,
                 "not known")
    assert_error(post_frame(client, annotator, mid, good, meta(1)), 403, "annotator")
    assert db_state(db_session) == before


def test_upload_limit_is_413(
    client: TestClient, vehicle: Headers, mission: dict[str, Any], db_session: Session,
    settings: Any,
) -> None:
    before = db_state(db_session)
    huge = b"\x89PNG\r\n\x1a\n" + b"\0" * (settings.max_upload_bytes + 10)
    assert_error(post_frame(client, vehicle, mission["id"], huge, meta(1)), 413, "limit")
    assert db_state(db_session) == before


def test_completed_mission_refuses_frames(
    client: TestClient, vehicle: Headers, mission: dict[str, Any], db_session: Session,
    complete: Callable[..., Any],
) -> None:
    assert post_frame(client, vehicle, mission["id"], png(), meta(0)).status_code == 201
    assert complete(mission["id"], vehicle)["status"] in ("labelling", "training")
    before = db_state(db_session)
    assert_error(post_frame(client, vehicle, mission["id"], png(seed=5), meta(1)), 409,
                 "accepted only while it is 'flying'")
    # Completing it again (a vehicle whose answer was lost) answers the same completion.
    again = client.post(f"/missions/{mission['id']}/complete", headers=vehicle)
    assert again.status_code == 202 and again.json()["status"] in ("labelling", "training")
    assert_error(client.get(f"/missions/{mission['id']}/next-waypoint", headers=vehicle), 409)
    assert db_state(db_session) == before


def test_an_aborted_mission_frees_its_area_and_says_who_ended_it(
    client: TestClient,
    operator: Headers,
    vehicle: Headers,
    env_id: int,
    mission: dict[str, Any],
    db_session: Session,
) -> None:
    assert mission["end_reason"] is None  # flying
    assert post_frame(client, vehicle, mission["id"], png(), meta(0)).status_code == 201
    # The area takes no second mission while this one flies.
    second = client.post(f"/environments/{env_id}/missions", json=TINY_MISSION, headers=operator)
    assert_error(second, 409, "still flying")
    aborted = client.post(f"/missions/{mission['id']}/abort", headers=operator)
    assert aborted.status_code == 200, aborted.text
    body = aborted.json()
    assert body["status"] == "aborted" and body["completed_at"] is not None
    assert body["end_reason"].startswith("aborted by operator")
    assert body["frames"] == 1 and body["tasks"] == 0  # nothing to label, nothing trains
    # Nothing more of it: no frames, no waypoint, no completion, no second abort.
    before = db_state(db_session)
    assert_error(post_frame(client, vehicle, mission["id"], png(seed=5), meta(1)), 409)
    assert_error(client.get(f"/missions/{mission['id']}/next-waypoint", headers=vehicle), 409)
    assert_error(client.post(f"/missions/{mission['id']}/complete", headers=vehicle), 409)
    assert_error(
        client.post(f"/missions/{mission['id']}/abort", headers=operator), 409, "'aborted'"
    )
    assert db_state(db_session) == before
    # The area is free again.
    again = client.post(f"/environments/{env_id}/missions", json=TINY_MISSION, headers=operator)
    assert again.status_code == 201, again.text


def test_a_mission_completed_before_the_planner_was_done_says_so(
    client: TestClient, vehicle: Headers, mission: dict[str, Any], complete: Callable[..., Any]
) -> None:
    assert post_frame(client, vehicle, mission["id"], png(), meta(0)).status_code == 201
    done = complete(mission["id"], vehicle)
    assert done["end_reason"] == "completed on request before the planner was done"


def test_another_vehicle_may_not_abort_a_mission(
    client: TestClient,
    vehicle: Headers,
    make_token: Callable[[str], str],
    mission: dict[str, Any],
) -> None:
    assert post_frame(client, vehicle, mission["id"], png(), meta(0)).status_code == 201
    other = {"Authorization": f"Bearer {make_token('vehicle')}"}
    assert_error(client.post(f"/missions/{mission['id']}/abort", headers=other), 403)
    assert client.get(f"/missions/{mission['id']}", headers=vehicle).json()["status"] == "flying"


@pytest.mark.parametrize(
    ("role", "method", "path", "status"),
    [
        ("annotator", "post", "/environments", 403),
        ("vehicle", "post", "/environments", 403),
        ("annotator", "post", "/environments/1/missions", 403),
        ("annotator", "get", "/missions/1/next-waypoint", 403),
        ("vehicle", "post", "/environments/1/training-runs", 403),
    ],
)
def test_roles_are_checked(client: TestClient, make_token: Callable[[str], str], role: str,
                           method: str, path: str, status: int) -> None:
    headers = {"Authorization": f"Bearer {make_token(role)}"}
    response = client.request(method.upper(), path, headers=headers,
                              json={} if method == "post" else None)
    assert_error(response, status, role)


def test_every_endpoint_but_health_needs_a_token(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    for path, methods in schema["paths"].items():
        if path in ("/health", "/labeling/") or path.startswith("/labeling/static"):
            continue
        for method in methods:
            url = path
            for name in ("env_id", "mission_id", "frame_id", "run_id", "task_id", "layer"):
                url = url.replace("{" + name + "}", "semantics" if name == "layer" else "1")
            response = client.request(method.upper(), url)
            assert response.status_code == 401, (method, url, response.text)


def test_next_waypoint_charges_the_budget_once(
    client: TestClient, vehicle: Headers, mission: dict[str, Any]
) -> None:
    mid = mission["id"]
    assert_error(client.get(f"/missions/{mid}/next-waypoint", headers=vehicle), 409, "start pose")
    assert post_frame(client, vehicle, mid, png(), meta(0)).status_code == 201
    first = client.get(f"/missions/{mid}/next-waypoint", headers=vehicle).json()
    assert first["done"] is False and first["eta_s"] > 0
    assert first["budget_left_s"] == pytest.approx(150.0 - first["eta_s"])
    repeat = client.get(f"/missions/{mid}/next-waypoint", headers=vehicle).json()
    assert repeat == first  # no frame at the waypoint yet: same answer, not charged twice


def test_mission_strategies_are_the_selection_strategies() -> None:
    from typing import get_args

    from service.core.schemas import MissionCreate
    from service.labels.selection import HUMAN_STRATEGIES, PSEUDO_STRATEGIES

    fields = MissionCreate.model_fields
    assert get_args(fields["human_strategy"].annotation) == HUMAN_STRATEGIES
    assert get_args(fields["pseudo_strategy"].annotation) == PSEUDO_STRATEGIES
